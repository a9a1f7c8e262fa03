"""Haptic bridge emulator behind a pty: scripted stylus trajectories out, force feedback in.

The bridge sends a POSE frame every 1/rate_hz (default 1 kHz) from its current stylus state, which a
test sets directly (`set_pose`) or plays from a trajectory (`play`: a function of the time since
playback started, or `play_waypoints`: linear interpolation). Force frames from the controller are
applied as the device's output force (`force_N`, stylus frame), dropped to zero when FORCE_ENABLE
is clear or no frame came for `force_timeout_ms` (the bridge's own fail-safe). Fault injection:
stop the stream, garbage, corrupted CRCs, unplug.

Time is integer nanoseconds passed to `step(now_ns)`; `start()` runs it in a thread on the wall clock.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

from drivers.haptic import FORCE, FORCE_ENABLE, MSG_FORCE, MSG_POSE, POSE, POSE_DEVICE_OK, POSE_FORCE_ACTIVE, Q15
from drivers.haptic_mapping import quat_from_rpy
from drivers.serialframe import FrameEncoder, FrameParser
from hil_sim.serial_pty import PtyPort

# a trajectory maps seconds since playback start to (position_mm, quaternion wxyz, buttons) or None (= finished)
Trajectory = Callable[[float], tuple[Sequence[float], Sequence[float], int] | None]


class HapticEmulator:
    """One haptic bridge with its stylus. The driver opens `path`."""

    def __init__(self, rate_hz: float = 1000.0, *, force_timeout_ms: float = 50.0, seed: int = 0) -> None:
        self.port = PtyPort()
        self.path = self.port.path
        self.period_ns = int(round(1e9 / rate_hz))
        self.force_timeout_ns = int(force_timeout_ms * 1e6)
        self.position_mm = [0.0, 0.0, 0.0]
        self.quaternion = [1.0, 0.0, 0.0, 0.0]
        self.buttons = 0
        self.device_ok = True
        self.streaming = True
        self.force_N = [0.0, 0.0, 0.0]  # what the device outputs now (stylus frame)
        self.forces: deque[tuple[int, float, float, float, int, int]] = deque(
            maxlen=20000
        )  # (t, fx, fy, fz, flags, echo)
        self.frames_sent = 0
        self._encoder = FrameEncoder(MSG_POSE, POSE)
        self._parser = FrameParser({MSG_FORCE: FORCE.size})
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self._traj: Trajectory | None = None
        self._traj_t0: int | None = None
        self._corrupt = 0
        self._now_ns = 0
        self._t0_ns: int | None = None
        self._next_ns: int | None = None
        self._last_force_ns: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def bytes_in(self) -> int:
        return self._parser.bytes_in

    @property
    def parser(self) -> FrameParser:
        """Counters of the controller -> bridge stream."""
        return self._parser

    # -- stylus --------------------------------------------------------------------------------
    def set_pose(
        self,
        position_mm: Sequence[float] | None = None,
        quaternion: Sequence[float] | None = None,
        buttons: int | None = None,
        rpy_deg: Sequence[float] | None = None,
    ) -> None:
        with self._lock:
            if position_mm is not None:
                self.position_mm[:] = [float(v) for v in position_mm]
            if rpy_deg is not None:
                quaternion = quat_from_rpy(*(math.radians(a) for a in rpy_deg))
            if quaternion is not None:
                self.quaternion[:] = [float(v) for v in quaternion]
            if buttons is not None:
                self.buttons = int(buttons)

    def play(self, trajectory: Trajectory) -> None:
        """Follow `trajectory(t_s)` from the next step on, until it returns None."""
        with self._lock:
            self._traj = trajectory
            self._traj_t0 = None

    def play_waypoints(self, waypoints: Sequence[tuple[float, Sequence[float], Sequence[float], int]]) -> None:
        """(t_s, position_mm, rpy_deg, buttons) points, linear in position and rpy, buttons held from each point."""
        pts = sorted(waypoints, key=lambda w: w[0])
        if not pts:
            raise ValueError("play_waypoints needs at least one waypoint")

        def traj(t: float) -> tuple[list[float], tuple[float, ...], int] | None:
            if t > pts[-1][0]:
                return None
            j = 0
            while j + 1 < len(pts) and pts[j + 1][0] <= t:
                j += 1
            t0, p0, a0, b0 = pts[j]
            t1, p1, a1, _ = pts[j + 1] if j + 1 < len(pts) else pts[j]
            u = 0.0 if t1 <= t0 else min(max((t - t0) / (t1 - t0), 0.0), 1.0)
            pos = [p0[i] + u * (p1[i] - p0[i]) for i in range(3)]
            rpy = [math.radians(a0[i] + u * (a1[i] - a0[i])) for i in range(3)]
            return pos, quat_from_rpy(*rpy), b0

        self.play(traj)

    # -- faults --------------------------------------------------------------------------------
    def stop_stream(self) -> None:
        with self._lock:
            self.streaming = False

    def resume_stream(self) -> None:
        with self._lock:
            self.streaming = True
            self._next_ns = None

    def inject_garbage(self, data: bytes | int = 64) -> None:
        with self._lock:
            raw = data if isinstance(data, bytes) else bytes(self._rng.randrange(256) for _ in range(data))
            self.port.write(raw)

    def corrupt_next(self, frames: int = 1) -> None:
        with self._lock:
            self._corrupt += frames

    def unplug(self) -> None:
        with self._lock:
            self.port.unplug()

    # -- time ----------------------------------------------------------------------------------
    def step(self, now_ns: int) -> None:
        with self._lock:
            self._now_ns = now_ns
            if self._t0_ns is None:
                self._t0_ns = now_ns
            if self._traj is not None:
                if self._traj_t0 is None:
                    self._traj_t0 = now_ns
                sample = self._traj((now_ns - self._traj_t0) * 1e-9)
                if sample is None:
                    self._traj = None
                else:
                    pos, quat, buttons = sample
                    self.position_mm[:] = pos
                    self.quaternion[:] = quat
                    self.buttons = buttons
            self._receive(now_ns)
            if self._last_force_ns is not None and now_ns - self._last_force_ns > self.force_timeout_ns:
                self.force_N[:] = [0.0, 0.0, 0.0]
            due = self._next_ns is None or now_ns >= self._next_ns
            if due and self.streaming and self.port.plugged:
                self._send_pose()
                nxt = (self._next_ns or now_ns) + self.period_ns
                self._next_ns = nxt if nxt > now_ns else now_ns + self.period_ns

    def start(self, interval_s: float = 0.0002) -> None:
        if self._thread is not None:
            return
        self._stop.clear()

        def run() -> None:
            while not self._stop.is_set():
                self.step(time.monotonic_ns())
                time.sleep(interval_s)

        self._thread = threading.Thread(target=run, name="haptic-emulator", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=5)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.port.unplug()

    def __enter__(self) -> HapticEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------------------
    def _send_pose(self) -> None:
        p, q = self.position_mm, self.quaternion
        status = (POSE_DEVICE_OK if self.device_ok else 0) | (POSE_FORCE_ACTIVE if any(self.force_N) else 0)
        t_us = ((self._now_ns - (self._t0_ns or 0)) // 1000) & 0xFFFFFFFF
        frame = self._encoder.encode(
            t_us,
            round(p[0] * 1000.0),
            round(p[1] * 1000.0),
            round(p[2] * 1000.0),
            *(max(-32767, min(32767, round(c * Q15))) for c in q),
            self.buttons & 0xFFFF,
            status,
            0,
        )
        if self._corrupt:
            self._corrupt -= 1
            frame = bytearray(frame)
            frame[-2] ^= 0xA5
        self.port.write(frame)
        self.frames_sent += 1

    def _receive(self, now_ns: int) -> None:
        data = self.port.read()
        if not data:
            return
        p = self._parser
        p.feed(data)
        while p.next_frame() >= 0:
            fx, fy, fz, flags, _, echo = FORCE.unpack_from(p.buffer, p.payload_offset)
            self.forces.append((now_ns, fx * 0.001, fy * 0.001, fz * 0.001, flags, echo))
            self._last_force_ns = now_ns
            if flags & FORCE_ENABLE:
                self.force_N[:] = [fx * 0.001, fy * 0.001, fz * 0.001]
            else:
                self.force_N[:] = [0.0, 0.0, 0.0]
