"""NetFTSensor against the emulator over real UDP on loopback, driven in lockstep (deterministic)."""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from drivers.netft import rdt
from drivers.netft.config import FilterConfig, NetFTConfig
from drivers.netft.driver import FtFault, NetFTSensor
from hil_sim.netft_emulator import NetFTEmulator
from rtcontrol.model.platform_params import FtMount

WAIT = 5.0  # generous: a loaded CI machine


class StubSource:
    """A WrenchSource whose wrench the test sets."""

    def __init__(self) -> None:
        self.wrench = [0.0] * 6

    def sensor_wrench(self) -> list[float]:
        return self.wrench


def make_config(emu: NetFTEmulator, **over) -> NetFTConfig:
    host, port = emu.address
    base = dict(
        host=host, port=port, url=emu.http_url, counts_per_force=emu.cpf, counts_per_torque=emu.cpt,
        timeout_periods=3, filter=FilterConfig("none", 100.0), bias_on_start="none",
    )  # fmt: skip
    base.update(over)
    return NetFTConfig(**base)


@pytest.fixture
def source():
    return StubSource()


@pytest.fixture
def emu(source):
    e = NetFTEmulator(source, counts_per_force=1_000_000, counts_per_torque=1_000_000)
    yield e
    e.close()


def started(emu: NetFTEmulator, mount: FtMount | None = None, **over) -> NetFTSensor:
    drv = NetFTSensor(make_config(emu, **over), mount)
    drv.start()
    assert emu.wait_for_client(WAIT)
    return drv


def step(emu: NetFTEmulator, drv: NetFTSensor, wrench=None, orientation=None):
    """One lockstep period: the emulator emits one record, the driver takes it."""
    sent = emu.publish(wrench)
    if sent:
        assert drv.wait(WAIT)
    return drv.read(orientation)


def test_start_streams_to_the_requester_and_close_stops(emu, source):
    drv = started(emu)
    assert emu.client == ("127.0.0.1", drv.local_address[1])
    source.wrench = [1.5, -2.0, 30.0, 0.25, -0.5, 0.125]
    s = step(emu, drv)
    assert s.fresh and s.fault == FtFault.NONE and s.rdt_sequence == 1
    assert s.wrench == pytest.approx(source.wrench, abs=1e-6)
    drv.close()
    emu.handle_commands()
    assert not emu.streaming


def test_10000_samples_at_1khz_lockstep_without_gap(emu, source):
    drv = started(emu)
    last = None
    for k in range(10_000):
        fz = 20.0 * math.sin(2 * math.pi * k / 1000.0)  # 1 Hz at 1 kHz
        source.wrench = [0.001 * k, 0.0, fz, 0.0, 0.0, 0.0]
        s = step(emu, drv)
        assert s.fresh and s.age == 0
        if last is not None:
            assert s.rdt_sequence == last + 1
        last = s.rdt_sequence
        assert abs(s.wrench[2] - fz) <= 1e-6 and abs(s.wrench[0] - 0.001 * k) <= 1e-6
    c = drv.counters
    assert c.records == 10_000 and c.gaps == 0 and c.gap_events == 0 and c.dropped == 0
    assert last == 10_000 and drv.fault == FtFault.NONE
    drv.close()


def test_auto_calibration_over_http(source):
    with NetFTEmulator(source, counts_per_force=123_456, counts_per_torque=7_890) as emu:
        drv = started(emu, counts_per_force=None, counts_per_torque=None)
        assert drv.calibration.counts_per_force == 123_456 and drv.calibration.counts_per_torque == 7_890
        source.wrench = [10.0, 0.0, -5.0, 0.2, 0.0, 1.0]
        s = step(emu, drv)
        # Exact up to the quantisation of each count.
        assert s.wrench[:3] == pytest.approx(source.wrench[:3], abs=1 / 123_456)
        assert s.wrench[3:] == pytest.approx(source.wrench[3:], abs=1 / 7_890)
        drv.close()


def test_mixed_manual_and_auto_calibration(source):
    with NetFTEmulator(source, counts_per_force=1_000_000, counts_per_torque=4_000) as emu:
        drv = started(emu, counts_per_force=1_000_000.0, counts_per_torque=None)
        assert drv.calibration.counts_per_torque == 4_000
        source.wrench = [1.0, 0.0, 0.0, 0.0, 0.0, 0.5]
        assert step(emu, drv).wrench == pytest.approx(source.wrench, abs=1e-3)
        drv.close()


def test_wrong_manual_calibration_scales_the_reading(source):
    # The configured number is used as is (no hidden 1e6): a 2x counts-per-force halves the force.
    with NetFTEmulator(source, counts_per_force=1_000_000) as emu:
        drv = started(emu, counts_per_force=2_000_000.0)
        source.wrench = [0.0, 0.0, 10.0, 0.0, 0.0, 0.0]
        assert step(emu, drv).wrench[2] == pytest.approx(5.0)
        drv.close()


def test_hardware_tare_zeroes_the_reading(source):
    with NetFTEmulator(source, offset=(1.0, 2.0, -3.0, 0.1, 0.2, 0.3)) as emu:
        drv = started(emu)
        source.wrench = [0.0, 0.0, 4.0, 0.0, 0.0, 0.0]
        s = step(emu, drv)
        assert s.wrench[2] == pytest.approx(1.0, abs=1e-6)  # offset visible before the tare
        drv.tare()
        step(emu, drv)  # the emulator handles the bias command, then samples
        s = step(emu, drv)
        assert s.wrench == pytest.approx([0.0] * 6, abs=1e-6)
        source.wrench = [0.0, 0.0, 9.0, 0.0, 0.0, 0.0]
        assert step(emu, drv).wrench[2] == pytest.approx(5.0, abs=1e-6)
        drv.close()


def test_software_bias_averages_noise(source):
    with NetFTEmulator(source, offset=(0.5, -0.5, 2.0, 0.0, 0.0, 0.0), noise_N=0.2, seed=3) as emu:
        drv = started(emu, bias_on_start="software", software_bias_samples=400)
        for _ in range(400):
            assert drv.biasing
            step(emu, drv)
        assert not drv.biasing
        assert drv.software_bias[:3] == pytest.approx((0.5, -0.5, 2.0), abs=0.05)
        source.wrench = [0.0, 0.0, 7.0, 0.0, 0.0, 0.0]
        zs = [step(emu, drv).wrench[2] for _ in range(200)]
        assert float(np.mean(zs)) == pytest.approx(7.0, abs=0.05)
        drv.close()


def test_timeout_on_stall_and_recovery(emu, source):
    drv = started(emu, timeout_periods=4)
    assert step(emu, drv).fresh
    emu.stall()
    ages = []
    for _ in range(6):
        s = step(emu, drv)
        ages.append((s.fresh, s.age, s.fault))
    assert [a[1] for a in ages] == [1, 2, 3, 4, 5, 6]
    assert [a[2] for a in ages[:3]] == [FtFault.NONE] * 3
    assert all(a[2] == FtFault.TIMEOUT for a in ages[3:]) and drv.counters.timeouts == 1
    emu.stall(False)
    s = step(emu, drv)
    assert s.fresh and s.fault == FtFault.NONE and drv.counters.gaps == 0  # a stall is silence, not loss
    drv.close()


def test_timeout_when_sensor_stops_streaming(emu):
    drv = started(emu, timeout_periods=2)
    step(emu, drv)
    emu.stop_streaming()
    faults = [step(emu, drv).fault for _ in range(3)]
    assert faults == [FtFault.NONE, FtFault.TIMEOUT, FtFault.TIMEOUT]
    drv.close()


def test_never_answering_sensor_times_out(emu):
    drv = NetFTSensor(make_config(emu, timeout_periods=3))
    drv.start()  # the emulator is never published: no record ever comes
    faults = [drv.read().fault for _ in range(3)]
    assert faults == [FtFault.NONE, FtFault.NONE, FtFault.TIMEOUT]
    drv.close()


def test_status_error_latched_until_reset(emu):
    drv = started(emu)
    step(emu, drv)
    emu.set_status(0x80000004)
    s = step(emu, drv)
    assert s.fault == FtFault.STATUS and drv.latched_status == 0x80000004
    assert not drv.reset_fault()  # cause still present
    emu.set_status(0)
    s = step(emu, drv)
    assert s.status == 0 and s.fault == FtFault.STATUS  # still latched
    assert drv.reset_fault()
    assert step(emu, drv).fault == FtFault.NONE
    assert drv.counters.status_records == 1
    drv.close()


def test_status_beats_timeout(emu):
    drv = started(emu, timeout_periods=1)
    emu.set_status(1)
    step(emu, drv)
    emu.stall()
    assert step(emu, drv).fault == FtFault.STATUS
    drv.close()


def test_gaps_are_counted(emu):
    drv = started(emu)
    step(emu, drv)
    emu.drop_records(3)
    for _ in range(3):
        emu.publish()
    s = step(emu, drv)
    assert s.rdt_sequence == 5 and drv.counters.gaps == 3 and drv.counters.gap_events == 1
    drv.close()


def test_sequence_wrap_is_not_a_gap(emu):
    drv = started(emu)
    emu.rdt_sequence = 2**32 - 4  # this stream's first record is 2^32 - 3
    seqs = [step(emu, drv).rdt_sequence for _ in range(6)]
    assert seqs == [2**32 - 3, 2**32 - 2, 2**32 - 1, 0, 1, 2]
    assert drv.counters.gaps == 0 and drv.counters.out_of_order == 0 and drv.counters.records == 6
    emu.inject("out_of_order")  # rdt_sequence 0 after 2: older across the wrap
    assert drv.wait(WAIT)
    assert not drv.read().fresh and drv.counters.out_of_order == 1
    drv.close()


def test_stream_restart_is_followed(emu, source):
    drv = started(emu)
    for _ in range(2000):
        step(emu, drv)
    drv._send(rdt.CMD_START_REALTIME, 0)  # e.g. another tool re-requested: rdt_sequence restarts at 1
    for expected in (1, 2):
        s = step(emu, drv)
        assert s.fresh and s.rdt_sequence == expected
    for _ in range(5):  # a restart after a short stream, too
        step(emu, drv)
    drv._send(rdt.CMD_START_REALTIME, 0)
    assert step(emu, drv).rdt_sequence == 1 and step(emu, drv).fresh
    assert drv.counters.restarts == 2 and drv.counters.out_of_order == 0
    drv.close()


@pytest.mark.parametrize("kind,counter", [
    ("short", "short"), ("long", "long"), ("garbage", None), ("out_of_order", "out_of_order"),
    ("duplicate", "duplicates"),
])  # fmt: skip
def test_malformed_datagrams_are_dropped_and_counted(emu, source, kind, counter):
    drv = started(emu)
    source.wrench = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    for _ in range(5):  # out_of_order resends rdt_sequence 3: older, and not a new stream's 1
        step(emu, drv)
    emu.inject(kind)
    assert drv.wait(WAIT)
    s = drv.read()
    assert not s.fresh and s.wrench[2] == pytest.approx(1.0)
    c = drv.counters
    if counter is None:
        assert c.short + c.long == 1
    else:
        assert getattr(c, counter) == 1
    assert c.dropped == 1 and c.records == 5
    assert step(emu, drv).fresh  # the stream carries on
    drv.close()


def test_foreign_source_counted_when_not_kernel_filtered(emu, source):
    drv = started(emu, kernel_filter=False)
    step(emu, drv)
    emu.inject("foreign")
    assert drv.wait(WAIT)
    s = drv.read()
    assert not s.fresh and drv.counters.foreign == 1 and s.wrench[0] == 0.0
    s = step(emu, drv)
    assert s.fresh and s.rdt_sequence == 2
    drv.close()


def test_foreign_source_never_reaches_a_connected_socket(emu):
    drv = started(emu)
    step(emu, drv)
    emu.inject("foreign")
    s = step(emu, drv)
    assert s.fresh and s.rdt_sequence == 2 and s.wrench[0] == 0.0 and drv.counters.dropped == 0
    drv.close()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.binary(max_size=80), min_size=1, max_size=8))
def test_driver_survives_arbitrary_datagrams(emu, datagrams):
    drv = NetFTSensor(make_config(emu, kernel_filter=False))
    drv.start()
    emu.handle_commands()
    try:
        for d in datagrams:
            emu.sock.sendto(d, drv.local_address)
        drv.wait(WAIT)
        # loopback delivers in order; read until every datagram is accounted for
        for _ in range(100):
            drv.read()
            c = drv.counters
            if c.records + c.dropped == len(datagrams):
                break
            drv.wait(0.05)
        c = drv.counters
        assert c.records + c.dropped == len(datagrams)
        assert c.short == sum(len(d) < 36 for d in datagrams) and c.long == sum(len(d) > 36 for d in datagrams)
    finally:
        drv.close()


def test_sample_count_is_honoured(emu):
    drv = NetFTSensor(make_config(emu))
    drv.start()
    drv._send(rdt.CMD_START_REALTIME, 3)  # restart with a finite count
    emu.handle_commands()
    sent = [emu.publish() for _ in range(5)]
    assert sent == [True, True, True, False, False] and not emu.streaming
    drv.close()


def test_platform_frame_and_gravity_compensation_follow_the_pose(source):
    mount = FtMount((0.0, 0.0, 0.015), (0.0, 0.0, math.radians(30)), (1.0,) * 3, (1.0,) * 3, 0.12, (0.0, 0.0, 0.03))
    g = 9.81

    def reading(pose, contact):
        r_sb = Rotation.from_euler("xyz", pose).as_matrix() @ Rotation.from_euler("xyz", mount.rpy).as_matrix()
        f = r_sb.T @ np.array([0.0, 0.0, -mount.tool_mass * g])
        return list(np.concatenate([f, np.cross(mount.tool_com, f)]) + contact)

    with NetFTEmulator(source) as emu:
        drv = started(emu, mount)
        level = (0.0, 0.0, 0.0)
        source.wrench = reading(level, np.zeros(6))
        # hardware tare at the level pose: the tool weight there becomes zero
        step(emu, drv, orientation=level)
        drv.tare()
        step(emu, drv, orientation=level)
        s = step(emu, drv, orientation=level)
        assert s.wrench == pytest.approx([0.0] * 6, abs=1e-5)
        # tilt: uncompensated, the tool weight would show; compensated, it does not
        tilt = (0.1, -0.15, 0.2)
        contact = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])
        source.wrench = reading(tilt, contact)
        s = step(emu, drv, orientation=tilt)
        f_plate = Rotation.from_euler("xyz", mount.rpy).as_matrix() @ contact[:3]
        assert s.wrench[:3] == pytest.approx(list(f_plate), abs=1e-5)
        assert s.fz_base == pytest.approx((Rotation.from_euler("xyz", tilt).as_matrix() @ f_plate)[2], abs=1e-5)
        assert abs(s.sensor[0]) > 0.1  # the raw sensor-frame reading did contain tool weight change
        drv.close()


def test_filter_runs_every_period(source):
    with NetFTEmulator(source) as emu:
        drv = started(emu, filter=FilterConfig("first_order", 10.0))
        source.wrench = [0.0, 0.0, 10.0, 0.0, 0.0, 0.0]
        ys = [step(emu, drv).wrench[2] for _ in range(200)]
        a = 1 - math.exp(-2 * math.pi * 10.0 / 1000.0)
        assert ys[0] == pytest.approx(10.0 * a)
        assert ys == sorted(ys) and ys[-1] == pytest.approx(10.0 * (1 - (1 - a) ** 200))
        drv.close()


def test_free_running_emulator_streams_on_its_own(source):
    with NetFTEmulator(source, rate_hz=1000.0) as emu:
        emu.start()
        drv = NetFTSensor(make_config(emu))
        drv.start()
        got = 0
        for _ in range(2000):
            if drv.wait(WAIT) and drv.read().fresh:
                got += 1
            if got >= 50:
                break
        assert got >= 50 and drv.counters.dropped == 0
        assert drv.sample.ft_sequence >= drv.sample.rdt_sequence  # internal samples run before streaming
        drv.close()


def test_read_before_start_and_closed_socket_do_not_crash(emu):
    drv = NetFTSensor(make_config(emu, timeout_periods=2))
    assert not drv.read().fresh
    drv.start()
    drv.close()
    drv.close()
    assert not drv.read().fresh


def test_icmp_unreachable_is_counted_not_raised():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # no one listens: the start request bounces with ICMP port unreachable
    cfg = NetFTConfig(host="127.0.0.1", port=port, counts_per_force=1e6, counts_per_torque=1e6,
                      bias_on_start="none", timeout_periods=2)  # fmt: skip
    drv = NetFTSensor(cfg)
    drv.start()
    drv.wait(1.0)
    assert drv.read().fault == FtFault.NONE
    assert drv.read().fault == FtFault.TIMEOUT
    assert drv.counters.socket_errors <= 1
    drv.close()


def test_gravity_terms_follow_every_orientation_change_also_when_the_same_pose_objects_repeat(source):
    """read() recomputes the orientation's gravity terms only when the pose floats were replaced (FK ran):
    equal values in new objects, a change back, and -0.0 after 0.0 all land where set_orientation puts them."""
    from drivers.netft.frames import WrenchFrames

    mount = FtMount((0.0, 0.0, 0.015), (0.0, 0.0, 0.5), (1.0,) * 3, (1.0,) * 3, 0.12, (0.0, 0.0, 0.03))
    with NetFTEmulator(source) as emu:
        drv = started(emu, mount)
        tilt = (0.1, -0.15, 0.2)
        poses = [(0.0, 0.0, 0.0), tilt, tilt, (0.0, 0.0, 0.0), tuple(v * 1.0 + 0.0 for v in tilt),
                 (-0.0, 0.0, 0.0), (0.0, 0.2, 0.0), (0.0, 0.2, 0.0)]
        for pose in poses:
            step(emu, drv, orientation=pose)
            ref = WrenchFrames(mount)
            ref.set_orientation(*pose)
            assert drv.frames._ez_plate == ref._ez_plate and drv.frames.tool_gravity() == ref.tool_gravity()  # noqa: SLF001
            assert [math.copysign(1.0, v) for v in drv.frames._ez_plate] == [  # noqa: SLF001
                math.copysign(1.0, v) for v in ref._ez_plate]  # noqa: SLF001
        drv.close()
