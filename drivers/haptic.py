"""Haptic bridge driver: stylus pose + buttons in (up to 1 kHz), 3-DOF force feedback out, over serial.

Protocol (docs/serial-protocols.md), framing from drivers.serialframe:
  bridge -> controller  POSE  0x10  <I3i4hHBB  t_us, x,y,z (µm), qw,qx,qy,qz (Q15, /32767), buttons, status, 0
  controller -> bridge  FORCE 0x90  <3hBBH     fx,fy,fz (mN, stylus frame), flags, 0, pose_seq echo

`HapticBridge.step(now_ns, dt, fx, fy, fz)` is the per-cycle entry: poll the line, turn the newest
pose into a platform reference (drivers.haptic_mapping) and send the force feedback. A stale pose
(older than `pose_timeout_ms`), a bridge reporting its device not OK or a closed port all count as
"dead-man released": the reference freezes and the feedback is zero with FORCE_ENABLE clear.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

from drivers.haptic_mapping import HapticMapping, HapticMappingParams
from drivers.serial_port import PortClosed, SerialPort
from drivers.serialframe import FrameEncoder, FrameParser
from rtcontrol.core.config import Section, load_yaml

MSG_POSE = 0x10
MSG_FORCE = 0x90
POSE = struct.Struct("<I3i4hHBB")
FORCE = struct.Struct("<3hBBH")
Q15 = 32767.0
POSE_DEVICE_OK = 0x01  # POSE status: calibrated, servo loop running
POSE_FORCE_ACTIVE = 0x02  # POSE status: the bridge is applying controller forces
FORCE_ENABLE = 0x01  # FORCE flags: apply this force (clear: output zero)
FORCE_LIMIT_N = 32.767  # what int16 mN can carry
POSE_TIMEOUT_MAX_MS = 500.0  # docs/config-validation.md


@dataclass(frozen=True)
class HapticConfig:
    port: str = "/dev/ttyUSB1"
    baudrate: int = 921600
    pose_timeout_ms: float = 50.0
    mapping: HapticMappingParams = field(default_factory=HapticMappingParams)

    @classmethod
    def from_section(cls, s: Section) -> HapticConfig:
        s.reject_unknown({"port", "baudrate", "pose_timeout_ms"} | HapticMappingParams.KEYS)
        mapping = HapticMappingParams.from_section(s)
        if mapping.force_max_N > FORCE_LIMIT_N:
            raise s.error("force_max_N", f"must be <= {FORCE_LIMIT_N} (int16 mN on the wire)", mapping.force_max_N)
        return cls(
            port=s.string("port", "/dev/ttyUSB1"),
            baudrate=s.integer("baudrate", 921600, ge=1200),
            # a stale pose beyond this would keep steering the platform: the reference must freeze sooner
            pose_timeout_ms=s.number("pose_timeout_ms", 50.0, gt=0, le=POSE_TIMEOUT_MAX_MS),
            mapping=mapping,
        )

    @classmethod
    def from_yaml(cls, path: str | Path) -> HapticConfig:
        """The `haptic:` section of config/devices.yaml."""
        return cls.from_section(load_yaml(path).section("haptic"))


class HapticBridge:
    """Driver for the haptic bridge; one `step()` (or `poll()` + `send_force()`) per control cycle."""

    def __init__(
        self, config: HapticConfig, port: SerialPort | None = None, reference: list[float] | None = None
    ) -> None:
        self.config = config
        self.port = port if port is not None else SerialPort(config.port, config.baudrate)
        self.parser = FrameParser({MSG_POSE: POSE.size})
        self.mapping = HapticMapping(config.mapping, reference)
        self._force = FrameEncoder(MSG_FORCE, FORCE)
        self._timeout_ns = int(config.pose_timeout_ms * 1_000_000)
        self._fmax_mN = config.mapping.force_max_N * 1000.0
        self._opened = False
        self._last_rx_ns: int | None = None
        self.fresh = False
        self.position_mm = [0.0, 0.0, 0.0]
        self.quaternion = [1.0, 0.0, 0.0, 0.0]
        self.buttons = 0
        self.device_ok = False
        self.force_active = False
        self.bridge_time_us = 0
        self.pose_seq = 0
        self.feedback = [0.0, 0.0, 0.0]  # last force sent (N, stylus frame)
        self.port_errors = 0
        self.pose_timeouts = 0
        self.tx_frames = 0

    def open(self) -> None:
        """Open the port (start-up, not the hot path); raises PortClosed."""
        self._opened = True
        self.port.open()
        self.parser.reset_sequence()

    def close(self) -> None:
        self.port.close()

    def poll(self, now_ns: int) -> bool:
        """Read and parse what arrived; True if a new pose came in. Never blocks."""
        port = self.port
        if not self._opened:
            try:
                self.open()
            except PortClosed:
                self.port_errors += 1
        got = False
        if port.is_open:
            try:
                data = port.read()
            except PortClosed:
                self.port_errors += 1
                data = b""
            if data:
                p = self.parser
                p.feed(data)
                pos, q = self.position_mm, self.quaternion
                while p.next_frame() >= 0:
                    t_us, x, y, z, qw, qx, qy, qz, buttons, status, _ = POSE.unpack_from(p.buffer, p.payload_offset)
                    pos[0], pos[1], pos[2] = x * 0.001, y * 0.001, z * 0.001
                    q[0], q[1], q[2], q[3] = qw / Q15, qx / Q15, qy / Q15, qz / Q15
                    self.buttons = buttons
                    self.device_ok = bool(status & POSE_DEVICE_OK)
                    self.force_active = bool(status & POSE_FORCE_ACTIVE)
                    self.bridge_time_us = t_us
                    self.pose_seq = p.seq
                    got = True
        if got:
            self._last_rx_ns = now_ns
        fresh = port.is_open and self._last_rx_ns is not None and now_ns - self._last_rx_ns <= self._timeout_ns
        if self.fresh and not fresh:
            self.pose_timeouts += 1
        self.fresh = fresh
        return got

    @property
    def usable(self) -> bool:
        """A fresh pose from a device that reports itself OK."""
        return self.fresh and self.device_ok

    def send_force(self, fx: float, fy: float, fz: float, enable: bool = True) -> None:
        """Send a stylus-frame force (N); its magnitude is clamped to force_max_N here as well."""
        if not self.port.is_open:
            return
        cap = self._fmax_mN
        mx, my, mz = fx * 1000.0, fy * 1000.0, fz * 1000.0
        mag = (mx * mx + my * my + mz * mz) ** 0.5
        if mag > cap:
            s = cap / mag
            mx, my, mz = mx * s, my * s, mz * s
        if not enable:
            mx = my = mz = 0.0
        frame = self._force.encode(round(mx), round(my), round(mz), FORCE_ENABLE if enable else 0, 0, self.pose_seq)
        self.feedback[0], self.feedback[1], self.feedback[2] = mx * 0.001, my * 0.001, mz * 0.001
        try:
            if self.port.write(frame):
                self.tx_frames += 1
        except PortClosed:
            self.port_errors += 1

    def step(self, now_ns: int, dt: float, fx: float = 0.0, fy: float = 0.0, fz: float = 0.0) -> list[float]:
        """One control cycle: returns the platform reference offset [x_mm, y_mm, z_mm, roll, pitch, yaw (deg)].

        (fx, fy, fz) is the measured platform force (N, platform frame); its feedback is sent only
        while the operator holds the dead-man on a usable device.
        """
        self.poll(now_ns)
        buttons = self.buttons if self.usable else 0
        ref = self.mapping.update(self.position_mm, self.quaternion, buttons, dt)
        if self.mapping.engaged:
            f = self.mapping.force_feedback(fx, fy, fz)
            self.send_force(f[0], f[1], f[2], True)
        else:
            self.send_force(0.0, 0.0, 0.0, False)
        return ref
