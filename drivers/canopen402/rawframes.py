"""The cyclic CAN path: SocketCAN's 16-byte `struct can_frame`, one system call per frame, no objects.

    ep = raw_endpoint(bus)                      # bus: an open python-can bus (start-up, SDO, NMT use it)
    n = ep.rx.recv_into(buf, 16, MSG_DONTWAIT)  # one waiting frame into a preallocated bytearray(16)
    ep.send(frame)                              # a preallocated frame, packed in place

The driver's SYNC / TPDO / RPDO traffic goes through an endpoint; python-can and canopen keep the
bus for everything that is not cyclic. What each bus's endpoint is:

- socketcan: the python-can bus's own CAN_RAW socket (one socket: no frame is read twice or lost
  between the two users): recv_into(16, MSG_DONTWAIT), send(16 bytes, MSG_DONTWAIT).
- localcan (drivers.canbus_local): the bus's Unix datagram socket, which carries the same 16-byte
  frames: recv_into as above; send is one sendto per peer (one on a rig: the simulator).
- inproc (drivers.canbus_inproc): opening an endpoint moves the channel onto socketpairs, so a
  frame is again one send per receiver and one recv_into, as on SocketCAN.
- anything else (python-can `virtual`, test doubles): MessageEndpoint, the same calls over
  bus.recv(0) / bus.send (a can.Message per frame: correct, not cheap).

Contract of `rx.recv_into(buf, nbytes, flags)`: the size of one datagram (16 for a frame), or
BlockingIOError when nothing waits. A datagram that is not 16 bytes goes to `ep.datagram(buf, n)`,
which says whether it was the bus's own business (localcan's membership messages) or junk.
`send` raises OSError or can.CanError when the frame could not be queued (ENOBUFS, a full peer).
"""

from __future__ import annotations

import socket
import struct
from typing import Protocol

import can

FRAME_SIZE = 16
FRAME = struct.Struct("=IB3x8s")  # struct can_frame: can_id (+ EFF/RTR/ERR flags), len, pad, data
HEAD = struct.Struct("=IB")  # can_id, len: what dispatch reads first
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
MSG_DONTWAIT = socket.MSG_DONTWAIT


class RawReceiver(Protocol):
    def recv_into(self, buffer: bytearray, nbytes: int = 0, flags: int = 0, /) -> int: ...


class RawEndpoint(Protocol):
    """A bus's frame path (see the module docstring)."""

    @property
    def rx(self) -> RawReceiver: ...

    def send(self, frame: bytearray) -> None: ...

    def datagram(self, buf: bytearray, n: int) -> bool: ...


def frame(can_id: int, data: bytes = b"", *, dlc: int | None = None) -> bytearray:
    """A new 16-byte frame (preallocate with this; pack payloads in place at offset 8)."""
    if len(data) > 8:
        raise ValueError(f"classic CAN carries at most 8 data bytes, not {len(data)}")
    return bytearray(FRAME.pack(can_id, len(data) if dlc is None else dlc, bytes(data)))


def to_message(buf: bytes | bytearray, timestamp: float = 0.0) -> can.Message:
    """A python-can Message from a frame (non-cyclic users: logs, tests)."""
    cid, n, payload = FRAME.unpack_from(buf, 0)
    rtr = bool(cid & CAN_RTR_FLAG)
    return can.Message(
        timestamp=timestamp,
        arbitration_id=cid & 0x1FFFFFFF,
        is_extended_id=bool(cid & CAN_EFF_FLAG),
        is_remote_frame=rtr,
        is_error_frame=bool(cid & CAN_ERR_FLAG),
        dlc=min(n, 8),
        data=b"" if rtr else payload[: min(n, 8)],
        check=False,
    )


def pack_message(buf: bytearray, msg: can.Message) -> None:
    """Pack a python-can Message into a frame buffer (classic CAN; flags into the id as SocketCAN does)."""
    cid = msg.arbitration_id
    if msg.is_extended_id:
        cid |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        cid |= CAN_RTR_FLAG
    if msg.is_error_frame:
        cid |= CAN_ERR_FLAG
    data = bytes(msg.data or b"")
    if len(data) > 8:
        raise can.CanOperationError("classic CAN frames carry at most 8 data bytes")
    FRAME.pack_into(buf, 0, cid, msg.dlc if msg.is_remote_frame else len(data), data)


class SocketcanEndpoint:
    """python-can's socketcan bus, read and written on its own CAN_RAW socket."""

    def __init__(self, sock: socket.socket) -> None:
        self.rx = sock
        self._send = sock.send

    def send(self, frame: bytearray) -> None:
        self._send(frame, MSG_DONTWAIT)  # a full queue is ENOBUFS/EAGAIN, never a blocked cycle

    def datagram(self, buf: bytearray, n: int) -> bool:
        return False  # CAN_RAW hands over whole frames only: anything else is not ours


class MessageEndpoint:
    """The endpoint contract over any python-can bus's recv(0) / send (no raw socket to use)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.rx = self

    def recv_into(self, buffer: bytearray, nbytes: int = 0, flags: int = 0, /) -> int:
        msg = self.bus.recv(0.0)
        if msg is None:
            raise BlockingIOError
        if msg.is_fd or len(msg.data) > 8:
            return 0  # not a classic frame: junk to the caller
        pack_message(buffer, msg)
        return FRAME_SIZE

    def send(self, frame: bytearray) -> None:
        self.bus.send(to_message(frame), 0.0)

    def datagram(self, buf: bytearray, n: int) -> bool:
        return False


def raw_endpoint(bus: can.BusABC) -> RawEndpoint:
    """The cyclic frame path of an open bus: its own (inproc, localcan), its socket (socketcan), or messages."""
    own = getattr(bus, "raw_endpoint", None)
    if callable(own):
        ep: RawEndpoint = own()
        return ep
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket) and _is_can_raw(sock):  # an FD frame would read as a malformed one
        return SocketcanEndpoint(sock)
    return MessageEndpoint(bus)


def _is_can_raw(sock: socket.socket) -> bool:
    af_can = getattr(socket, "AF_CAN", None)
    return af_can is not None and sock.family == af_can and sock.type == socket.SOCK_RAW
