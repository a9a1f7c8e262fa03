"""The simulator's CAN record on the raw frame path: frames kept as bytes while running, can.log at the end.

Lockstep's CAN log taps can.Message objects and writes each through python-can's Logger as it comes
(drive_emulator's `tap`, several microseconds a frame, and a file write now and then). In wall clock
the embedded simulator runs inline in the controller's cycle at the platform's rate, so its record
must cost what an append costs: `RecordingFrameBus` (a hil_sim.wire.FrameBus) appends each frame it
reads from the controller or sends for a drive to a `FrameRecorder` as one packed record (time, bus,
direction, the 16-byte frame), and `FrameRecorder.write` turns them into the same candump -L lines,
through the same Logger, when the log stops. The record grows ~26 bytes a frame (about 0.5 MB a
second at 1 kHz with 3 buses and 6 drives): for runs and drills, not for a simulator's whole life.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator, Sequence

import can

from drivers.canbus_inproc import InprocRawEndpoint
from drivers.canopen402.rawframes import FRAME_SIZE, pack_message, to_message
from hil_sim.wire import FrameBus

RECORD = struct.Struct(f"=dBB{FRAME_SIZE}s")  # the simulator's clock (s), bus index, 1 = from the controller, frame
_HEAD = struct.Struct("=dBB")  # RECORD without its frame (add appends the frame's bytes after it)
_SEND_ERRORS = (OSError, can.CanError)  # as hil_sim.wire: a real drive drops a frame it cannot queue


class FrameRecorder:
    """Frames appended as packed records (no Message, no formatting); written as can.log by `write`."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.data = bytearray()
        self._pack = _HEAD.pack

    def add(self, bus: int, received: bool, frame: bytes | bytearray) -> None:
        """Append one frame (exactly FRAME_SIZE bytes: the frame path's buffers)."""
        data = self.data
        data += self._pack(self.clock(), bus, received)
        data += frame

    def __len__(self) -> int:
        return len(self.data) // RECORD.size

    def messages(self, channels: Sequence[str]) -> Iterator[can.Message]:
        """The frames in record order as Messages, as lockstep's tap logs them (received: is_rx)."""
        for ts, bus, received, frame in RECORD.iter_unpack(self.data):
            msg = to_message(frame, ts)
            msg.channel = channels[bus]
            msg.is_rx = bool(received)
            yield msg

    def write(self, listener: can.Listener, channels: Sequence[str]) -> int:
        """Every recorded frame to `listener` (a can.Logger); returns how many."""
        n = 0
        for msg in self.messages(channels):
            listener.on_message_received(msg)
            n += 1
        return n


class RecordingFrameBus(FrameBus):
    """A FrameBus (every frame handed on at once) that records, while `recorder` is set, what passes it."""

    def __init__(self, bus: can.BusABC, index: int) -> None:
        super().__init__(bus)
        self.index = index
        self.recorder: FrameRecorder | None = None
        # sees every frame read from the controller, as the drives read it (a drill's observer: the drives' side
        # of the wire, with no listener of its own on the channel to feed)
        self.watch: Callable[[int, bytearray], None] | None = None
        # inproc's socket carries frames only (16 bytes and the sender's stamp, truncated away): one recv_into,
        # without the ancillary buffer FrameBus asks for the kernel's send stamp (which only the wire model uses)
        ep = self.endpoint
        self._rx_into = ep.rx.recv_into if isinstance(ep, InprocRawEndpoint) else None

    def recv_frame(self) -> bool:
        rx_into = self._rx_into
        if rx_into is None:
            return super().recv_frame()
        buf = self.frame
        try:
            rx_into(buf, FRAME_SIZE)
        except BlockingIOError:
            return False
        self.stamp = None
        self._received(buf, None)
        return True

    def _received(self, buf: bytearray, stamp: float | None) -> None:
        rec = self.recorder
        if rec is not None:
            rec.add(self.index, True, buf)
        watch = self.watch
        if watch is not None:
            watch(self.index, buf)

    def send_frame(self, frame: bytearray) -> None:
        try:
            # the endpoint's send as it is now: inproc rebinds it as buses join or leave the channel (one
            # receiver: that socket's own send; FrameBus keeps the one it found at start-up)
            self.endpoint.send(frame)
        except _SEND_ERRORS:
            return  # not on the wire: not in the record either (as lockstep's echo)
        rec = self.recorder
        if rec is not None:
            rec.add(self.index, False, frame)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)  # raises as the bus does: the drive emulator's callers expect it
        rec = self.recorder
        if rec is not None:
            buf = bytearray(FRAME_SIZE)
            pack_message(buf, msg)
            rec.add(self.index, False, buf)
