"""Property tests of both device parsers, through the drivers' own poll() on arbitrary bytes."""

from __future__ import annotations

from binascii import crc_hqx

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.estop import MSG_STATUS, ST_RELAY_CLOSED, STATUS, EStopBoard, EStopConfig
from drivers.haptic import MSG_POSE, POSE, HapticBridge, HapticConfig
from drivers.serialframe import MAX_PAYLOAD, OVERHEAD, encode_frame


class FakePort:
    """A SerialPort stand-in that hands out scripted chunks and records writes."""

    def __init__(self, chunks: list[bytes]) -> None:
        self.chunks = list(chunks)
        self.is_open = True
        self.written: list[bytes] = []
        self.bytes_out = 0

    def open(self) -> None:
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def read(self) -> bytes:
        return self.chunks.pop(0) if self.chunks else b""

    def write(self, data: bytes | bytearray) -> bool:
        self.written.append(bytes(data))
        self.bytes_out += len(data)
        return True


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    out, pos = [], 0
    for c in cuts:
        out.append(data[pos : pos + c])
        pos += c
    out.append(data[pos:])
    return out


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=800), st.lists(st.integers(1, 80), max_size=20))
def test_estop_driver_on_arbitrary_bytes_never_crashes_or_releases(data: bytes, cuts: list[int]) -> None:
    port = FakePort(chunked(data, cuts))
    board = EStopBoard(EStopConfig(port="fake"), port=port)  # type: ignore[arg-type]
    for i in range(len(port.chunks) + 1):
        assert board.poll(i * 1_000_000)  # without a supervisor reset it can never read released
    p = board.parser
    assert p.frames + p.garbage_bytes <= len(data)
    for raw in port.written:  # each ack the driver sent is itself a valid frame
        assert crc_hqx(raw[1:-2], 0xFFFF) == raw[-2] | raw[-1] << 8


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.binary(max_size=200), st.integers(0, 0xFFFF), st.booleans())
def test_estop_status_in_garbage_is_found(prefix: bytes, suffix: bytes, seq: int, relay: bool) -> None:
    frame = encode_frame(MSG_STATUS, seq, STATUS.pack(ST_RELAY_CLOSED if relay else 0, 0, 7, 1234))
    port = FakePort([prefix, frame + suffix, bytes(OVERHEAD + MAX_PAYLOAD)])
    board = EStopBoard(EStopConfig(port="fake"), port=port)  # type: ignore[arg-type]
    for i in range(4):
        board.poll(i)
    assert board.parser.frames >= 1
    assert board.board_uptime_ms == 1234 or board.parser.frames > 1  # a later frame in the suffix may win
    if board.parser.frames == 1:
        assert board.relay_closed is relay and not board.button_pressed and board.parser.seq == seq
        if board.parser.bad_streak < board.config.crc_broken_after:
            assert board.reset(3)  # a fresh, released heartbeat permits the reset


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=800), st.lists(st.integers(1, 80), max_size=20))
def test_haptic_driver_on_arbitrary_bytes_never_crashes_or_moves(data: bytes, cuts: list[int]) -> None:
    port = FakePort(chunked(data, cuts))
    bridge = HapticBridge(HapticConfig(port="fake"), port=port)  # type: ignore[arg-type]
    bridge._opened = True
    for i in range(len(port.chunks) + 1):
        ref = bridge.step(i * 1_000_000, 0.001, 1.0, 2.0, 3.0)
        if bridge.parser.frames == 0:
            assert ref == [0.0] * 6 and bridge.position_mm == [0.0, 0.0, 0.0]


@settings(max_examples=300, deadline=None)
@given(
    st.binary(max_size=200),
    st.tuples(*[st.integers(-(2**31), 2**31 - 1)] * 3),
    st.tuples(*[st.integers(-32767, 32767)] * 4),
    st.integers(0, 0xFFFF),
    st.integers(1, 60),
)
def test_haptic_pose_in_garbage_is_decoded_exactly(prefix: bytes, xyz, quat, buttons: int, chunk: int) -> None:  # noqa: ANN001
    frame = encode_frame(MSG_POSE, 42, POSE.pack(99, *xyz, *quat, buttons, 1, 0))
    stream = prefix + frame + bytes(OVERHEAD + MAX_PAYLOAD)
    port = FakePort([stream[i : i + chunk] for i in range(0, len(stream), chunk)])
    bridge = HapticBridge(HapticConfig(port="fake"), port=port)  # type: ignore[arg-type]
    bridge._opened = True
    seen = []
    for i in range(len(port.chunks) + 1):
        if bridge.poll(i):
            seen.append((bridge.pose_seq, list(bridge.position_mm), list(bridge.quaternion), bridge.buttons))
    want = (42, [v * 0.001 for v in xyz], [v / 32767.0 for v in quat], buttons)
    assert want in seen
