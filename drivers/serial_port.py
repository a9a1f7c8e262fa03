"""Non-blocking serial line for the control cycle: a pyserial URL opened with timeout 0.

On a real tty (`/dev/ttyUSB0`, a pty) reads and writes go straight to the fd (one syscall, no
busy-wait: pyserial's own non-blocking write spins while the kernel buffer is full). Other pyserial
URLs (`loop://`, `rfc2217://`, `socket://`) go through the pyserial object. A hang-up (USB adapter
pulled, pty master closed) closes the port and raises `PortClosed`; the caller decides what a lost
line means (the e-stop driver: a pressed e-stop).
"""

from __future__ import annotations

import contextlib
import os
import select
from typing import Any

import serial

from rtcontrol.core.errors import DriverError

_HANGUP = select.POLLHUP | select.POLLERR | select.POLLNVAL


class PortClosed(DriverError):
    """The serial line is not open (never opened, failed to open, or hung up)."""


class SerialPort:
    """One serial line; `read()`/`write()` never block."""

    def __init__(self, url: str, baudrate: int = 115200, opener: Any = serial.serial_for_url) -> None:
        self.url = url
        self.baudrate = baudrate
        self._opener = opener
        self._ser: Any = None
        self._fd = -1
        self._poller: Any = None
        self.opens = 0
        self.hangups = 0
        self.write_drops = 0  # frames not written because the output buffer was full
        self.bytes_out = 0

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self) -> None:
        """Open the URL (not for the hot path: it does syscalls and may allocate)."""
        self.close()
        try:
            ser = self._opener(self.url, baudrate=self.baudrate, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortClosed(f"cannot open serial port {self.url!r}: {exc}") from exc
        try:
            fd = ser.fileno()
        except (OSError, AttributeError):  # io.UnsupportedOperation for URL handlers
            fd = -1
        if fd >= 0:
            os.set_blocking(fd, False)
            self._poller = select.poll()
            self._poller.register(fd, select.POLLIN)
        elif self.url.startswith("loop://"):
            # the in-memory loop never blocks, but refuses every write when write_timeout is 0
            ser.write_timeout = None
        self._ser, self._fd = ser, fd
        self.opens += 1

    def close(self) -> None:
        ser, self._ser, self._fd, self._poller = self._ser, None, -1, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def read(self) -> bytes:
        """All bytes waiting now (b'' if none). Raises PortClosed if the line is gone."""
        ser = self._ser
        if ser is None:
            raise PortClosed(self.url)
        if self._fd >= 0:
            # one poll() syscall when idle; a raw tty reads b'' both when empty and after a hang-up,
            # so the hang-up is taken from POLLHUP/POLLERR
            events = self._poller.poll(0)
            if not events:
                return b""
            ev = events[0][1]
            if ev & select.POLLIN:
                try:
                    data = os.read(self._fd, 4096)
                except BlockingIOError:
                    data = b""
                except OSError as exc:
                    self._hangup()
                    raise PortClosed(self.url) from exc
                if data:
                    return data
            if ev & _HANGUP:
                self._hangup()
                raise PortClosed(self.url)
            return b""
        try:
            n = ser.in_waiting
            return ser.read(n) if n else b""
        except (serial.SerialException, OSError) as exc:
            self._hangup()
            raise PortClosed(self.url) from exc

    def write(self, data: bytes | bytearray) -> bool:
        """Queue one frame; False (and counted) if it did not fit. Raises PortClosed if the line is gone."""
        ser = self._ser
        if ser is None:
            raise PortClosed(self.url)
        try:
            n = os.write(self._fd, data) if self._fd >= 0 else ser.write(data)
        except (BlockingIOError, serial.SerialTimeoutException):
            n = 0
        except (serial.SerialException, OSError) as exc:
            self._hangup()
            raise PortClosed(self.url) from exc
        self.bytes_out += n
        if n != len(data):
            # a partial frame is resynchronised away by the receiver; count it as dropped
            self.write_drops += 1
            return False
        return True

    def _hangup(self) -> None:
        self.hangups += 1
        self.close()
