"""A serial device's end of a pseudo-terminal: the emulator holds the master, the driver opens `path`.

The slave is put in raw mode at once (no echo, no CR/LF translation) so bytes written before the
driver opens it are not mangled, and the emulator keeps its own slave fd open so the master does
not read EIO while no driver is attached. `unplug()` closes the master: the driver's next read or
write then fails exactly as with a pulled USB-serial adapter.
"""

from __future__ import annotations

import contextlib
import os
import select
import tty


class PtyPort:
    """Non-blocking byte pipe to a driver through a pty."""

    def __init__(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master: int | None = master
        self._slave: int | None = slave
        self.path = os.ttyname(slave)
        self.bytes_out = 0
        self.bytes_dropped = 0  # the driver was not reading and the pty buffer was full
        self._poller = select.poll()
        self._poller.register(slave, select.POLLIN)
        self._unsettled = False

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def write(self, data: bytes | bytearray) -> int:
        """Send what fits now; the rest is dropped (as a UART FIFO overrun would) and counted."""
        if self._master is None:
            return 0
        try:
            n = os.write(self._master, data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:
            n = 0
        self.bytes_out += n
        self.bytes_dropped += len(data) - n
        self._unsettled = self._unsettled or n > 0
        return n

    def settle(self) -> None:
        """Return once what was written is readable at the driver's end.

        The tty layer hands bytes from the master to the slave's line discipline in a kernel
        worker; a read or poll on the slave waits for that worker. Polling the emulator's own
        slave fd takes that wait on the simulator's side (lockstep: it is part of the simulated
        hardware's step, not of the controller's cycle, which reads the bytes right after).
        """
        if self._unsettled and self._master is not None:
            self._unsettled = False
            self._poller.poll(0)

    def read(self, limit: int = 4096) -> bytes:
        """Bytes the driver wrote, or b'' if none are waiting."""
        if self._master is None:
            return b""
        try:
            return os.read(self._master, limit)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            return b""

    def unplug(self) -> None:
        """Close the master: the driver sees a hang-up (pyserial SerialException / EIO)."""
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None

    close = unplug

    def __enter__(self) -> PtyPort:
        return self

    def __exit__(self, *exc: object) -> None:
        self.unplug()
