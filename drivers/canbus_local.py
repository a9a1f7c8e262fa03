"""`localcan`: CAN frames between processes on one host over Unix datagram sockets.

    bus = can.Bus(interface="localcan", channel="rig0-can0")    # in the controller
    bus = can.Bus(interface="localcan", channel="rig0-can0")    # in hil-sim serve

A stand-in for SocketCAN vcan where the kernel has no AF_CAN (containers, CI runners): every bus
opened on a channel, in any process, sees the frames the others send, at the cost of one
`sendto` per peer and one `recv` per frame, like a raw CAN socket (python-can's udp_multicast
costs 25-40 us a frame in msgpack and a multicast socket, which a 1 kHz cycle of ~20 frames cannot
pay). Frames travel in SocketCAN's own 16-byte `struct can_frame` layout.

- Membership: a bus binds the first free of SLOTS abstract-namespace addresses
  (`\\0rtcontrol-localcan/<channel>/<slot>`, nothing on disk), then says HELLO to the other slots;
  a member adds the sender when its next recv() meets that HELLO, and drops a member that is gone
  (closed, or its process killed) at the first send that is refused. So peers appear and disappear
  at run time, as nodes on a bus do, and no send probes a slot nobody holds. Like a node plugged
  into a running bus, a new member misses what the others send before they next receive; a
  request it sends is answered (the HELLO is queued ahead of it).
- Non-blocking send: a peer whose receive queue is full (a Unix datagram socket holds
  net.unix.max_dgram_qlen frames, 10 by default) loses the frame, as a CAN controller that is not
  read in time overruns; the others still get it and the sender counts it (`overruns`). The
  sender's transmission itself never fails: on a CAN bus another node's overrun is not the
  sender's error.
- recv(0) without filters is one syscall; a blocking recv waits in select() on the socket.
- Send stamps, as SocketCAN's: every socket asks the kernel to stamp each datagram as it is queued
  (SO_TIMESTAMPNS: on a Unix socket that is in the sender's sendto, so the stamp is the send, not
  the read), and a received Message's `timestamp` is that stamp (time.time's clock). A reader that
  wakes late, or handles other buses first, still sees when each frame was sent: hil_sim.wire
  starts a frame on its modelled wire there, as on a real bus (`send_stamp` reads the stamp of a
  raw recvmsg_into on the socket).
- `raw_endpoint()`: the cyclic path without Messages (drivers.canopen402.rawframes): recv_into of
  the 16-byte frames straight off the socket (membership datagrams handed back to the bus), and a
  send of a packed frame that is one sendto per peer, as SocketCAN's is one send.
- Classic CAN only (8 data bytes; no CAN FD); error frames and RTR pass as flags in the id.
"""

from __future__ import annotations

import errno
import select
import socket
import struct
import time
from collections import deque
from collections.abc import Hashable
from typing import Any

import can

INTERFACE = "localcan"
SLOTS = 16
_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: can_id (+ EFF/RTR/ERR flags), len, pad, data
_EFF, _RTR, _ERR = 0x80000000, 0x40000000, 0x20000000
_HELLO = b"HELO"  # + slot byte: never 16 bytes long, so never mistaken for a frame
_BYE = b"BYE!"
_new_message = can.Message.__new__
_Message = can.Message
_GONE = (ConnectionRefusedError, FileNotFoundError)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux's value (Python 3.11's socket module has no name for it)
_TIMESPEC = struct.Struct("@qq")  # struct timespec on a 64-bit Linux: tv_sec, tv_nsec
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size)


def _address(channel: Hashable, slot: int) -> bytes:
    return f"\0rtcontrol-localcan/{channel}/{slot}".encode()


class LocalCanBus(can.BusABC):
    """A python-can bus shared by every LocalCanBus on the same channel, in any process of this host."""

    def __init__(
        self,
        channel: Hashable = "localcan-0",
        *,
        receive_own_messages: bool = False,
        can_filters: can.typechecking.CanFilters | None = None,
        **kwargs: Any,  # noqa: ANN401 - python-can passes config keys (bitrate, ...) that no local bus uses
    ) -> None:
        self.channel_id = channel
        self.channel_info = f"localcan channel {channel!r}"
        self.receive_own_messages = receive_own_messages
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.setblocking(False)
        with _suppress_os_error():
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.send_stamps = True  # frames carry the kernel's stamp of their send (see the module doc)
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        except OSError:
            self.send_stamps = False  # not Linux: stamped at the read
        self.slot = -1
        for slot in range(SLOTS):
            try:
                sock.bind(_address(channel, slot))
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    continue
                sock.close()
                raise can.CanInitializationError(f"localcan {channel!r}: {exc}") from exc
            self.slot = slot
            break
        if self.slot < 0:
            sock.close()
            raise can.CanInitializationError(f"localcan {channel!r}: all {SLOTS} slots are taken")
        self._sock = sock
        self._buf = bytearray(_FRAME.size)
        self._own: deque[can.Message] = deque()
        self._peers: dict[int, bytes] = {}
        self._open = True
        self.overruns = 0  # frames a peer did not take (its queue was full)
        hello = _HELLO + bytes([self.slot])
        for slot in range(SLOTS):
            if slot != self.slot:
                addr = _address(channel, slot)
                try:
                    sock.sendto(hello, addr)
                except _GONE:
                    continue
                except BlockingIOError:
                    pass  # a busy peer: it is there all the same
                self._peers[slot] = addr
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    @property
    def peers(self) -> list[int]:
        """Slots of the other buses on this channel that this one sends to."""
        return sorted(self._peers)

    def fileno(self) -> int:
        return self._sock.fileno()

    # --- transmit -------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        cid = msg.arbitration_id
        if msg.is_extended_id:
            cid |= _EFF
        if msg.is_remote_frame:
            cid |= _RTR
        if msg.is_error_frame:
            cid |= _ERR
        data = msg.data
        n = len(data) if data is not None else 0
        if n > 8:
            raise can.CanOperationError("localcan carries classic CAN frames (at most 8 data bytes)")
        buf = self._buf
        _FRAME.pack_into(buf, 0, cid, msg.dlc if msg.is_remote_frame else n, bytes(data or b""))
        self._send_frame(buf)

    def _send_frame(self, buf: bytearray) -> None:
        """One packed 16-byte frame to every peer (the raw endpoint's send, and send's)."""
        sock = self._sock
        gone = None
        for slot, addr in self._peers.items():
            try:
                sock.sendto(buf, addr)
            except BlockingIOError:
                self.overruns += 1
            except _GONE:
                gone = [slot] if gone is None else [*gone, slot]
        if gone is not None:
            for slot in gone:
                del self._peers[slot]
        if self.receive_own_messages:
            self._own.append(self._decode(bytes(buf), False))

    def flush_tx_buffer(self) -> None:
        """Nothing to flush: frames are handed to the kernel at once."""

    # --- receive --------------------------------------------------------------------------------
    def _decode(self, data: bytes, is_rx: bool, stamp: float | None = None) -> can.Message:
        cid, n, payload = _FRAME.unpack(data)
        m = _new_message(_Message)
        m.timestamp = time.time() if stamp is None else stamp
        m.arbitration_id = cid & 0x1FFFFFFF
        m.is_extended_id = bool(cid & _EFF)
        m.is_remote_frame = bool(cid & _RTR)
        m.is_error_frame = bool(cid & _ERR)
        m.channel = self.channel_id
        m.dlc = n
        m.data = bytearray(payload[: 0 if m.is_remote_frame else n])
        m.is_fd = False
        m.is_rx = is_rx
        m.bitrate_switch = False
        m.error_state_indicator = False
        return m

    def _take(self) -> can.Message | None:
        """One frame if one is waiting (membership datagrams are handled on the way)."""
        if self._own:
            return self._own.popleft()
        sock = self._sock
        while True:
            try:
                data, anc, _, _ = sock.recvmsg(64, _ANC_SIZE)
            except BlockingIOError:
                return None
            except OSError as exc:
                raise can.CanOperationError(f"localcan {self.channel_id!r}: {exc}") from exc
            if len(data) == 16:
                return self._decode(data, True, send_stamp(anc))
            self._membership(data)

    def _membership(self, data: bytes | bytearray) -> bool:
        """A HELLO or BYE datagram: a peer joins or leaves. False for anything else (not ours)."""
        if len(data) == 5 and data[:4] == _HELLO:
            self._peers[data[4]] = _address(self.channel_id, data[4])
        elif len(data) == 5 and data[:4] == _BYE:
            self._peers.pop(data[4], None)
        else:
            return False
        return True

    def raw_endpoint(self) -> LocalRawEndpoint:
        """The cyclic frame path on this bus's socket (see the module docstring)."""
        return LocalRawEndpoint(self)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self._open and timeout == 0:
            # the control cycle's path: no BusABC bookkeeping; filters applied to every waiting frame
            while True:
                m = self._take()
                if m is None or self._filters is None or self._matches_filters(m):
                    return m
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            m = self._take()
            if m is not None:
                return m, False
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return None, False
            select.select([self._sock], [], [], left)
            if not self._open:
                raise can.CanOperationError("Cannot operate on a closed bus")

    # --- lifetime -------------------------------------------------------------------------------
    def shutdown(self) -> None:
        if self._open:
            self._open = False
            bye = _BYE + bytes([self.slot])
            for addr in self._peers.values():
                with _suppress_os_error():
                    self._sock.sendto(bye, addr)
            self._sock.close()
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return []


class LocalRawEndpoint:
    """recv_into / send of 16-byte frames on a LocalCanBus's own socket (drivers.canopen402.rawframes)."""

    def __init__(self, bus: LocalCanBus) -> None:
        self.bus = bus
        self.rx = bus._sock  # the datagrams themselves: one recv_into per frame
        self.send = bus._send_frame  # bound: one sendto per peer, no Message

    def datagram(self, buf: bytearray, n: int) -> bool:
        return self.bus._membership(bytes(buf[:n]))


def send_stamp(ancdata: list[tuple[int, int, bytes]]) -> float | None:
    """The SCM_TIMESTAMPNS stamp of a recvmsg's ancillary data, in seconds on time.time's clock (None if absent)."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return sec + nsec * 1e-9
    return None


class _suppress_os_error:  # noqa: N801 - used like contextlib.suppress, without its per-call cost
    def __enter__(self) -> None:
        return None

    def __exit__(self, et: object, ev: object, tb: object) -> bool:
        return isinstance(ev, OSError)

