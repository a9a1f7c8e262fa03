"""NetFTSensor: the non-blocking Net F/T RDT client the 1 kHz control cycle reads.

One UDP socket, non-blocking, connected to the sensor (so the kernel drops other sources; with
`kernel_filter: false` it is not, and every foreign datagram is seen and counted). Each `read()`
drains every queued datagram into one preallocated buffer (connected: `recv_into`, no source address
built; unconnected: `recvfrom_into`), keeps the newest valid record, and returns the same
preallocated `FtSample` every call (copy what you keep).

Per datagram: foreign source -> dropped, `foreign`; length < 36 -> `short`; > 36 -> `long`;
rdt_sequence duplicate -> `duplicates`; older (within rdt.REORDER_WINDOW, modulo 2^32) ->
`out_of_order`; newer with skipped numbers -> accepted, `gaps` += skipped, `gap_events` += 1; far
older -> a new stream (the sensor restarted its rdt_sequence at 1) -> accepted, `restarts`.
A record with a non-zero status word is used (its counts may still be meaningful) but latches
FtFault.STATUS until `reset_fault()` is called while the sensor reports status 0 again.
A read with no new record ages the sample by one period; `timeout_periods` consecutive such reads
report FtFault.TIMEOUT (not latched: it clears on the next record; `counters.timeouts` counts them).

Start-up (`start()`) may block: the HTTP calibration fetch (counts_per_force/torque: auto).
The per-cycle path (`read`) never blocks, logs, formats text, or allocates beyond struct.unpack_from's
tuples: the record header (sequence, status) per datagram, the six counts of the one record used.
"""

from __future__ import annotations

import contextlib
import enum
import select
import socket
from collections.abc import Sequence
from pathlib import Path

from rtcontrol.core.config import load_yaml
from rtcontrol.core.errors import DriverError

from . import rdt
from .calibration import Calibration, fetch_calibration
from .config import NetFTConfig
from .frames import Mount, SensorMount, WrenchFrames
from .lowpass import LowPass6

RECV_BUFFER = 2048  # larger than any sane datagram on the link; a full buffer is counted as long
_HEAD_FROM = rdt.HEAD.unpack_from  # rdt_sequence, ft_sequence, status
_RECORD_FROM = rdt.RECORD.unpack_from
_COUNTS_FROM = rdt.COUNTS.unpack_from
_COUNTS_AT = rdt.HEAD.size


def _never_ready(timeout: int = 0) -> list[tuple[int, int]]:
    return []


class FtFault(enum.IntEnum):
    """What the supervisor reads; an IntEnum so it fits fixed-size telemetry records."""

    NONE = 0
    TIMEOUT = 1  # no new record for timeout_periods control periods (clears when records resume)
    STATUS = 2  # the sensor sent a non-zero status word (latched until reset_fault())


# read() reports one per cycle: bound once (an enum member looked up on its class costs ~0.3 us on 3.11)
_FT_NONE, _FT_TIMEOUT, _FT_STATUS = FtFault.NONE, FtFault.TIMEOUT, FtFault.STATUS


class FtCounters:
    """Plain int counters (reset by start())."""

    __slots__ = (
        "records", "gaps", "gap_events", "out_of_order", "duplicates", "restarts",
        "short", "long", "foreign", "status_records", "timeouts", "socket_errors",
    )  # fmt: skip

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.__slots__}

    @property
    def dropped(self) -> int:
        """Every datagram received but not used as a sample."""
        return self.out_of_order + self.duplicates + self.short + self.long + self.foreign


class FtSample:
    """The newest measurement, overwritten in place by every read()."""

    __slots__ = ("wrench", "sensor", "fz_base", "fresh", "age", "fault", "status", "rdt_sequence", "ft_sequence")

    def __init__(self) -> None:
        self.wrench = [0.0] * 6  # plate frame, gravity-compensated, filtered (N, N m about the plate origin)
        self.sensor = [0.0] * 6  # sensor frame, calibrated and biased, unfiltered (N, N m)
        self.fz_base = 0.0  # filtered force along the base z axis (N)
        self.fresh = False  # a new record arrived since the previous read
        self.age = 0  # control periods since the last new record (0 when fresh)
        self.fault = FtFault.NONE
        self.status = 0  # status word of the newest record
        self.rdt_sequence = 0
        self.ft_sequence = 0


class NetFTSensor:
    def __init__(
        self,
        config: NetFTConfig,
        mount: Mount | None = None,
        *,
        rate_hz: float = 1000.0,
        gravity: float = 9.81,
    ) -> None:
        self.config = config
        self.rate_hz = rate_hz
        self.frames = WrenchFrames(mount, gravity)
        self.filter = LowPass6(config.filter.kind, config.filter.cutoff_hz, rate_hz)
        self.calibration: Calibration | None = None
        self.counters = FtCounters()
        self.sample = FtSample()
        self._sock: socket.socket | None = None
        self._poll = _never_ready  # the socket's poll(0) once started
        self._peer: tuple[str, int] = ("", 0)
        self._buf = bytearray(RECV_BUFFER)  # the next datagram goes here
        self._kept = bytearray(RECV_BUFFER)  # the newest accepted record's bytes (swapped with _buf)
        self._rec: tuple[int, ...] | None = None  # newest accepted record's header (3 values) not yet converted
        self._orientation: tuple[float, float, float] | None = None  # what read() last gave the frames
        self._last_seq: int | None = None
        self._latched_status = 0
        self._timed_out = False
        self._fs = 0.0
        self._ts = 0.0
        self._bias = [0.0] * 6  # software bias, sensor frame
        self._tmp = [0.0] * 6
        self._bias_sum = [0.0] * 6
        self._bias_left = 0
        self._bias_n = 0

    @classmethod
    def from_files(
        cls,
        devices: str | Path = "config/devices.yaml",
        platform: str | Path = "config/platform.yaml",
        controller: str | Path = "config/controller.yaml",
    ) -> NetFTSensor:
        """Driver configured from the project's YAML (ft_sensor of devices + platform, rate_hz)."""
        cfg = NetFTConfig.from_yaml(devices)
        p = load_yaml(platform)
        mount = SensorMount.from_section(p.section("ft_sensor")) if "ft_sensor" in p else None
        gravity = p.section("moving_mass", {}).number("gravity_m_per_s2", 9.81, ge=0)
        rate = load_yaml(controller).number("rate_hz", 1000.0, gt=0)
        return cls(cfg, mount, rate_hz=rate, gravity=gravity)

    # --- lifecycle (may block: not for the cycle) ---------------------------------------------
    def start(self, orientation: Sequence[float] | None = None) -> None:
        """Calibrate, open the socket, request real-time streaming, apply bias_on_start."""
        cfg = self.config
        if cfg.auto_calibration:
            # Whatever is configured wins; only the `auto` values come from the box, in its units.
            got = fetch_calibration(cfg.url, cfg.http_timeout_s)
            manual_f, manual_t = cfg.counts_per_force is not None, cfg.counts_per_torque is not None
            cal = Calibration(
                cfg.counts_per_force if manual_f else got.counts_per_force,  # type: ignore[arg-type]
                cfg.counts_per_torque if manual_t else got.counts_per_torque,  # type: ignore[arg-type]
                "N" if manual_f else got.force_unit,
                "Nm" if manual_t else got.torque_unit,
                got.rdt_rate_hz,
            )
        else:
            cal = Calibration(cfg.counts_per_force, cfg.counts_per_torque)  # type: ignore[arg-type]
        self._fs, self._ts = cal.force_scale, cal.torque_scale
        self.calibration = cal
        if self._sock is None:
            try:
                ip = socket.gethostbyname(cfg.host)
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.bind(("", cfg.local_port))
                if cfg.kernel_filter:
                    sock.connect((ip, cfg.port))
            except OSError as exc:
                raise DriverError(f"Net F/T {cfg.host}:{cfg.port}: cannot open the RDT socket ({exc})") from exc
            sock.setblocking(False)
            self._sock = sock
            self._peer = (ip, cfg.port)
            poller = select.poll()
            poller.register(sock, select.POLLIN)
            self._poll = poller.poll
        self.counters = FtCounters()
        self._last_seq = None
        self._rec = None
        self._timed_out = False
        self.sample.age = 0
        self._orientation = None
        if orientation is not None:
            self.frames.set_orientation(*orientation)
        self.filter.reset()
        self._send(rdt.CMD_START_REALTIME, 0)
        if cfg.bias_on_start == "hardware":
            self.tare()
        elif cfg.bias_on_start == "software":
            self.begin_software_bias(cfg.software_bias_samples)

    def stop(self) -> None:
        """Ask the sensor to stop streaming (the socket stays open for a later start())."""
        if self._sock is not None:
            self._send(rdt.CMD_STOP, 0)

    def close(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(DriverError):  # closing anyway: a later start() redirects the stream
                self.stop()
            self._sock.close()
            self._sock = None
            self._poll = _never_ready

    def __enter__(self) -> NetFTSensor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def local_address(self) -> tuple[str, int]:
        if self._sock is None:
            raise DriverError("Net F/T driver not started")
        return self._sock.getsockname()

    def _send(self, command: int, count: int) -> None:
        if self._sock is None:
            raise DriverError("Net F/T driver not started")
        data = rdt.REQUEST.pack(rdt.COMMAND_HEADER, command, count)
        try:
            if self.config.kernel_filter:
                self._sock.send(data)
            else:
                self._sock.sendto(data, self._peer)
        except OSError as exc:
            raise DriverError(f"Net F/T {self._peer[0]}:{self._peer[1]}: cannot send command {command:#06x}") from exc

    # --- bias -----------------------------------------------------------------------------------
    def tare(self) -> None:
        """Hardware bias: command 0x0042. The zero now includes the tool weight at this orientation.

        Records already in flight were measured before the bias: expect a one- or two-sample step.
        """
        self._send(rdt.CMD_BIAS, 1)
        for i in range(6):
            self._bias[i] = 0.0
        self._bias_left = 0
        self.frames.set_tare_reference()

    def begin_software_bias(self, samples: int | None = None) -> None:
        """Average the next `samples` records (sensor frame) and subtract them from then on."""
        n = self.config.software_bias_samples if samples is None else samples
        if n < 1:
            raise ValueError(f"software bias needs at least one sample (got {n})")
        for i in range(6):
            self._bias_sum[i] = 0.0
        self._bias_n = n
        self._bias_left = n

    @property
    def biasing(self) -> bool:
        return self._bias_left > 0

    @property
    def software_bias(self) -> tuple[float, ...]:
        return tuple(self._bias)

    # --- faults ---------------------------------------------------------------------------------
    @property
    def fault(self) -> FtFault:
        if self._latched_status:
            return _FT_STATUS
        if self._timed_out:
            return _FT_TIMEOUT
        return _FT_NONE

    @property
    def latched_status(self) -> int:
        """The first non-zero status word since the last reset (0 when none)."""
        return self._latched_status

    def reset_fault(self) -> bool:
        """Clear the status latch if the newest record says status 0; True when nothing is latched."""
        if self.sample.status == 0:
            self._latched_status = 0
        return self._latched_status == 0

    # --- per cycle ------------------------------------------------------------------------------
    def wait(self, timeout_s: float) -> bool:
        """Block until a datagram is queued (lockstep/start-up helper; never in the real-time cycle)."""
        if self._sock is None:
            return False
        readable, _, _ = select.select([self._sock], [], [], timeout_s)
        return bool(readable)

    def poll(self) -> int:
        """Drain the socket; returns how many records were accepted (the newest is kept)."""
        sock = self._sock
        if sock is None:
            return 0
        buf, c = self._buf, self.counters
        head = _HEAD_FROM
        classify = rdt.classify_sequence
        size = rdt.RECORD_SIZE
        connected = self.config.kernel_filter
        recv_into = sock.recv_into
        poll = self._poll
        accepted = 0
        while True:
            # ask first: a recv that finds nothing raises EAGAIN, ~3x the cost of this poll on this VM
            if not poll(0):
                break
            try:
                if connected:  # the kernel has dropped every other source: no address to build
                    n = recv_into(buf)
                else:
                    n, addr = sock.recvfrom_into(buf)
                    if addr != self._peer:
                        c.foreign += 1
                        continue
            except BlockingIOError:
                break
            except OSError:  # e.g. ICMP port unreachable reported on a connected socket
                c.socket_errors += 1
                continue
            if n != size:
                if n < size:
                    c.short += 1
                else:
                    c.long += 1
                continue
            rec = head(buf)  # sequence, ft_sequence, status: the counts only of the record kept
            seq = rec[0]
            last = self._last_seq
            if last is not None and seq - last != 1:  # the next record (the usual case) needs no classifying
                kind, skipped = classify(seq, last)
                if kind == rdt.SEQ_DUPLICATE:
                    c.duplicates += 1
                    continue
                if kind == rdt.SEQ_OLD:
                    c.out_of_order += 1
                    continue
                if kind == rdt.SEQ_GAP:
                    c.gaps += skipped
                    c.gap_events += 1
                elif kind == rdt.SEQ_RESTART:
                    c.restarts += 1
            self._last_seq = seq
            c.records += 1
            if rec[2]:
                c.status_records += 1
                if not self._latched_status:
                    self._latched_status = rec[2]
            if self._bias_left:
                self._accumulate_bias(_RECORD_FROM(buf))
            self._rec = rec
            # keep the accepted record's bytes: the next datagram goes into the other buffer
            self._kept, self._buf = buf, self._kept
            buf = self._buf
            accepted += 1
        return accepted

    def _accumulate_bias(self, rec: tuple[int, ...]) -> None:
        fs, ts, acc = self._fs, self._ts, self._bias_sum
        acc[0] += rec[3] * fs
        acc[1] += rec[4] * fs
        acc[2] += rec[5] * fs
        acc[3] += rec[6] * ts
        acc[4] += rec[7] * ts
        acc[5] += rec[8] * ts
        self._bias_left -= 1
        if self._bias_left == 0:
            inv = 1.0 / self._bias_n
            for i in range(6):
                self._bias[i] = acc[i] * inv
            self.frames.set_tare_reference()

    def read(self, orientation: Sequence[float] | None = None) -> FtSample:
        """Take the newest sample (one control period): calibrate, bias, compensate, transform, filter.

        `orientation` is the platform's (roll, pitch, yaw) in rad, for gravity compensation and
        fz_base; None keeps the previous one.
        """
        s = self.sample
        got = self.poll()
        if orientation is not None:
            roll, pitch, yaw = orientation[0], orientation[1], orientation[2]
            # the same float objects give the same gravity terms: recomputed only when the pose was
            # replaced (FK leaves it as it was in most cycles). Identity, not ==: -0.0 == 0.0 and
            # NaN != NaN, and either would make the skip inexact or useless.
            last = self._orientation
            if last is None or roll is not last[0] or pitch is not last[1] or yaw is not last[2]:
                self.frames.set_orientation(roll, pitch, yaw)
                self._orientation = (roll, pitch, yaw)
        raw = s.sensor
        rec = self._rec
        if got and rec is not None:
            fs, ts, b = self._fs, self._ts, self._bias
            fx, fy, fz, tx, ty, tz = _COUNTS_FROM(self._kept, _COUNTS_AT)
            raw[0] = fx * fs - b[0]
            raw[1] = fy * fs - b[1]
            raw[2] = fz * fs - b[2]
            raw[3] = tx * ts - b[3]
            raw[4] = ty * ts - b[4]
            raw[5] = tz * ts - b[5]
            s.rdt_sequence, s.ft_sequence, s.status = rec[0], rec[1], rec[2]
            s.fresh = True
            s.age = 0
            self._timed_out = False
        else:
            s.fresh = False
            s.age += 1
            if s.age >= self.config.timeout_periods and not self._timed_out:
                self._timed_out = True
                self.counters.timeouts += 1
        tmp = self._tmp
        self.frames.apply(raw, tmp)
        self.filter.step(tmp, s.wrench)
        s.fz_base = self.frames.force_along_base_z(s.wrench)
        s.fault = self.fault
        return s
