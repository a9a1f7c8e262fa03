"""rtcontrol.core.overlay: config copies edited on parsed data, with a loud failure for a missing key."""

from pathlib import Path

import pytest
import yaml

from rtcontrol.core.errors import ConfigError
from rtcontrol.core.overlay import apply, overlay_file


def test_apply_sets_nested_keys_on_a_copy() -> None:
    data = {"rate_hz": 1000, "limits": {"max_force_N": 60.0, "legs": [1, 2]}}
    out = apply(data, {"rate_hz": 500, "limits.max_force_N": 30.0})
    assert out == {"rate_hz": 500, "limits": {"max_force_N": 30.0, "legs": [1, 2]}}
    assert data["rate_hz"] == 1000 and data["limits"]["max_force_N"] == 60.0  # the original is untouched
    out["limits"]["legs"].append(3)
    assert data["limits"]["legs"] == [1, 2]  # deep copy


def test_a_missing_key_fails_unless_created() -> None:
    with pytest.raises(ConfigError, match="controller.yaml: limits.max_speed: no such key"):
        apply({"limits": {}}, {"limits.max_speed": 1.0}, where="controller.yaml")
    with pytest.raises(ConfigError, match="timing: no such key"):
        apply({}, {"timing.cpu": 1})
    assert apply({}, {"timing.cpu": 1}, create=True) == {"timing": {"cpu": 1}}
    with pytest.raises(ConfigError, match="rate_hz: is not a mapping"):
        apply({"rate_hz": 1000}, {"rate_hz.x": 1})


def test_overlay_file_round_trips_through_yaml(tmp_path: Path) -> None:
    src = tmp_path / "c.yaml"
    src.write_text("# comment\nrate_hz: 1000   # the rate\ntiming: {cpu: 1}\n")
    dst = overlay_file(src, tmp_path / "d.yaml", {"timing.cpu": None}, header="a copy\nfor a test")
    assert yaml.safe_load(dst.read_text()) == {"rate_hz": 1000, "timing": {"cpu": None}}
    assert dst.read_text().startswith("# a copy\n# for a test\n")
