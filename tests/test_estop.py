"""E-stop driver against the board emulator through a real pty, on an explicit clock.

The pty delivers bytes asynchronously, so each tick waits (wall-clock, generous) until every byte one
side wrote has been read by the other, and only then evaluates the driver at the tick's time: the
timing logic sees exactly the simulated clock, whatever the machine load.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import serial

from drivers.estop import (
    CMD_RESET_REQUEST,
    CONTROL,
    MSG_CONTROL,
    ST_RELAY_CLOSED,
    EStopBoard,
    EStopConfig,
    EStopReason,
)
from drivers.serialframe import encode_frame
from hil_sim.estop_emulator import EStopEmulator
from rtcontrol.core.errors import ConfigError

MS = 1_000_000
REPO = Path(__file__).resolve().parents[1]


class Rig:
    """Board emulator + driver on one simulated clock, 1 ms ticks."""

    def __init__(self, timeout_ms: float = 50.0, **emu_kw: object) -> None:
        self.emu = EStopEmulator(**emu_kw)  # type: ignore[arg-type]
        self.drv = EStopBoard(EStopConfig(port=self.emu.path, heartbeat_timeout_ms=timeout_ms))
        self.t = 0
        self.hb_times: list[int] = []  # simulated times at which the board sent a frame
        self.drv.poll(0)  # opens the port (pyserial flushes its input on open) before the board talks

    def _wait(self, done, what: str) -> None:  # noqa: ANN001
        deadline = time.monotonic() + 10.0
        while not done():
            if time.monotonic() > deadline:
                raise AssertionError(f"pty did not deliver: {what}")
            time.sleep(0.0002)

    def sync(self) -> None:
        """Deliver everything in flight both ways at the current simulated time."""
        emu, drv = self.emu, self.drv
        for _ in range(3):  # board answer to a reset -> driver ack -> board
            if emu.port.plugged and drv.port.is_open:

                def board_to_driver() -> bool:
                    drv.poll(self.t)
                    return drv.parser.bytes_in >= emu.port.bytes_out or not drv.port.is_open

                self._wait(board_to_driver, "board -> driver")

                def driver_to_board() -> bool:
                    emu.step(self.t)
                    return emu.bytes_in >= drv.port.bytes_out

                before = emu.port.bytes_out
                self._wait(driver_to_board, "driver -> board")
                if emu.port.bytes_out == before:
                    break
            else:
                emu.step(self.t)
                drv.poll(self.t)
                break
        drv.poll(self.t)

    def tick(self, ms: int = 1) -> None:
        for _ in range(ms):
            self.t += MS
            sent = self.emu.frames_sent
            self.emu.step(self.t)
            if self.emu.frames_sent != sent:
                self.hb_times.append(self.t)
            self.sync()

    def run_until(self, cond, limit_ms: int) -> int:  # noqa: ANN001
        for _ in range(limit_ms):
            if cond():
                return self.t
            self.tick()
        raise AssertionError("condition not reached")

    def armed(self) -> Rig:
        """Heartbeats flowing, reset done, relay closed, e-stop clear."""
        self.tick(20)
        assert self.drv.reset(self.t)
        self.tick(2)
        assert not self.drv.pressed and self.drv.reason == EStopReason.NONE
        return self

    def close(self) -> None:
        self.drv.close()
        self.emu.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_starts_pressed_and_needs_a_reset(rig: Rig) -> None:
    assert rig.drv.poll(0) and rig.drv.reason & EStopReason.HEARTBEAT_LOST
    assert not rig.drv.reset(0)  # nothing heard from the board yet
    rig.tick(20)
    assert rig.drv.healthy and not rig.drv.button_pressed
    assert rig.drv.pressed and rig.drv.reason & EStopReason.BOARD_RELAY_OPEN  # power-up: relay open
    assert not rig.emu.amplifier_power
    assert rig.drv.reset(rig.t)
    assert rig.drv.pressed  # until the board confirms its relay closed
    rig.tick(2)
    assert rig.emu.amplifier_power and rig.drv.relay_closed
    assert not rig.drv.pressed and rig.drv.reason == EStopReason.NONE
    assert rig.emu.ack_seq == rig.drv._control.seq - 1  # the board saw our latest ack
    assert rig.drv.parser.crc_errors == 0 and rig.drv.parser.seq_gaps == 0


@pytest.mark.parametrize("report_on_change", [True, False])
def test_press_seen_within_one_heartbeat_period_and_latches(report_on_change: bool) -> None:
    rig = Rig(report_on_change=report_on_change)
    try:
        rig.armed()
        rig.tick(3)  # press between heartbeats
        t_press = rig.t
        rig.emu.press()
        assert not rig.emu.amplifier_power  # the relay opens in hardware, at once
        t_seen = rig.run_until(lambda: rig.drv.pressed, 50)
        assert 0 <= t_seen - t_press <= rig.emu.period_ns
        assert rig.drv.reason & EStopReason.BUTTON and rig.drv.reason & EStopReason.BOARD_RELAY_OPEN
        assert not rig.drv.reset(rig.t)  # the button is still pressed
        rig.emu.release()
        rig.tick(15)
        assert not rig.drv.button_pressed
        assert rig.drv.pressed and rig.drv.reason & EStopReason.BUTTON  # latched after the release
        assert not rig.emu.amplifier_power  # and the board keeps power off
        assert rig.drv.reset(rig.t)
        rig.tick(2)
        assert not rig.drv.pressed and rig.emu.amplifier_power
        assert rig.drv.resets_refused == 1 and rig.emu.resets_refused == 0
    finally:
        rig.close()


def test_short_press_between_polls_still_latches(rig: Rig) -> None:
    rig.armed()
    rig.emu.press()
    rig.emu.release()  # both STATUS frames arrive in one poll
    rig.tick(2)
    assert rig.drv.pressed and rig.drv.reason & EStopReason.BUTTON


def test_board_refuses_reset_while_pressed(rig: Rig) -> None:
    rig.armed()
    rig.emu.press()
    rig.tick(2)
    # bypass the driver's own check: a raw reset request straight onto the line
    with serial.serial_for_url(rig.emu.path, timeout=0) as ser:
        ser.write(encode_frame(MSG_CONTROL, 500, CONTROL.pack(CMD_RESET_REQUEST, 0, 0)))
        deadline = time.monotonic() + 10
        while rig.emu.resets_received == 1 and time.monotonic() < deadline:
            rig.emu.step(rig.t)
            time.sleep(0.0005)
    assert rig.emu.resets_refused == 1 and not rig.emu.amplifier_power and rig.emu.reset_refused
    rig.tick(2)
    assert rig.drv.reset_refused and rig.drv.pressed


def test_heartbeat_loss_is_an_estop_within_the_bound(rig: Rig) -> None:
    rig.armed()
    rig.tick(7)
    rig.emu.stop_heartbeat()
    last_hb = rig.hb_times[-1]
    t_seen = rig.run_until(lambda: rig.drv.pressed, 200)
    timeout_ns = 50 * MS
    assert timeout_ns < t_seen - last_hb <= timeout_ns + MS  # one 1 ms poll of resolution
    assert rig.drv.reason & EStopReason.HEARTBEAT_LOST and not rig.drv.healthy
    assert rig.drv.heartbeat_timeouts == 1
    assert rig.emu.amplifier_power  # the board's relay is not the driver's to open
    rig.emu.resume_heartbeat()
    rig.tick(5)
    assert rig.drv.healthy and rig.drv.pressed  # latched until the supervisor resets
    assert rig.drv.reset(rig.t)
    rig.tick(1)
    assert not rig.drv.pressed


def test_garbage_and_isolated_crc_errors_are_counted_without_an_estop(rig: Rig) -> None:
    rig.armed()
    for _ in range(5):
        rig.emu.inject_garbage(40)
        rig.emu.corrupt_next(1)  # one bad heartbeat, then good ones
        rig.tick(25)
    p = rig.drv.parser
    assert p.crc_errors >= 5 and p.garbage_bytes >= 200
    assert p.seq_gaps >= 5  # the corrupted frames are missing from the sequence
    assert not rig.drv.pressed and rig.drv.healthy


def test_forged_release_with_bad_crc_is_not_believed(rig: Rig) -> None:
    rig.armed()
    rig.emu.press()
    rig.tick(2)
    # the board is pressed; frames claiming "released, relay closed" arrive with broken CRCs, among garbage
    for _ in range(2):
        rig.emu.inject_garbage(30)
        rig.emu.corrupt_next(1, forged_flags=ST_RELAY_CLOSED)
        rig.tick(10)
    assert rig.drv.button_pressed and not rig.drv.relay_closed and rig.drv.pressed
    assert rig.drv.parser.crc_errors >= 2 and rig.drv.parser.garbage_bytes >= 60
    assert not rig.drv.reset(rig.t)


def test_consecutive_crc_errors_break_the_stream(rig: Rig) -> None:
    rig.armed()
    rig.emu.corrupt_next(3)
    t_seen = rig.run_until(lambda: rig.drv.pressed, 100)
    assert rig.drv.reason & EStopReason.CRC_STREAM_BROKEN
    assert t_seen < rig.hb_times[-1] + 50 * MS  # before the heartbeat timeout would have fired
    rig.tick(12)  # good frames again
    assert rig.drv.healthy and rig.drv.pressed
    assert rig.drv.reset(rig.t)


def test_unplug_is_an_estop_and_blocks_reset(rig: Rig) -> None:
    rig.armed()
    rig.emu.unplug()
    rig.tick(1)
    assert rig.drv.pressed and rig.drv.reason & EStopReason.PORT_CLOSED
    assert rig.drv.port_errors >= 1 and not rig.drv.port.is_open
    rig.tick(60)
    assert rig.drv.reason & EStopReason.HEARTBEAT_LOST
    assert not rig.drv.reset(rig.t)


def test_scripted_drill_runs_on_the_emulator_thread() -> None:
    emu = EStopEmulator(heartbeat_hz=100)
    drv = EStopBoard(EStopConfig(port=emu.path))
    try:
        emu.start()

        def poll_until(cond, limit_s: float = 10.0) -> None:  # noqa: ANN001
            deadline = time.monotonic() + limit_s
            while not cond():
                assert time.monotonic() < deadline, "timed out"
                drv.poll(time.monotonic_ns())
                time.sleep(0.0005)

        poll_until(lambda: drv.healthy)
        assert drv.reset(time.monotonic_ns())
        poll_until(lambda: not drv.pressed)
        emu.script([(0.05, "press"), (0.10, "release")])
        poll_until(lambda: drv.pressed)
        poll_until(lambda: not drv.button_pressed)
        assert drv.pressed  # latched
        assert drv.reset(time.monotonic_ns())
        poll_until(lambda: not drv.pressed)
    finally:
        drv.close()
        emu.close()


def test_config_from_devices_yaml(tmp_path: Path) -> None:
    cfg = EStopConfig.from_yaml(REPO / "config" / "devices.yaml")
    assert cfg.heartbeat_timeout_ms == 50 and cfg.heartbeat_hz == 100
    bad = tmp_path / "devices.yaml"
    bad.write_text("estop:\n  port: /dev/ttyUSB0\n  heartbeat_timeout_ms: 5\n")
    with pytest.raises(ConfigError, match=r"estop\.heartbeat_timeout_ms.*heartbeat period"):
        EStopConfig.from_yaml(bad)
    bad.write_text("estop:\n  heartbeat_timout_ms: 50\n")
    with pytest.raises(ConfigError, match="unknown key"):
        EStopConfig.from_yaml(bad)


def test_bench_reports_figures() -> None:
    from hil_sim.benches.estop import bench

    figures = bench()
    assert set(figures) == {"estop_poll_idle_us", "estop_poll_status_us"}
    assert all(v > 0 for v in figures.values())


def test_missing_port_is_pressed_and_retried_at_the_reconnect_interval(tmp_path: Path) -> None:
    drv = EStopBoard(EStopConfig(port=str(tmp_path / "ttyNONE"), reconnect_interval_ms=100))
    assert drv.poll(0) and drv.reason & EStopReason.PORT_CLOSED
    assert drv.port_errors == 1
    for t_ms in range(1, 100):
        drv.poll(t_ms * MS)
    assert drv.port_errors == 1  # no re-open attempt inside the interval (opening is not cycle work)
    drv.poll(100 * MS)
    assert drv.port_errors == 2 and not drv.reset(100 * MS)


def test_writes_off_cycle_go_out_on_the_writer_thread_and_reach_the_board() -> None:
    import threading

    rig = Rig()
    writers: list[str] = []
    write = rig.drv.port.write

    def recording_write(data):  # noqa: ANN001, ANN202
        writers.append(threading.current_thread().name)
        return write(data)

    rig.drv.port.write = recording_write  # type: ignore[method-assign]
    try:
        rig.drv.writes_off_cycle(True)
        rig.tick(20)
        assert rig.drv.reset(rig.t)  # the reset request: queued for the writer, not written here
        deadline = time.monotonic() + 10.0
        while not (rig.drv.relay_closed and rig.emu.ack_seq == rig.drv._control.seq - 1):
            assert time.monotonic() < deadline, "the writer thread's frames did not reach the board"
            time.sleep(0.001)
            rig.tick()
        assert not rig.drv.pressed and rig.emu.amplifier_power
        assert writers and set(writers) == {"estop-writer"}  # nothing written on the cycle's thread
        rig.drv.writes_off_cycle(False)
        assert not any(t.name == "estop-writer" for t in threading.enumerate())
        writers.clear()
        rig.tick(12)  # heartbeats acked in poll() again
        assert writers and set(writers) == {threading.current_thread().name}
    finally:
        rig.close()
