"""Record a set of CAN buses to one python-can log file from threads of their own (the daemon's can.log).

The daemon's service process runs this beside a run (rtcontrol/service/service.py); it never runs in the
real-time process. On SocketCAN the kernel hands every frame on an interface to every raw socket
bound to it, the frames the controller's own socket sent included (CAN_RAW_LOOPBACK is on by
default), so a listener opened on its own socket sees the whole bus and costs the sender no system
call. Other interfaces are not recorded from another process (`not_recordable`).

    rec = CanRecorder.open(folder / "can.log", bus_configs).start()
    ...
    entry = rec.stop()  # idempotent; everything received until then is in the file, flushed

One thread per bus drains its socket every `poll_s`; a writer thread merges the buses' frames by
their timestamp (the kernel's receive time, wall clock, SO_TIMESTAMPNS, untouched) and writes them
with python-can's Logger (`.log`: candump -L lines). The file is in time order across buses by
construction: each reader publishes a watermark (the wall-clock time at which it began a drain that
emptied its socket, less `WATERMARK_MARGIN_S` for the kernel's queueing), so every frame stamped
before it has been read; the writer writes only the frames stamped before the lowest watermark of
all buses. A reader that stalls (a busy machine) holds the others' frames back, for at most `hold_s`
(the bounded reorder window); a frame later than that is still written, and counted (`late`).
The channel written is the config's bus name (can0, can1, ...),
as the simulator's log of `rtcontrol run --sim` does. `dropped` counts the frames the kernel could
not queue on the recorder's sockets (their receive buffer was full: SO_MEMINFO's drop counter);
0 where the bus has no socket (python-can's `virtual`, whose queue does not drop).

Time: the file is on the run folder's time base (docs/run-folder.md), t = 0 at the experiment's first
RUNNING cycle: each frame is written at its kernel stamp less `clock_at_t0_s`, the wall-clock time of t = 0,
which the service knows only once the loop has confirmed the start (`set_t0`). Until then the writer
holds every frame (a run's first frames come before the confirmation); frames before t = 0 get negative
times. A recorder stopped without a t0 (the start was refused: its folder is removed) writes the raw stamps.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import math
import socket
import struct
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can

from drivers.canopen402.bus import open_bus

_SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)  # Linux >= 4.6: u32 sk_meminfo[], [8] = drops
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
_MEMINFO_DROPS = 8
# A frame's kernel timestamp is taken before the frame is queued on our socket; on a loaded machine the
# softirq doing the queueing can lag by milliseconds. Frames stamped within this of a drain may still come.
WATERMARK_MARGIN_S = 0.05
RCVBUF_BYTES = 4 << 20  # per socket: room for ~1 s of a full 1 Mbit/s bus if the service process stalls

WHY_NOT = {
    "localcan": "localcan delivers by one sendto() per member from the sender: a listener would add a system "
                "call per frame to the real-time process",
    "inproc": "inproc buses live inside the real-time process: no other process can see them",
    "virtual": "python-can virtual buses live inside the real-time process: no other process can see them",
}


def not_recordable(interface: str) -> str | None:
    """None if a bus on this interface can be recorded from another process at no cost to the sender, else why."""
    if interface == "socketcan":
        return None
    return WHY_NOT.get(interface, f"only socketcan buses are recorded from the service process (this one is "
                                  f"{interface})")


class CanRecorder:
    """Records `buses` ((name written in the log, open python-can bus) pairs) to `path`."""

    def __init__(self, path: str | Path, buses: Sequence[tuple[str, can.BusABC]], *, own_buses: bool = False,
                 hold_s: float = 2.0, flush_s: float = 0.1, poll_s: float = 0.01) -> None:
        self.path = Path(path)
        self.buses = list(buses)
        self.own_buses = own_buses
        self.hold_s = hold_s
        self.flush_s = flush_s
        self.poll_s = poll_s
        self.frames = 0  # written to the file
        self.late = 0  # written after a later-stamped frame: their bus's reader stalled beyond hold_s
        self.errors: list[str] = []
        self._heap: list[tuple[float, int, float, can.Message]] = []
        self._marks = {name: -math.inf for name, _ in self.buses}  # per bus: every frame stamped before is read
        self._last_written = -math.inf
        self._seq = itertools.count()
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._writer: Any = None
        self._drops0 = [_kernel_drops(b) for _, b in self.buses]
        self._dropped_final: int | None = None
        self._stopped = False
        self.clock_at_t0_s: float | None = None  # the wall-clock time of the run's t = 0 (set_t0)
        for _, bus in self.buses:
            _grow_rcvbuf(bus)

    @classmethod
    def open(cls, path: str | Path, configs: Sequence[Any], **kwargs: Any) -> CanRecorder:  # noqa: ANN401
        """A recorder on its own bus per BusConfig (drivers.canopen402.bus.open_bus); closes them if one fails."""
        opened: list[tuple[str, can.BusABC]] = []
        try:
            for cfg in configs:
                opened.append((cfg.name, open_bus(cfg)))
        except Exception:
            for _, bus in opened:
                with contextlib.suppress(Exception):
                    bus.shutdown()
            raise
        return cls(path, opened, own_buses=True, **kwargs)

    @property
    def names(self) -> list[str]:
        return [name for name, _ in self.buses]

    @property
    def dropped(self) -> int:
        if self._dropped_final is not None:
            return self._dropped_final
        return sum(max(0, d - d0) for d0, d in zip(self._drops0, (_kernel_drops(b) for _, b in self.buses),
                                                    strict=True))

    def start(self) -> CanRecorder:
        if self._writer is not None or self._stopped:
            raise RuntimeError("a CanRecorder starts once")
        self._writer = can.Logger(str(self.path))
        for name, bus in self.buses:
            t = threading.Thread(target=self._read, args=(name, bus), name=f"canlog-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        w = threading.Thread(target=self._write_loop, name="canlog-writer", daemon=True)
        w.start()
        self._threads.append(w)
        return self

    def set_t0(self, wall_s: float) -> None:
        """The wall-clock time of the run's t = 0: every frame is written at its stamp less it (once)."""
        with self._lock:
            if self.clock_at_t0_s is None:
                self.clock_at_t0_s = float(wall_s)

    def stop(self) -> dict[str, Any]:
        """Stop reading, write and flush everything received so far, close the file (and the buses it opened).

        Idempotent: a second call returns the same entry and does nothing else.
        """
        if self._stopped:
            return self.entry()
        self._stopped = True
        self._stopping.set()
        for t in self._threads:
            t.join(timeout=10)
        if self._writer is not None:
            for name, bus in self.buses:  # what the kernel queued before the stop
                with contextlib.suppress(can.CanError, OSError, ValueError):
                    while (msg := bus.recv(0.0)) is not None:
                        self._push(name, [msg])
            self._dropped_final = self.dropped
            self._write(final=True)
            self._writer.stop()  # flushes and closes
        else:
            self._dropped_final = self.dropped
        if self.own_buses:
            for _, bus in self.buses:
                with contextlib.suppress(Exception):
                    bus.shutdown()
        return self.entry()

    def entry(self) -> dict[str, Any]:
        """What summary.json says about the recording."""
        out: dict[str, Any] = {"file": self.path.name, "frames": self.frames, "dropped": self.dropped,
                               "buses": self.names}
        if self.errors:
            out["errors"] = list(self.errors)
        if self.late:
            out["late"] = self.late
        return out

    # --- threads ----------------------------------------------------------------------------
    def _push(self, name: str, msgs: list[can.Message]) -> None:
        now = time.monotonic()
        with self._lock:
            for msg in msgs:
                msg.channel = name
                heapq.heappush(self._heap, (msg.timestamp, next(self._seq), now, msg))

    def _read(self, name: str, bus: can.BusABC) -> None:
        # Polls every poll_s and takes everything queued: a wake-up per poll, not per frame (blocking in recv(),
        # woken per frame, cost 20 us of CPU per frame here against 14 polling); the socket buffers meanwhile.
        try:
            while not self._stopping.wait(self.poll_s):
                mark = time.time() - WATERMARK_MARGIN_S  # before the drain: what was stamped earlier is queued
                batch: list[can.Message] = []
                try:
                    while (msg := bus.recv(0.0)) is not None:
                        batch.append(msg)
                        if len(batch) >= 1024:
                            self._push(name, batch)
                            batch = []
                except (can.CanError, OSError, ValueError) as exc:
                    if not self._stopping.is_set():
                        self.errors.append(f"{name}: {exc}")
                    return
                finally:
                    if batch:
                        self._push(name, batch)
                with self._lock:
                    self._marks[name] = mark
        finally:
            with self._lock:  # a bus that reads no more holds nobody back
                self._marks[name] = math.inf

    def _write_loop(self) -> None:
        while not self._stopping.wait(self.flush_s):
            self._write(final=False)

    def _write(self, final: bool) -> None:
        """Write, in timestamp order, the frames stamped before every bus's watermark (and any held longer
        than hold_s); `final`: everything. Then flush."""
        out = []
        with self._lock:
            t0 = self.clock_at_t0_s
            if t0 is None and not final:
                return  # the run's t = 0 is not known yet: hold the frames (a start is confirmed within seconds)
            heap = self._heap
            upto = math.inf if final else min(self._marks.values(), default=math.inf)
            overdue = time.monotonic() - self.hold_s
            while heap and (heap[0][0] <= upto or heap[0][2] <= overdue):
                out.append(heapq.heappop(heap)[3])
        if not out:
            return
        w = self._writer
        for msg in out:
            if msg.timestamp < self._last_written:
                self.late += 1
            else:
                self._last_written = msg.timestamp
            if t0 is not None:  # on the run's base (+ 0.0: never a `-0.000000` in the file)
                msg.timestamp = round(msg.timestamp - t0, 6) + 0.0
            w.on_message_received(msg)
        w.file.flush()
        self.frames += len(out)


def _bus_socket(bus: can.BusABC) -> socket.socket | None:
    sock = getattr(bus, "socket", None)
    return sock if isinstance(sock, socket.socket) else None


def _kernel_drops(bus: can.BusABC) -> int:
    sock = _bus_socket(bus)
    if sock is None:
        return 0
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, 4 * (_MEMINFO_DROPS + 1))
    except OSError:
        return 0
    if len(raw) < 4 * (_MEMINFO_DROPS + 1):
        return 0
    return struct.unpack_from("I", raw, 4 * _MEMINFO_DROPS)[0]


def _grow_rcvbuf(bus: can.BusABC) -> None:
    """A bigger receive buffer (past rmem_max when allowed): a stalled service process drops nothing for longer."""
    sock = _bus_socket(bus)
    if sock is None:
        return
    for opt in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, RCVBUF_BYTES)
            return
        except OSError:
            continue
