"""The cycle's budget on the bus (drivers.canopen402.busload): the TPDO deadline validated against it."""

from __future__ import annotations

import copy

import pytest

from drivers.canopen402.busload import COMPUTE_AFTER_TPDOS_S, cycle_budget, rpdo_wire_s, sync_to_last_tpdo_s
from drivers.canopen402.config import parse_can_section
from rtcontrol.core.config import Section, load_yaml
from rtcontrol.core.errors import ConfigError
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.lab.check_config import cycle_line


def _can(fraction: float | None = None, bitrate: int | None = None):  # noqa: ANN202 - a CanConfig
    data = copy.deepcopy(load_yaml(CONFIG_DIR / "devices.yaml").data["can"])
    if fraction is not None:
        data["tpdo_deadline_fraction"] = fraction
    if bitrate is not None:
        data["bitrate"] = bitrate
    return parse_can_section(Section(data, "devices.yaml", "can"), CONFIG_DIR)


def test_the_shipped_deadline_fits_the_1_khz_budget_with_room_for_a_late_wake_up():
    cfg = _can()
    b = cfg.cycle_budget(1000.0)
    # SYNC 55 + 2 TPDOs x 135 bits; 2 RPDOs x 95 bits at 1 Mbit/s
    assert b.sync_to_last_tpdo_s == pytest.approx(325e-6) and b.rpdo_wire_s == pytest.approx(190e-6)
    assert b.tpdo_deadline_s == pytest.approx(cfg.tpdo_deadline_fraction * 1e-3)
    assert b.sync_to_last_tpdo_s < b.tpdo_deadline_s <= b.latest_deadline_s
    assert b.latest_deadline_s == pytest.approx(1e-3 - COMPUTE_AFTER_TPDOS_S - 190e-6)
    assert 1e-3 - b.rpdos_end_s >= 50e-6  # a wake-up late by this much still sends its RPDOs before the next SYNC
    cfg.check_bus_load(1000.0)
    assert "TPDO deadline 650 us" in cycle_line(b) and "= 940 us (60 us to spare)" in cycle_line(b)


@pytest.mark.parametrize(("fraction", "match"), [
    (0.3, r"can\.tpdo_deadline_fraction: 0\.3 of the 1000 us period is 300 us, before the TPDOs can have come: "
          r"SYNC -> last TPDO is 325 us"),
    (0.75, r"can\.tpdo_deadline_fraction: 0\.75 of the 1000 us period leaves no time for the cycle: TPDO deadline "
           r"750 us \+ compute 100 us \+ RPDOs 190 us on the wire = 1040 us; at most 0\.71 fits"),
])
def test_a_deadline_outside_the_budget_is_refused_naming_the_key_and_value(fraction: float, match: str):
    cfg = _can(fraction)
    with pytest.raises(ConfigError, match=match) as err:
        cfg.check_bus_load(1000.0)
    assert (err.value.file, err.value.key, err.value.value) == ("devices.yaml", "can.tpdo_deadline_fraction", fraction)
    cfg.check_bus_load(250.0)  # the same fraction of a 4 ms period fits


def test_the_boundaries_themselves_fit():
    top = (1e-3 - COMPUTE_AFTER_TPDOS_S - rpdo_wire_s(2, 1e6)) / 1e-3
    _can(top).check_bus_load(1000.0)
    _can(sync_to_last_tpdo_s(2, 1e6) / 1e-3).check_bus_load(1000.0)
    with pytest.raises(ConfigError):
        _can(top + 0.01).check_bus_load(1000.0)


def test_a_slower_bus_budget_is_its_own():
    # 500 kbit/s: every frame twice as long; the busiest bus sets the budget
    b = cycle_budget([(2, 1e6), (1, 5e5)], 2e-3, 0.5)
    assert b.sync_to_last_tpdo_s == pytest.approx(max(325e-6, (55 + 135) / 5e5))
    assert b.rpdo_wire_s == pytest.approx(190e-6)
    with pytest.raises(ValueError):
        cycle_budget([], 1e-3, 0.5)


def test_the_fraction_itself_must_lie_in_0_1():
    for bad in (0, 1, 1.5, -0.1):
        with pytest.raises(ConfigError, match="tpdo_deadline_fraction"):
            _can(bad)
