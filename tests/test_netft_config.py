"""The ft_sensor: section of devices.yaml."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from drivers.netft.config import NetFTConfig
from rtcontrol.core.config import Section
from rtcontrol.core.errors import ConfigError

BASE = {"host": "192.168.1.1", "counts_per_force": 1000000, "counts_per_torque": "auto"}


def parse(**over):
    data = {k: v for k, v in {**BASE, **over}.items() if v is not None}
    return NetFTConfig.from_section(Section(data, "devices.yaml", "ft_sensor"))


def test_project_devices_yaml_parses():
    cfg = NetFTConfig.from_yaml(Path(__file__).resolve().parents[1] / "config" / "devices.yaml")
    assert cfg.port == 49152 and cfg.timeout_periods >= 1


def test_defaults_and_auto():
    cfg = parse()
    assert cfg.port == 49152
    assert cfg.url == "http://192.168.1.1:80/netftapi2.xml"
    assert cfg.counts_per_force == 1e6 and cfg.counts_per_torque is None and cfg.auto_calibration
    assert cfg.filter.kind == "butterworth2"


def test_explicit_url_and_filter():
    cfg = parse(url="http://10.0.0.2:8080/netftapi2.xml", filter={"type": "first_order", "cutoff_hz": 40})
    assert cfg.url.endswith(":8080/netftapi2.xml")
    assert (cfg.filter.kind, cfg.filter.cutoff_hz) == ("first_order", 40.0)


@pytest.mark.parametrize(
    "over,key",
    [
        ({"counts_per_force": "1e6"}, "ft_sensor.counts_per_force"),  # a string that is not `auto`
        ({"counts_per_force": 0}, "ft_sensor.counts_per_force"),
        ({"counts_per_force": 1e15}, "ft_sensor.counts_per_force"),  # forces scaled to nothing
        ({"counts_per_torque": 0.5}, "ft_sensor.counts_per_torque"),
        ({"counts_per_torque": None}, "ft_sensor.counts_per_torque"),  # missing: never a silent 1e6
        ({"port": 70000}, "ft_sensor.port"),
        ({"timeout_periods": 0}, "ft_sensor.timeout_periods"),
        ({"filter": {"type": "median"}}, "ft_sensor.filter.type"),
        ({"filter": {"cutof_hz": 5}}, "ft_sensor.filter.cutof_hz"),
        ({"bias_on_start": "yes"}, "ft_sensor.bias_on_start"),
        ({"url": "ftp://x"}, "ft_sensor.url"),
        ({"hots": "x"}, "ft_sensor.hots"),
    ],
)
def test_errors_name_file_and_key(over, key):
    with pytest.raises(ConfigError) as exc:
        parse(**over)
    assert exc.value.key == key and "devices.yaml" in str(exc.value)


def test_yaml_text_round_trip(tmp_path):
    p = tmp_path / "devices.yaml"
    p.write_text(yaml.safe_dump({"ft_sensor": {**BASE, "counts_per_torque": 2000, "kernel_filter": False}}))
    cfg = NetFTConfig.from_yaml(p)
    assert cfg.counts_per_torque == 2000 and not cfg.kernel_filter and not cfg.auto_calibration
