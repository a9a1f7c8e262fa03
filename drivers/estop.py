"""E-stop interface board driver: monitors the hardwired e-stop chain over a serial line, fail-safe.

The board owns the safety (its relay cuts amplifier power, Cat 0, without software); this driver
is the controller's view of it. Anything the driver cannot vouch for counts as a pressed e-stop:
a button press, a lost heartbeat, a CRC-broken stream, a closed port, and an open relay. Every
cause except the relay latches until `reset()`; a reset is accepted only when no cause is still
present and then asks the board to re-close its relay (the board refuses while its button is
pressed). A reset never moves anything: the supervisor decides what happens next.

Writes off the cycle (`writes_off_cycle(True)`, wall clock only: the loop's run_wallclock turns it
on against the real clock): the CONTROL frames (the ack per STATUS, a reset request) are handed to
a writer thread instead of written in poll(); a pty/tty write stalls in the kernel now and then
(measured in the cycle, loaded VM: 15 us p50, 36 us p99, 70 us max per write, one cycle in ten; the
notes saw 2.5 ms), and that thread waits it out with the GIL released. Reads stay in the cycle: the
button must be seen in the cycle it arrives in (docs/drills.md), and a read costs 3 us p50. Lockstep
keeps every write in poll(): the emulated board must see the ack of this step in this step.

Protocol (docs/serial-protocols.md), framing from drivers.serialframe:
  board -> controller  STATUS  0x01  <BBHI  flags, reserved, ack_seq, uptime_ms   at heartbeat_hz + on change
  controller -> board  CONTROL 0x81  <BBH   command, reserved, ack_seq            per STATUS received + on reset
"""

from __future__ import annotations

import struct
import threading
from collections import deque
from dataclasses import dataclass
from enum import IntFlag
from pathlib import Path

from drivers.serial_port import PortClosed, SerialPort
from drivers.serialframe import FrameEncoder, FrameParser
from rtcontrol.core.config import Section, load_yaml

MSG_STATUS = 0x01
MSG_CONTROL = 0x81
STATUS = struct.Struct("<BBHI")
CONTROL = struct.Struct("<BBH")

# STATUS flags
ST_BUTTON_PRESSED = 0x01  # e-stop chain open (any station pressed)
ST_RELAY_CLOSED = 0x02  # amplifier power on
ST_RESET_REFUSED = 0x04  # the last reset request arrived while the chain was open
# CONTROL command bits
CMD_RESET_REQUEST = 0x01


class EStopReason(IntFlag):
    """Why the e-stop is considered pressed (several can hold at once)."""

    NONE = 0
    BUTTON = 0x01
    HEARTBEAT_LOST = 0x02
    CRC_STREAM_BROKEN = 0x04
    PORT_CLOSED = 0x08
    BOARD_RELAY_OPEN = 0x10


# plain ints on the hot path: IntFlag arithmetic costs about a microsecond per operation
_BUTTON = int(EStopReason.BUTTON)
_HEARTBEAT_LOST = int(EStopReason.HEARTBEAT_LOST)
_CRC_STREAM_BROKEN = int(EStopReason.CRC_STREAM_BROKEN)
_PORT_CLOSED = int(EStopReason.PORT_CLOSED)
_RELAY_OPEN = int(EStopReason.BOARD_RELAY_OPEN)


HEARTBEAT_TIMEOUT_MAX_MS = 2000.0  # a loaded test host needs 1.5 s; docs/config-validation.md
CRC_BROKEN_MAX = 100


@dataclass(frozen=True)
class EStopConfig:
    port: str = "/dev/ttyUSB0"
    baudrate: int = 115200
    heartbeat_hz: float = 100.0  # the board's STATUS rate
    heartbeat_timeout_ms: float = 50.0  # no good STATUS for longer = e-stop
    crc_broken_after: int = 3  # consecutive CRC failures = broken stream = e-stop
    reconnect_interval_ms: float = 1000.0  # how often a closed port is re-opened

    @classmethod
    def from_section(cls, s: Section) -> EStopConfig:
        s.reject_unknown(
            {"port", "baudrate", "heartbeat_hz", "heartbeat_timeout_ms", "crc_broken_after", "reconnect_interval_ms"}
        )
        hz = s.number("heartbeat_hz", 100.0, gt=0, le=1000)
        # beyond the ceilings a dead board (link loss = e-stop) goes unnoticed too long
        timeout = s.number("heartbeat_timeout_ms", 50.0, gt=0, le=HEARTBEAT_TIMEOUT_MAX_MS)
        if timeout <= 1000.0 / hz:
            raise s.error("heartbeat_timeout_ms", f"must exceed one heartbeat period ({1000.0 / hz:g} ms)", timeout)
        return cls(
            port=s.string("port", "/dev/ttyUSB0"),
            baudrate=s.integer("baudrate", 115200, ge=1200),
            heartbeat_hz=hz,
            heartbeat_timeout_ms=timeout,
            crc_broken_after=s.integer("crc_broken_after", 3, ge=1, le=CRC_BROKEN_MAX),
            reconnect_interval_ms=s.number("reconnect_interval_ms", 1000.0, gt=0, le=60_000),
        )

    @classmethod
    def from_yaml(cls, path: str | Path) -> EStopConfig:
        """The `estop:` section of config/devices.yaml."""
        return cls.from_section(load_yaml(path).section("estop"))


class EStopBoard:
    """Driver for the e-stop interface board. Call `poll(now_ns)` once per control cycle."""

    def __init__(self, config: EStopConfig, port: SerialPort | None = None) -> None:
        self.config = config
        self.port = port if port is not None else SerialPort(config.port, config.baudrate)
        self.parser = FrameParser({MSG_STATUS: STATUS.size})
        self._control = FrameEncoder(MSG_CONTROL, CONTROL)
        self._timeout_ns = int(config.heartbeat_timeout_ms * 1_000_000)
        self._reconnect_ns = int(config.reconnect_interval_ms * 1_000_000)
        self._next_open_ns = 0
        self._crc_limit = config.crc_broken_after
        self._last_rx_ns: int | None = None
        self._fresh = False
        # Fail-safe start: nothing heard yet, so the e-stop is pressed until a heartbeat and a reset.
        self._latched = _HEARTBEAT_LOST
        self.button_pressed = True
        self.relay_closed = False
        self.reset_refused = False
        self.board_uptime_ms = 0
        self.board_ack_seq = 0  # the last CONTROL sequence number the board reported receiving
        # counters (the parser holds the wire-level ones: crc_errors, garbage_bytes, seq_gaps ...)
        self.heartbeat_timeouts = 0
        self.port_errors = 0
        self.tx_frames = 0
        self.resets_accepted = 0
        self.resets_refused = 0
        self._writer: _Writer | None = None

    # -- writes off the cycle -------------------------------------------------------------------
    def writes_off_cycle(self, enabled: bool) -> None:
        """Hand CONTROL frames to a writer thread (True) or write them in poll() again (False, the default)."""
        if enabled and self._writer is None:
            self._writer = _Writer(self)
        elif not enabled and self._writer is not None:
            writer, self._writer = self._writer, None
            writer.stop()

    # -- cycle ------------------------------------------------------------------------------
    def poll(self, now_ns: int) -> bool:
        """Read what arrived, update the state, ack the board; returns `pressed`. Never blocks."""
        port = self.port
        if not port.is_open and now_ns >= self._next_open_ns:
            self._try_open(now_ns)
        if port.is_open:
            try:
                data = port.read()
            except PortClosed:
                self.port_errors += 1
                data = b""
        else:
            data = b""
        if data:  # without new bytes the parser has no frame: the last poll took every complete one
            parser = self.parser
            parser.feed(data)
            got = False
            while parser.next_frame() >= 0:
                flags, _, ack, uptime = STATUS.unpack_from(parser.buffer, parser.payload_offset)
                self.button_pressed = bool(flags & ST_BUTTON_PRESSED)
                if self.button_pressed:
                    self._latched |= _BUTTON  # per frame: a short press between polls still latches
                self.relay_closed = bool(flags & ST_RELAY_CLOSED)
                self.reset_refused = bool(flags & ST_RESET_REFUSED)
                self.board_ack_seq = ack
                self.board_uptime_ms = uptime
                got = True
            if got:
                self._last_rx_ns = now_ns
                self._send(0)
        live = self._live(now_ns)
        fresh = not (live & _HEARTBEAT_LOST)
        if self._fresh and not fresh:
            self.heartbeat_timeouts += 1
        self._fresh = fresh
        latched = self._latched = self._latched | live
        return bool(latched) or not self.relay_closed  # `pressed`, without the property call

    def reset(self, now_ns: int) -> bool:
        """Supervisor's deliberate reset: clears the latch if every cause is gone, asks the board to re-close.

        Refused (False, latch kept) while the button is pressed per the board, the heartbeat is stale,
        the stream is broken or the port is closed. After an accepted reset `pressed` stays True
        until the board reports its relay closed.
        """
        if self._live(now_ns):
            self.resets_refused += 1
            return False
        self._latched = 0
        self._send(CMD_RESET_REQUEST)
        self.resets_accepted += 1
        return True

    def close(self) -> None:
        self.writes_off_cycle(False)
        self.port.close()

    # -- state ------------------------------------------------------------------------------
    @property
    def pressed(self) -> bool:
        return bool(self._latched) or not self.relay_closed

    @property
    def reason(self) -> EStopReason:
        """Latched causes, plus BOARD_RELAY_OPEN while the board reports its relay open."""
        return EStopReason(self._latched if self.relay_closed else self._latched | _RELAY_OPEN)

    @property
    def reason_bits(self) -> int:
        """`reason` as a plain int (the control cycle's read: no enum built per cycle)."""
        return self._latched if self.relay_closed else self._latched | _RELAY_OPEN

    @property
    def healthy(self) -> bool:
        """The link is good right now: port open, fresh heartbeat, no broken stream (ignores the button)."""
        return self._fresh and self.port.is_open and self.parser.bad_streak < self.config.crc_broken_after

    @property
    def amplifier_power(self) -> bool:
        """The board's relay as last reported (True: the amplifiers have power)."""
        return self.relay_closed

    # -- internals --------------------------------------------------------------------------
    def _live(self, now_ns: int) -> int:
        """Causes present right now (EStopReason bits as a plain int)."""
        live = 0
        if not self.port.is_open:
            live |= _PORT_CLOSED
        if self._last_rx_ns is None or now_ns - self._last_rx_ns > self._timeout_ns:
            live |= _HEARTBEAT_LOST
        if self.parser.bad_streak >= self._crc_limit:
            live |= _CRC_STREAM_BROKEN
        if self.button_pressed:
            live |= _BUTTON
        return live

    def _send(self, command: int) -> None:
        if not self.port.is_open:
            return
        frame = self._control.encode(command, 0, self.parser.seq)
        writer = self._writer
        if writer is not None:
            writer.put(bytes(frame))  # the encoder's buffer is reused by the next call
            return
        self._write(frame)

    def _write(self, frame: bytes | bytearray) -> None:
        try:
            if self.port.write(frame):
                self.tx_frames += 1
        except PortClosed:
            self.port_errors += 1

    def _try_open(self, now_ns: int) -> None:
        self._next_open_ns = now_ns + self._reconnect_ns
        try:
            self.port.open()
        except PortClosed:
            self.port_errors += 1
            return
        self.parser.reset_sequence()


class _Writer:
    """Writes the board's CONTROL frames on a thread of its own (EStopBoard.writes_off_cycle)."""

    MAX_QUEUED = 64  # frames; a board that takes none for this long is lost anyway (heartbeat timeout)

    def __init__(self, board: EStopBoard) -> None:
        self._board = board
        self._queue: deque[bytes] = deque(maxlen=self.MAX_QUEUED)
        self._wake = threading.Event()
        self._running = True
        self._thread = threading.Thread(target=self._run, name="estop-writer", daemon=True)
        self._thread.start()

    def put(self, frame: bytes) -> None:
        self._queue.append(frame)  # atomic under the GIL; the oldest is dropped when full
        self._wake.set()

    def stop(self) -> None:
        self._running = False
        self._wake.set()
        self._thread.join(1.0)

    def _run(self) -> None:
        q, wake, board = self._queue, self._wake, self._board
        while True:
            wake.wait()
            wake.clear()
            while q:
                frame = q.popleft()
                if board.port.is_open:
                    board._write(frame)
            if not self._running:
                return
