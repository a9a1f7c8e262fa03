"""Haptic bridge driver against the emulator through a real pty, on an explicit 1 kHz clock."""

from __future__ import annotations

import math
import time

import pytest

from drivers.haptic import FORCE_ENABLE, HapticBridge, HapticConfig
from drivers.haptic_mapping import HapticMappingParams
from hil_sim.haptic_emulator import HapticEmulator

MS = 1_000_000
DT = 0.001


class Rig:
    def __init__(self, mapping: HapticMappingParams | None = None) -> None:
        self.emu = HapticEmulator(rate_hz=1000)
        cfg = HapticConfig(port=self.emu.path, pose_timeout_ms=50, mapping=mapping or HapticMappingParams())
        self.drv = HapticBridge(cfg)
        self.drv.open()  # before the bridge talks: pyserial flushes input on open
        self.t = 0
        self.refs: list[list[float]] = []

    def _wait(self, done) -> None:  # noqa: ANN001
        deadline = time.monotonic() + 10.0
        while not done():
            assert time.monotonic() < deadline, "pty did not deliver"
            time.sleep(0.0001)

    def tick(self, n: int = 1, force: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list[float]:
        emu, drv = self.emu, self.drv
        for _ in range(n):
            self.t += MS
            emu.step(self.t)
            if emu.port.plugged and drv.port.is_open:

                def delivered() -> bool:
                    drv.poll(self.t)
                    return drv.parser.bytes_in >= emu.port.bytes_out

                self._wait(delivered)
            self.refs.append(list(drv.step(self.t, DT, *force)))
            if emu.port.plugged and drv.port.is_open:

                def answered() -> bool:
                    emu.step(self.t)
                    return emu.bytes_in >= drv.port.bytes_out

                self._wait(answered)
        return self.refs[-1]

    def close(self) -> None:
        self.drv.close()
        self.emu.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_pose_trajectory_becomes_platform_references_and_force_is_echoed(rig: Rig) -> None:
    p = rig.drv.config.mapping
    # stylus: moves while released, dead-man down at x = 5 mm, moves 50 mm in x, -30 mm in z and
    # 10 deg in yaw, holds, dead-man up, moves back home while released
    rig.emu.play_waypoints(
        [
            (0.000, (0.0, 0.0, 0.0), (0, 0, 0), 0),
            (0.050, (5.0, 0.0, 0.0), (0, 0, 0), 1),
            (0.350, (55.0, 0.0, -30.0), (0, 0, 10), 1),
            (0.900, (55.0, 0.0, -30.0), (0, 0, 10), 0),
            (1.000, (0.0, 0.0, 0.0), (0, 0, 0), 0),
        ]
    )
    rig.tick(45)
    assert rig.refs[-1] == [0.0] * 6 and not rig.drv.mapping.engaged  # the stylus moved, dead-man up
    rig.tick(800, force=(0.0, 1.0, 4.0))
    ref = rig.refs[-1]
    expected = [p.position_scale * 50.0, 0.0, p.position_scale * -30.0, 0.0, 0.0, p.orientation_scale * 10.0]
    assert ref[:3] == pytest.approx(expected[:3], abs=2e-3)  # µm wire resolution, times the scale
    assert ref[3:] == pytest.approx(expected[3:], abs=1e-2)  # Q15 quaternion resolution
    # the rate limit shaped the way there
    steps = [max(abs(a[i] - b[i]) for i in range(3)) for a, b in zip(rig.refs[1:], rig.refs[:-1], strict=False)]
    assert max(steps) <= p.rate_limit_mm_per_s * DT + 1e-9
    # force feedback: echoed back by the bridge, scaled, in the stylus frame
    assert rig.emu.force_N == pytest.approx([0.0, p.force_scale * 1.0, p.force_scale * 4.0], abs=1e-3)
    t, fx, fy, fz, flags, echo = rig.emu.forces[-1]
    assert flags & FORCE_ENABLE and echo == rig.drv.pose_seq
    rig.tick(5, force=(0.0, 0.0, 100.0))
    assert math.hypot(*rig.emu.force_N) == pytest.approx(p.force_max_N, abs=1e-3)  # clamped
    rig.tick(200)  # dead-man up at 0.9 s, stylus goes home
    assert rig.refs[-1] == ref  # reached before the release at 0.9 s, then frozen
    frozen = list(rig.refs[-1])
    rig.tick(20)
    assert rig.refs[-1] == frozen and rig.emu.position_mm == [0.0, 0.0, 0.0]
    assert rig.emu.force_N == [0.0, 0.0, 0.0] and not rig.emu.forces[-1][4] & FORCE_ENABLE
    assert rig.drv.parser.crc_errors == 0 and rig.drv.parser.seq_gaps == 0
    assert rig.drv.tx_frames == len(rig.refs)


def test_stream_loss_freezes_and_resume_does_not_jump(rig: Rig) -> None:
    rig.emu.set_pose((0, 0, 0), buttons=1)
    rig.tick(5)
    rig.emu.set_pose((40.0, 0, 0))
    rig.tick(300)
    before = list(rig.refs[-1])
    assert before[0] > 0
    rig.emu.stop_stream()
    rig.emu.set_pose((-100.0, 0, 0))  # the stylus moves while the line is silent
    rig.tick(49)
    assert rig.drv.fresh  # within pose_timeout_ms: the last pose still counts
    rig.tick(2)
    assert not rig.drv.fresh and rig.drv.pose_timeouts == 1
    frozen = list(rig.refs[-1])
    rig.tick(20)
    assert rig.refs[-1] == frozen
    assert not rig.emu.forces[-1][4] & FORCE_ENABLE
    rig.emu.resume_stream()
    rig.tick(3)
    assert rig.refs[-1] == frozen  # re-clutched where the stylus is now
    rig.emu.set_pose((-90.0, 0, 0))
    rig.tick(50)
    assert rig.refs[-1][0] == pytest.approx(frozen[0] + rig.drv.config.mapping.position_scale * 10.0, abs=2e-3)


def test_garbage_and_crc_errors_are_counted_and_tracking_continues(rig: Rig) -> None:
    rig.emu.set_pose((0, 0, 0), buttons=1)
    rig.tick(5)
    for k in range(10):
        rig.emu.inject_garbage(50)
        rig.emu.corrupt_next(2)
        rig.emu.set_pose((k + 1.0, 0, 0))
        rig.tick(30)
    p = rig.drv.parser
    assert p.crc_errors >= 10 and p.garbage_bytes >= 500 and p.lost_frames >= 20
    assert rig.drv.fresh
    assert rig.refs[-1][0] == pytest.approx(rig.drv.config.mapping.position_scale * 10.0, abs=2e-3)


def test_unplug_freezes_the_reference(rig: Rig) -> None:
    rig.emu.set_pose((0, 0, 0), buttons=1)
    rig.tick(5)
    rig.emu.set_pose((30.0, 0, 0))
    rig.tick(100)
    rig.emu.unplug()
    rig.tick(2)
    assert not rig.drv.port.is_open and rig.drv.port_errors >= 1 and not rig.drv.fresh
    frozen = list(rig.refs[-1])
    rig.tick(10)
    assert rig.refs[-1] == frozen


def test_device_not_ok_is_not_engaged(rig: Rig) -> None:
    rig.emu.device_ok = False
    rig.emu.set_pose((0, 0, 0), buttons=1)
    rig.tick(5)
    rig.emu.set_pose((30.0, 0, 0))
    rig.tick(20)
    assert rig.refs[-1] == [0.0] * 6 and not rig.drv.mapping.engaged


def test_threaded_emulator_streams_at_wall_clock() -> None:
    emu = HapticEmulator(rate_hz=500)
    drv = HapticBridge(HapticConfig(port=emu.path))
    try:
        drv.open()
        emu.set_pose((1.0, 2.0, 3.0), rpy_deg=(0, 0, 0), buttons=2)
        emu.start()
        deadline = time.monotonic() + 10
        while drv.parser.frames < 20:
            assert time.monotonic() < deadline
            drv.step(time.monotonic_ns(), DT)
            time.sleep(0.001)
        assert drv.position_mm == pytest.approx([1.0, 2.0, 3.0]) and drv.buttons == 2
        assert drv.quaternion == pytest.approx([1.0, 0.0, 0.0, 0.0])
    finally:
        drv.close()
        emu.close()


def test_bench_reports_figures() -> None:
    from hil_sim.benches.haptic import bench

    figures = bench()
    assert set(figures) == {"haptic_mapping_update_us", "haptic_step_pose_us"}
    assert all(v > 0 for v in figures.values())


def test_missing_port_never_engages(tmp_path) -> None:  # noqa: ANN001
    drv = HapticBridge(HapticConfig(port=str(tmp_path / "ttyNONE")))
    for i in range(5):
        assert drv.step(i * MS, DT, 1.0, 1.0, 1.0) == [0.0] * 6
    assert drv.port_errors == 1 and not drv.fresh and drv.tx_frames == 0
