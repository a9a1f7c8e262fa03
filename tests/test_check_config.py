"""`rtcontrol check-config`: everything the daemon reads, refused with the reasons."""

import shutil
from pathlib import Path

from rtcontrol.cli.main import main

CONFIG = Path(__file__).resolve().parents[1] / "config"


def copy_config(tmp_path: Path) -> Path:
    dst = tmp_path / "config"
    shutil.copytree(CONFIG, dst)
    return dst


def test_shipped_config_passes(capsys) -> None:  # noqa: ANN001
    assert main(["check-config"]) == 0
    out = capsys.readouterr().out
    assert "bus load" in out and "fig9-sponge-5N" in out and "FAIL" not in out


def test_eq_19_violation_is_a_config_error(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    cfg = copy_config(tmp_path)
    exp = cfg / "experiments" / "steel.yaml"
    exp.write_text("name: steel\nduration_s: 1\nreference: {pose: {z_mm: 5}, force_N: 5}\n"
                   "environment: {object: {z_mm: 4, stiffness_N_per_m: 1000000000}}\n")
    assert main(["check-config", "--config", str(cfg), str(exp)]) == 1
    out = capsys.readouterr().out
    assert "steel.yaml" in out and "environment.object.stiffness_N_per_m" in out and "eq 19" in out


def test_overloaded_can_bus_is_refused(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    cfg = copy_config(tmp_path)
    devices = cfg / "devices.yaml"
    text = devices.read_text().replace("{leg: 3, bus: can1", "{leg: 3, bus: can0")
    devices.write_text(text)
    assert main(["check-config", "--config", str(cfg)]) == 1
    out = capsys.readouterr().out
    assert "FAIL  devices.yaml can" in out and "can0" in out


def test_bad_experiment_key_names_file_key_and_value(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    cfg = copy_config(tmp_path)
    exp = cfg / "experiments" / "typo.yaml"
    exp.write_text("name: typo\nduration_s: -2\nreference: {pose: {z_mm: 5}}\n")
    assert main(["check-config", "--config", str(cfg), str(exp)]) == 1
    out = capsys.readouterr().out
    assert "typo.yaml" in out and "duration_s" in out and "-2" in out


def test_yaml_1_1_exponent_without_sign_is_reported_not_ignored(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    cfg = copy_config(tmp_path)
    exp = cfg / "experiments" / "str.yaml"
    exp.write_text("name: s\nduration_s: 1\nreference: {pose: {z_mm: 5}, force_N: 5}\n"
                   "environment: {object: {z_mm: 4, stiffness_N_per_m: 1.0e9}}\n")  # a string in YAML 1.1
    assert main(["check-config", "--config", str(cfg), str(exp)]) == 1
    assert "must be a finite number" in capsys.readouterr().out
