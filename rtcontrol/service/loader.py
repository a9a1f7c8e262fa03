"""Experiment files for `start`, read and validated off the path that serves e-stops (a thread of the service
process; the real-time process never loads anything).

An experiment path comes from a local user, so the file is treated as hostile: only a regular file is read
(a FIFO or a device would block the reader forever), through a descriptor opened non-blocking and checked
with fstat (no swap between the check and the read), at most service.yaml `max_experiment_bytes`, UTF-8
only; the YAML is parsed and validated with any exception turned into a `config` error (deep nesting, a
400-digit number, NUL in a path inside it), and reading errors into `io` errors. The bytes read are the
ones the run folder keeps (config/experiment.yaml), never a second read of the path.
"""

from __future__ import annotations

import os
import stat
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from rtcontrol.control.experiment import Experiment
from rtcontrol.core import strict_yaml
from rtcontrol.core.config import Section
from rtcontrol.core.errors import ConfigError


class LoadError(Exception):
    """Why an experiment file was not accepted: `code` is the reply's (config, io, invalid)."""

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        super().__init__(message)


@dataclass
class Loaded:
    experiment: Experiment
    data: bytes  # the file's bytes as read and validated
    warning: str | None = None


def read_experiment_bytes(path: Path, max_bytes: int) -> bytes:
    """The bytes of a regular file of at most max_bytes; LoadError otherwise (never blocks on a FIFO)."""
    text = str(path)
    if "\0" in text:
        raise LoadError("invalid", "start: the experiment path contains a NUL character")
    try:
        fd = os.open(text, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        code = "config" if exc.errno in (2, 20) else "io"  # ENOENT, ENOTDIR: a wrong path
        raise LoadError(code, f"{path}: cannot open: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a FIFO" if stat.S_ISFIFO(st.st_mode) else "a folder" if stat.S_ISDIR(st.st_mode) else
                    "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else
                    "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
            raise LoadError("config", f"{path}: is {kind}, not a regular experiment file")
        if st.st_size > max_bytes:
            raise LoadError("config", f"{path}: {st.st_size} bytes, larger than the {max_bytes} an experiment "
                            "may have (service.yaml max_experiment_bytes)")
        chunks = []
        size = 0
        while size <= max_bytes:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > max_bytes:  # it grew while we read it
            raise LoadError("config", f"{path}: larger than the {max_bytes} bytes an experiment may have")
        return b"".join(chunks)
    except OSError as exc:
        raise LoadError("io", f"{path}: cannot read: {exc.strerror}") from None
    finally:
        os.close(fd)


def load_experiment(path: Path, max_bytes: int, setup: Any, sim: bool) -> Loaded:  # noqa: ANN401 - runs.Setup
    """Read, parse and validate one experiment for the daemon's `setup`; LoadError for anything wrong."""
    data = read_experiment_bytes(path, max_bytes)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise LoadError("config", f"{path}: not UTF-8 text (byte {exc.start})") from None
    try:
        raw = strict_yaml.parse(text, str(path))  # duplicate keys, depth and huge integers refused
        if raw is None:
            raw = {}
        if not isinstance(raw, dict):
            raise ConfigError(str(path), "<top level>", "must be a mapping", type(raw).__name__)
        exp = Experiment.from_section(Section(raw, str(path), ""))
        for named, used, what in ((exp.platform_file, setup.platform_file, "platform"),
                                  (exp.controller_file, setup.controller_file, "controller")):
            if named is not None and Path(named).resolve() != Path(used).resolve():
                raise LoadError("config", f"start: {path} names {what} {named}, the daemon runs {used} "
                                "(restart the daemon with that configuration)")
        setup.check_experiment(exp)  # the checks of every Setup: forces, max_force_N, workspace, environment
    except LoadError:
        raise
    except ConfigError as exc:
        raise LoadError("config", str(exc)) from None
    except yaml.YAMLError as exc:
        raise LoadError("config", f"{path}: not valid YAML: {_short(exc)}") from None
    except RecursionError:
        raise LoadError("config", f"{path}: nested too deeply to be an experiment") from None
    except Exception as exc:  # noqa: BLE001 - hostile content: whatever it raises is a refusal, never a crash
        raise LoadError("config", f"{path}: does not validate: {type(exc).__name__}: {_short(exc)}") from None
    warning = None
    if sim and exp.environment != setup.experiment.environment:
        warning = (f"the simulator's objects come from the daemon's --sim-environment "
                   f"({setup.experiment.file}), not from {path}")
    return Loaded(exp, data, warning)


def _short(exc: BaseException, limit: int = 300) -> str:
    text = str(exc).replace("\n", " ")
    return text if len(text) <= limit else text[:limit] + "..."


class BackgroundLoad:
    """One experiment being loaded by a thread; `result()` once `done`: a Loaded, or raises LoadError."""

    def __init__(self, path: Path, max_bytes: int, setup: Any, sim: bool) -> None:  # noqa: ANN401
        self.path = path
        self._result: Loaded | None = None
        self._error: LoadError | None = None
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(path, max_bytes, setup, sim),
                                        name="experiment-loader", daemon=True)
        self._thread.start()

    def _run(self, path: Path, max_bytes: int, setup: Any, sim: bool) -> None:  # noqa: ANN401
        try:
            self._result = load_experiment(path, max_bytes, setup, sim)
        except LoadError as exc:
            self._error = exc
        except BaseException as exc:  # noqa: BLE001 - MemoryError and the like: still only a refusal
            self._error = LoadError("config", f"{path}: could not be loaded: {type(exc).__name__}: {_short(exc)}")
        finally:
            self._done.set()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout_s: float) -> bool:
        return self._done.wait(timeout_s)

    def result(self) -> Loaded:
        if self._error is not None:
            raise self._error
        assert self._result is not None
        return self._result
