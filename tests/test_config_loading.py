"""The loader itself: every malformed file is one ConfigError with a one-line message naming the file and
the line or key, never a traceback, a hang or an interpreter limit (issue 17 items 10 and 13)."""

import os
from pathlib import Path

import pytest

from rtcontrol.core import strict_yaml
from rtcontrol.core.config import Section, load_yaml
from rtcontrol.core.errors import ConfigError

GOOD = "name: a\nduration_s: 1\n"


def _deep(levels: int) -> str:
    return "x: " + "[" * levels + "]" * levels + "\n"


BAD_CONTENT = {
    "not-utf8": (b"name: \xff\xfe\n", "not UTF-8", "line 1"),
    "latin1-inside": (b"name: a\ndescription: caf\xe9\n", "not UTF-8", "line 2"),
    "int-400-digits": (("duration_s: " + "9" * 400 + "\n").encode(), "integer too large", "line 1"),
    "int-5000-digits": (("duration_s: " + "1" * 5000 + "\n").encode(), "integer too large", "line 1"),
    "deep-flow-20000": (_deep(20_000).encode(), "nested deeper", "line 1"),
    "deep-block": ("".join(" " * i + "k:\n" for i in range(200)).encode(), "nested deeper", "line"),
    "duplicate-top": (b"name: a\nduration_s: 0.3\nreference: {}\nduration_s: 3600\n", "duplicate key at line 4",
                      "duration_s"),
    "duplicate-nested": (b"name: a\nreference:\n  pose: {z_mm: 1, z_mm: 30}\n", "duplicate key",
                         "reference.pose.z_mm"),
    "duplicate-in-list": (b"reference:\n  waypoints:\n    - {t_s: 0, t_s: 1}\n", "duplicate key",
                          "reference.waypoints[0].t_s"),
    "control-char": (b"name: \"\x01\"\n", "unacceptable character", "line 1"),
    "syntax": (b"name: [a, b\n", "not valid YAML", "line"),
    "bad-indent": (b"a: 1\n  b: 2\n", "not valid YAML", "line 2"),
    "huge": (b"a: " + b"x" * (strict_yaml.MAX_BYTES + 10) + b"\n", "larger than", "<file>"),
    "tab-indent": (b"a:\n\tb: 1\n", "not valid YAML", "line"),
    "top-level-list": (b"- a\n- b\n", "must be a mapping", "<top level>"),
}


def _one_line_refusal(path: str | Path, *must: str) -> str:
    with pytest.raises(ConfigError) as err:
        load_yaml(path)
    msg = str(err.value)
    assert "\n" not in msg and len(msg) < 300, msg
    for text in must:
        assert text in msg, msg
    return msg


@pytest.mark.parametrize("case", sorted(BAD_CONTENT))
def test_bad_content_is_a_one_line_config_error(tmp_path: Path, case: str) -> None:
    data, problem, where = BAD_CONTENT[case]
    path = tmp_path / f"{case}.yaml"
    path.write_bytes(data)
    _one_line_refusal(path, str(path), problem, where)


def test_nul_in_path(tmp_path: Path) -> None:
    msg = _one_line_refusal(str(tmp_path / "a\x00b.yaml"), "NUL")
    assert "\x00" not in msg


def test_fifo_is_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "exp.yaml"
    os.mkfifo(fifo)  # nobody writes it: a blocking open would hang forever
    _one_line_refusal(fifo, "not a regular file", "FIFO")


@pytest.mark.parametrize("path", ["/dev/zero", "/dev/null"])
def test_devices_are_refused(path: str) -> None:
    _one_line_refusal(path, "not a regular file")


def test_directory_and_missing_file(tmp_path: Path) -> None:
    _one_line_refusal(tmp_path, "directory")
    _one_line_refusal(tmp_path / "nope.yaml", "cannot read", "nope.yaml")


def test_unreadable_file(tmp_path: Path) -> None:
    path = tmp_path / "x.yaml"
    path.write_text(GOOD)
    path.chmod(0)
    if os.access(path, os.R_OK):  # root reads anything
        pytest.skip("running as root")
    _one_line_refusal(path, "cannot read")


def test_merge_keys_may_override_duplicates_may_not(tmp_path: Path) -> None:
    path = tmp_path / "m.yaml"
    path.write_text("base: &b {x: 1, y: 2}\nother:\n  <<: *b\n  x: 5\n")
    assert load_yaml(path).section("other").number("x") == 5


def test_recursive_alias_loads_and_a_bad_value_is_a_short_message(tmp_path: Path) -> None:
    path = tmp_path / "r.yaml"
    path.write_text("a: &x [*x]\nname: " + "y" * 10_000 + "\n")
    s = load_yaml(path)
    with pytest.raises(ConfigError) as err:
        s.number("name")
    assert len(str(err.value)) < 300


def test_alias_bomb_in_a_message_is_cut_not_expanded(tmp_path: Path) -> None:
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 9)]  # 10**9 leaves
    path = tmp_path / "bomb.yaml"
    path.write_text("\n".join(lines) + "\nname: *a8\n")
    s = load_yaml(path)
    with pytest.raises(ConfigError) as err:
        s.string("name")
    assert len(str(err.value)) < 300 and "name: must be a string" in str(err.value)


def test_huge_integer_in_memory_section_is_not_an_overflow() -> None:
    s = Section({"a": 10**400, "b": [10**400, 1, 2]}, "mem.yaml", "")
    with pytest.raises(ConfigError, match="mem.yaml: a: is too large"):
        s.number("a")
    with pytest.raises(ConfigError, match="too large"):
        s.integer("a")
    with pytest.raises(ConfigError, match=r"b\[0\]"):
        s.vector("b", 3)


def test_unprintable_key_is_quoted() -> None:
    s = Section({"a\nb": 1}, "mem.yaml", "")
    with pytest.raises(ConfigError) as err:
        s.reject_unknown({"x"})
    assert "\n" not in str(err.value)


def test_shipped_files_load() -> None:
    root = Path(__file__).resolve().parents[1] / "config"
    for path in [*root.glob("*.yaml"), *(root / "experiments").glob("*.yaml")]:
        load_yaml(path)


def test_odd_path_keeps_its_real_name_and_messages_stay_one_line(tmp_path: Path) -> None:
    folder = tmp_path / "we\nird"
    folder.mkdir()
    path = folder / "x.yaml"
    path.write_text(GOOD)
    s = load_yaml(path)
    assert s.file == str(path)  # experiments resolve platform/controller from it
    with pytest.raises(ConfigError) as err:
        s.number("name")
    assert "\n" not in str(err.value) and "we\\nird" in str(err.value)
