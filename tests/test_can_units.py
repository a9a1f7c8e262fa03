"""Pure parts of the CAN leg drive driver: codecs, CiA 402 tables, bus load, the `can:` config."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.canopen402 import codecs as cc
from drivers.canopen402.busload import cyclic_load, frame_bits
from drivers.canopen402.config import load_can_config, parse_can_section
from drivers.canopen402.statemachine import (
    STATUSWORD_BITS,
    State402,
    Target,
    controlword_towards,
    decode_state,
    next_state,
)
from rtcontrol.core.config import Section, load_yaml
from rtcontrol.core.errors import ConfigError

CONFIG = Path(__file__).resolve().parents[1] / "config"


def test_tpdo_round_trip_uses_8_bytes_little_endian():
    data = cc.TPDO1.pack(0x0237, -123456, -2000)
    assert len(data) == cc.TPDO1_DLC
    assert data[:2] == bytes([0x37, 0x02])
    assert cc.TPDO1.unpack(data) == (0x0237, -123456, -2000)


@given(st.integers(0, 0xFFFF), st.integers(-32768, 32767))
def test_rpdo_codec_round_trips(cw, mv):
    buf = bytearray(cc.RPDO1_DLC)
    cc.RPDO1.pack_into(buf, 0, cw, mv)
    assert cc.RPDO1.unpack(buf) == (cw, mv)


def test_emcy_decoding_and_classes():
    e = cc.decode_emcy(cc.encode_emcy(cc.EMCY_HEARTBEAT, 0x11, b"\x7f"))
    assert (e.code, e.register, e.data) == (0x8130, 0x11, b"\x7f\0\0\0\0")
    assert not e.is_reset and cc.decode_emcy(cc.encode_emcy(0, 0)).is_reset
    assert cc.describe_emcy(0x8130) == "heartbeat / life guard error"
    assert cc.describe_emcy(0x2399) == "current"
    assert cc.describe_emcy(0xFF42) == "device specific"
    assert cc.error_register_for(0x3220) == 0x05 and cc.error_register_for(0x8130) == 0x11
    assert cc.error_register_for(0x0000) == 0


def test_velocity_unit_covers_the_motor_no_load_speed():
    mpc = 0.002 / 4096
    no_load = 24.0 / 0.0302 / (2 * 3.141592653589793) * 0.002  # m/s
    assert cc.INT16_MAX * cc.VELOCITY_UNIT_COUNTS_PER_S * mpc > no_load > 0.2


@pytest.mark.parametrize(
    ("sw", "state"),
    [
        (0x0000, State402.NOT_READY_TO_SWITCH_ON),
        (0x0250, State402.SWITCH_ON_DISABLED),
        (0x0231, State402.READY_TO_SWITCH_ON),
        (0x0233, State402.SWITCHED_ON),
        (0x0237, State402.OPERATION_ENABLED),
        (0x0217, State402.QUICK_STOP_ACTIVE),
        (0x021F, State402.FAULT_REACTION_ACTIVE),
        (0x0218, State402.FAULT),
        (0x0238, State402.FAULT),
        (0x0001, State402.UNKNOWN),
    ],
)
def test_statusword_decoding(sw, state):
    assert decode_state(sw) is state


def test_emulator_statusword_patterns_decode_to_their_state():
    for state, bits in STATUSWORD_BITS.items():
        assert decode_state(bits | 0x0210) is state


def test_controller_walk_reaches_operation_enabled_through_the_drive_fsa():
    state = State402.SWITCH_ON_DISABLED
    path = [state]
    for _ in range(5):
        state = next_state(state, controlword_towards(Target.ENABLED, state))
        path.append(state)
    assert path[:4] == [
        State402.SWITCH_ON_DISABLED, State402.READY_TO_SWITCH_ON, State402.SWITCHED_ON, State402.OPERATION_ENABLED,
    ]  # fmt: skip
    assert path[-1] is State402.OPERATION_ENABLED


def test_fsa_quick_stop_disable_and_power():
    oe = State402.OPERATION_ENABLED
    assert next_state(oe, controlword_towards(Target.QUICK_STOP, oe)) is State402.QUICK_STOP_ACTIVE
    assert next_state(oe, controlword_towards(Target.DISABLED, oe)) is State402.SWITCH_ON_DISABLED
    assert next_state(State402.QUICK_STOP_ACTIVE, 0x0F) is oe  # transition 16
    assert next_state(State402.FAULT, 0x0F) is State402.FAULT  # only fault reset leaves Fault
    rtso = State402.READY_TO_SWITCH_ON
    assert next_state(rtso, 0x07, powered=False) is rtso  # no amplifier power: cannot switch on
    assert controlword_towards(Target.ENABLED, State402.FAULT) == 0


def test_frame_bits_match_the_published_formula():
    assert frame_bits(8, worst_case=False) == 111
    assert frame_bits(8) == 135  # 111 + floor(97 / 4)
    assert frame_bits(0) == 55
    assert frame_bits(8, extended=True) == 131 + (54 + 64 - 1) // 4
    with pytest.raises(ValueError):
        frame_bits(9)


def test_three_drives_per_bus_exceed_70_percent_two_do_not():
    kw = dict(rate_hz=1000, bitrate=1_000_000, drive_heartbeat_s=0.01, controller_heartbeat_s=0.02)
    three = cyclic_load("x", 3, **kw)
    two = cyclic_load("x", 2, **kw)
    assert three.fraction > 0.70 > two.fraction
    # hand count: SYNC 55 + 2 x (RPDO 95 + TPDO 135) per ms, + 2 x 65 / 10 ms + 65 / 20 ms
    assert two.bits_per_s == pytest.approx((55 + 2 * (95 + 135)) * 1000 + 2 * 65 * 100 + 65 * 50)


def test_shipped_config_spreads_drives_and_passes_the_load_check():
    cfg = load_can_config(CONFIG / "devices.yaml")
    assert [d.bus for d in cfg.drives] == ["can0", "can0", "can1", "can1", "can2", "can2"]
    assert sorted(d.node_id for d in cfg.drives) == [1, 2, 3, 4, 5, 6]
    loads = cfg.check_bus_load(1000.0)
    assert all(0.4 < load.fraction < 0.70 for load in loads)
    # issue 9: consumer + the drive's reaction <= 100 ms after a death; >= 3 heartbeat periods (CiA 301 practice)
    assert cfg.controller_heartbeat_s == 0.01 and cfg.drive_consumer_timeout_s == 0.08


def _can_section(mutate) -> Section:  # noqa: ANN001
    data = copy.deepcopy(load_yaml(CONFIG / "devices.yaml").data["can"])
    mutate(data)
    return Section(data, "devices.yaml", "can")


def test_overloaded_bus_is_refused_naming_the_bus():
    def three_on_can0(d):  # noqa: ANN001
        d["drives"][2]["bus"] = "can0"

    cfg = parse_can_section(_can_section(three_on_can0), CONFIG)
    with pytest.raises(ConfigError, match=r"can\.buses\.can0: worst-case bus load 7\d\.\d%"):
        cfg.check_bus_load(1000.0)
    cfg.check_bus_load(500.0)  # half the rate fits


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda d: d["drives"].pop(), "must name all 6 legs"),
        (lambda d: d["drives"][1].update(node_id=1), "used twice on bus can0"),
        (lambda d: d["drives"][1].update(leg=1), "appears twice"),
        (lambda d: d["drives"][0].update(bus="can9"), "must be one of"),
        (lambda d: d["drives"][0].update(node_id=127), "controller's own node id"),
        (lambda d: d.update(drive_consumer_timeout_ms=10), "must be at least 3x controller_heartbeat_ms"),
        (lambda d: d.update(controller_heartbeat_ms=20, drive_consumer_timeout_ms=59),
         "must be at least 3x controller_heartbeat_ms"),
        (lambda d: d.update(eds="nope.eds"), "file not found"),
        (lambda d: d.update(bitrat=5), "unknown key"),
        (lambda d: d.update(tpdo_wait="hover"), r"tpdo_wait.*must be one of block, spin.*hover"),
    ],
)
def test_config_errors_name_key_and_value(mutate, match):
    with pytest.raises(ConfigError, match=match) as info:
        parse_can_section(_can_section(mutate), CONFIG)
    assert str(info.value).startswith("devices.yaml: can.")


def test_a_consumer_timeout_of_three_heartbeat_periods_is_accepted():
    cfg = parse_can_section(_can_section(lambda d: d.update(controller_heartbeat_ms=20, drive_consumer_timeout_ms=60)),
                            CONFIG)
    assert cfg.drive_consumer_timeout_s == pytest.approx(0.06)


def test_with_interface_keeps_layout():
    cfg = load_can_config(CONFIG / "devices.yaml").with_interface("virtual", "t-")
    assert [(b.interface, b.channel) for b in cfg.buses] == [("virtual", f"t-{i}") for i in range(3)]


def test_bench_reports_the_cycle_figures():
    from hil_sim.benches.can import bench

    figures = bench(cycles=50)
    assert set(figures) == {"can_cycle_us", "can_cycle_virtual_us", "can_cycle_driver_only_us", "can_inproc_send_us",
                            "can_virtual_send_us"}  # fmt: skip
    assert all(v > 0 for v in figures.values())
    assert figures["can_cycle_us"] > figures["can_cycle_driver_only_us"]
