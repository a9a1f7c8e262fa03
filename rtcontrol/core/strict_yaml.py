"""Read a config or experiment file safely: every way a file can be bad is a one-line ConfigError.

`read_text` refuses what must never reach the parser: a NUL in the path, a FIFO, a directory or a
device (opened non-blocking, so a FIFO with no writer cannot hang the caller), more than MAX_BYTES,
bytes that are not UTF-8. `parse` is PyYAML's SafeLoader made strict: a key given twice in one
mapping is an error (a second `duration_s:` silently replaced the first: a 0.3 s run became 3600 s),
nesting deeper than MAX_DEPTH is an error (the composer recurses once per level, so 20 000 levels
would overflow the stack), and an integer beyond +-2**63 is an error (a 400-digit integer cannot be
converted to float by the number checks). Errors name the file, the line and, for duplicates, the
dotted key.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Any

import yaml
from yaml.composer import ComposerError
from yaml.constructor import ConstructorError
from yaml.nodes import MappingNode, Node, SequenceNode

from rtcontrol.core.errors import ConfigError

MAX_BYTES = 1_000_000  # the largest shipped file is ~6 kB; an experiment is a page
MAX_DEPTH = 64  # the deepest shipped nesting is 5
MAX_INT = 2**63  # |integer| must be below this (int64, and exactly representable order of magnitude as float)
_MERGE_TAG = "tag:yaml.org,2002:merge"


def shown_path(path: str | Path) -> str:
    """The path (or dotted key) as text fit for a one-line message: a NUL or a newline shown escaped,
    cut to 300 characters."""
    text = os.fsdecode(path) if isinstance(path, bytes) else str(path)
    text = text if text.isprintable() else repr(text)[1:-1]
    return text if len(text) <= 300 else text[:300] + "..."


def read_text(path: str | Path) -> str:
    """The file's text, or a ConfigError: not a regular file, too large, not UTF-8, unreadable."""
    name = shown_path(path)
    if "\x00" in str(path):
        raise ConfigError(name, "<path>", "contains a NUL byte")
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        raise ConfigError(name, "<file>", f"cannot read: {exc.strerror}") from exc
    except ValueError as exc:  # e.g. a path the OS cannot represent
        raise ConfigError(name, "<path>", f"not a usable path: {exc}") from exc
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(name, "<file>", f"not a regular file ({_kind(st.st_mode)})")
        if st.st_size > MAX_BYTES:
            raise ConfigError(name, "<file>", f"larger than {MAX_BYTES} bytes", st.st_size)
        chunks, total = [], 0
        while total <= MAX_BYTES:  # st_size can lie (/proc, a file still growing): bound what is read too
            chunk = os.read(fd, MAX_BYTES + 1 - total)
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > MAX_BYTES:
            raise ConfigError(name, "<file>", f"larger than {MAX_BYTES} bytes")
    except OSError as exc:
        raise ConfigError(name, "<file>", f"cannot read: {exc.strerror}") from exc
    finally:
        os.close(fd)
    data = b"".join(chunks)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise ConfigError(name, f"line {line}", f"not UTF-8 text (byte 0x{data[exc.start]:02x} at offset "
                          f"{exc.start})") from exc


def _kind(mode: int) -> str:
    for test, what in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "not a plain file"


class StrictLoader(yaml.SafeLoader):
    """SafeLoader with a nesting bound and bounded integers (duplicate keys: `parse` checks the node tree)."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Node | None, index: object) -> Node | None:
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise ComposerError(None, None, f"nested deeper than {MAX_DEPTH} levels", self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_yaml_int(self, node: Node) -> int:
        # the text's length first: Python refuses to convert more than 4300 digits (a ValueError)
        value = None if len(str(node.value)) > 80 else super().construct_yaml_int(node)
        if value is None or not -MAX_INT < value < MAX_INT:
            raise ConstructorError(None, None, "integer too large (beyond +-2**63)", node.start_mark)
        return value


StrictLoader.add_constructor("tag:yaml.org,2002:int", StrictLoader.construct_yaml_int)


def parse(text: str, file: str) -> Any:  # noqa: ANN401 - whatever the YAML holds
    """The YAML document in `text` (None if empty); ConfigError naming `file` and the line on any problem."""
    loader = None
    try:
        loader = StrictLoader(text)  # the reader checks the characters here
        node = loader.get_single_node()
        if node is None:
            return None
        _check_duplicates(node, file)
        return loader.construct_document(node)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}" if mark is not None else "<file>"
        problem = exc.problem or exc.context or "not valid YAML"
        context = f" ({_one_line(exc.context)})" if exc.context and exc.problem else ""
        raise ConfigError(file, where, f"not valid YAML: {_one_line(problem)}{context}") from exc
    except yaml.reader.ReaderError as exc:
        line = text.count("\n", 0, exc.position) + 1
        raise ConfigError(file, f"line {line}", f"not valid YAML: unacceptable character #x{exc.character:04x}"
                          if isinstance(exc.character, int) else "not valid YAML: unreadable text") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(file, "<file>", f"not valid YAML: {_one_line(str(exc))}") from exc
    except RecursionError as exc:  # belt and braces: MAX_DEPTH keeps the composer far from the limit
        raise ConfigError(file, "<file>", "nested too deeply") from exc
    finally:
        if loader is not None:
            loader.dispose()


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _check_duplicates(root: Node, file: str) -> None:
    """A key twice in one mapping is an error naming the dotted key and both lines (iterative: any depth)."""
    seen: set[int] = set()  # aliases share nodes (and may be recursive): each node once
    todo: list[tuple[Node, str]] = [(root, "")]
    while todo:
        node, path = todo.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        if isinstance(node, MappingNode):
            first: dict[object, int] = {}
            for key_node, value_node in node.value:
                if key_node.tag == _MERGE_TAG:
                    todo.append((value_node, path))
                    continue
                key = key_node.value if not isinstance(key_node, MappingNode | SequenceNode) else None
                dotted = f"{path}.{key}" if path else str(key)
                if key is not None:
                    if key in first:
                        line = key_node.start_mark.line + 1
                        raise ConfigError(file, shown_path(dotted),
                                          f"duplicate key at line {line} (first at line {first[key] + 1})")
                    first[key] = key_node.start_mark.line
                todo.append((value_node, dotted))
        elif isinstance(node, SequenceNode):
            for i, item in enumerate(node.value):
                todo.append((item, f"{path}[{i}]"))
