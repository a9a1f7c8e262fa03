"""E-stop interface board emulator behind a pty: button, relay state machine, heartbeat, fault injection.

Board model (docs/serial-protocols.md, "E-stop board relay logic"):
* Power-up: relay OPEN (a safety relay with manual reset), button as wired (released by default).
* Button pressed -> relay opens at once (hardwired, independent of the serial line) and a STATUS
  frame goes out immediately (plus the periodic heartbeat at `heartbeat_hz`).
* Button released -> nothing else changes: the relay stays open.
* CONTROL frame with RESET_REQUEST -> relay closes if the button is released, otherwise the
  request is refused (ST_RESET_REFUSED set until the next accepted reset).
* `amplifier_power` is the relay contact the drive emulators read; serial-line faults (heartbeat
  stopped, garbage, unplug) do not change it, as on the real board.

Time is integer nanoseconds (time.monotonic_ns() or a lockstep clock) passed to `step(now_ns)`;
`start()` runs the same step in a thread on the wall clock for drills and cross-process runs.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Iterable

from drivers.estop import (
    CMD_RESET_REQUEST,
    CONTROL,
    MSG_CONTROL,
    MSG_STATUS,
    ST_BUTTON_PRESSED,
    ST_RELAY_CLOSED,
    ST_RESET_REFUSED,
    STATUS,
)
from drivers.serialframe import FrameEncoder, FrameParser
from hil_sim.serial_pty import PtyPort

ACTIONS = ("press", "release", "stop_heartbeat", "resume_heartbeat", "garbage", "corrupt", "unplug")


class EStopEmulator:
    """One e-stop board. The driver opens `path`."""

    def __init__(
        self,
        heartbeat_hz: float = 100.0,
        *,
        relay_closed: bool = False,
        report_on_change: bool = True,
        seed: int = 0,
    ) -> None:
        self.port = PtyPort()
        self.path = self.port.path
        self.period_ns = int(round(1e9 / heartbeat_hz))
        self.report_on_change = report_on_change
        self.button_pressed = False
        self.relay_closed = relay_closed
        self.reset_refused = False
        self.heartbeat_enabled = True
        self.ack_seq = 0  # last CONTROL sequence received from the controller
        self.last_control_ns: int | None = None
        self.resets_received = 0
        self.resets_refused = 0
        self.frames_sent = 0
        self.controller_crc_errors = 0
        self._encoder = FrameEncoder(MSG_STATUS, STATUS)
        self._parser = FrameParser({MSG_CONTROL: CONTROL.size})
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self._now_ns = 0
        self._relay_opened_ns = 0
        self.power_hold_ns = 0  # wall clock: Simulator.start_board_threads (see amplifier_power)
        self._t0_ns: int | None = None
        self._next_hb_ns: int | None = None
        self._script: list[tuple[int, str, object]] = []  # absolute times
        self._pending: list[tuple[float, str, object]] = []  # relative to the next step
        self._corrupt: list[int | None] = []  # forged flags for the next corrupted frames
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._reported_flags: int | None = None  # the flags of the last STATUS written
        self._news_unsettled = False  # a STATUS with new flags written since settle_news()

    # -- outputs other emulators read -------------------------------------------------------
    @property
    def amplifier_power(self) -> bool:
        """True while the relay is closed, and for `power_hold_ns` after it opens (the CAN drive emulators cut
        their amplifiers otherwise). The hold is the drives' DC link riding through the relay's release: on
        the platform the board's STATUS (microseconds) reaches the controller before a drive reports the
        undervoltage (milliseconds). Lockstep holds 0 (deterministic, as before); wall clock sets it."""
        if self.relay_closed:
            return True
        return self.power_hold_ns > 0 and self._now_ns - self._relay_opened_ns < self.power_hold_ns

    @property
    def bytes_in(self) -> int:
        """Bytes received from the controller so far (tests use it to wait for the pty)."""
        return self._parser.bytes_in

    # -- scripted and immediate inputs -----------------------------------------------------
    def press(self) -> None:
        with self._lock:
            changed = not self.button_pressed or self.relay_closed
            self.button_pressed = True
            if self.relay_closed:
                self._relay_opened_ns = self._now_ns
            self.relay_closed = False
            if changed and self.report_on_change:
                self._send_status()

    def release(self) -> None:
        with self._lock:
            changed = self.button_pressed
            self.button_pressed = False
            if changed and self.report_on_change:
                self._send_status()

    def stop_heartbeat(self) -> None:
        """The board goes silent (firmware hang, cable cut on the data lines only)."""
        with self._lock:
            self.heartbeat_enabled = False

    def resume_heartbeat(self) -> None:
        with self._lock:
            self.heartbeat_enabled = True
            self._next_hb_ns = None

    def inject_garbage(self, data: bytes | int = 64) -> None:
        """Write raw bytes (or n pseudo-random bytes) onto the line now."""
        with self._lock:
            raw = data if isinstance(data, bytes) else bytes(self._rng.randrange(256) for _ in range(data))
            self.port.write(raw)

    def corrupt_next(self, frames: int = 1, forged_flags: int | None = None) -> None:
        """The next `frames` STATUS frames go out with a broken CRC, optionally claiming `forged_flags`."""
        with self._lock:
            self._corrupt.extend([forged_flags] * frames)

    def unplug(self) -> None:
        """Pull the cable: the pty master is closed and the driver's port hangs up."""
        with self._lock:
            self.port.unplug()

    def script(self, events: Iterable[tuple[float, str] | tuple[float, str, object]]) -> None:
        """Queue (t_s, action[, arg]) events, t_s relative to the next `step()`; actions in ACTIONS."""
        with self._lock:
            for ev in events:
                if ev[1] not in ACTIONS:
                    raise ValueError(f"unknown e-stop emulator action {ev[1]!r} (expected one of {', '.join(ACTIONS)})")
                self._pending.append((float(ev[0]), ev[1], ev[2] if len(ev) > 2 else None))

    # -- time -------------------------------------------------------------------------------
    def step(self, now_ns: int) -> None:
        """Advance the board to `now_ns`: scripted events, controller frames, heartbeat."""
        with self._lock:
            self._now_ns = now_ns
            if self._t0_ns is None:
                self._t0_ns = now_ns
            if self._pending:
                for t_s, action, arg in self._pending:
                    self._script.append((now_ns + int(t_s * 1e9), action, arg))
                self._pending.clear()
                self._script.sort(key=lambda e: e[0])
            while self._script and self._script[0][0] <= now_ns:
                _, action, arg = self._script.pop(0)
                self._do(action, arg)
            self._receive(now_ns)
            due = self._next_hb_ns is None or now_ns >= self._next_hb_ns
            if due and self.heartbeat_enabled and self.port.plugged:
                self._send_status()
                nxt = (self._next_hb_ns or now_ns) + self.period_ns
                self._next_hb_ns = nxt if nxt > now_ns else now_ns + self.period_ns  # no burst after a stall

    def start(self, interval_s: float = 0.0005) -> None:
        """Run `step(time.monotonic_ns())` in a daemon thread until `stop()`."""
        if self._thread is not None:
            return
        self._stop.clear()

        def run() -> None:
            while not self._stop.is_set():
                self.step(time.monotonic_ns())
                time.sleep(interval_s)

        self._thread = threading.Thread(target=run, name="estop-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=5)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.port.unplug()

    def __enter__(self) -> EStopEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------
    def _do(self, action: str, arg: object) -> None:
        if action == "press":
            self.press()
        elif action == "release":
            self.release()
        elif action == "stop_heartbeat":
            self.stop_heartbeat()
        elif action == "resume_heartbeat":
            self.resume_heartbeat()
        elif action == "garbage":
            self.inject_garbage(arg if isinstance(arg, bytes | int) else 64)
        elif action == "corrupt":
            self.corrupt_next(arg if isinstance(arg, int) else 1)
        elif action == "unplug":
            self.unplug()

    def _flags(self) -> int:
        return (
            (ST_BUTTON_PRESSED if self.button_pressed else 0)
            | (ST_RELAY_CLOSED if self.relay_closed else 0)
            | (ST_RESET_REFUSED if self.reset_refused else 0)
        )

    def _send_status(self) -> None:
        if not self.port.plugged:
            return
        uptime_ms = ((self._now_ns - (self._t0_ns or 0)) // 1_000_000) & 0xFFFFFFFF
        if self._corrupt:
            forged = self._corrupt.pop(0)
            frame = bytearray(
                self._encoder.encode(self._flags() if forged is None else forged, 0, self.ack_seq, uptime_ms)
            )
            frame[-1] ^= 0x5A  # the receiver must reject it whatever the payload claims
        else:
            frame = self._encoder.encode(self._flags(), 0, self.ack_seq, uptime_ms)
        self.port.write(frame)
        self.frames_sent += 1
        if self._flags() != self._reported_flags:
            self._reported_flags = self._flags()
            self._news_unsettled = True

    def settle_news(self) -> None:
        """Settle the pty (PtyPort.settle) only if a STATUS with new flags went out since the last call.

        Wall clock: a press, a release or a reset must reach the controller in the cycle it happened (the
        drills' same-cycle detection); a heartbeat repeating the flags need not, and waiting for the tty's
        worker costs milliseconds now and then on this VM (measured max 36 ms inside one cycle).
        """
        if self._news_unsettled:
            self._news_unsettled = False
            self.port.settle()

    def _receive(self, now_ns: int) -> None:
        data = self.port.read()
        if not data:
            return
        p = self._parser
        p.feed(data)
        while p.next_frame() >= 0:
            command, _, _ack = CONTROL.unpack_from(p.buffer, p.payload_offset)
            self.ack_seq = p.seq
            self.last_control_ns = now_ns
            if command & CMD_RESET_REQUEST:
                self._reset_request()
        self.controller_crc_errors = p.crc_errors

    def _reset_request(self) -> None:
        self.resets_received += 1
        if self.button_pressed:
            self.resets_refused += 1
            self.reset_refused = True
        else:
            self.reset_refused = False
            self.relay_closed = True
        self._send_status()
