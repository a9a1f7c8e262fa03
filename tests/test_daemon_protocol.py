"""Request validation, permissions, service.yaml and the status block (no daemon needed)."""

from __future__ import annotations

import os
import types

import pytest

from rtcontrol.core.errors import ConfigError
from rtcontrol.runtime import ipc
from rtcontrol.service.config import ServiceConfig
from rtcontrol.service.peers import Peer, may_command
from rtcontrol.service.protocol import RequestError, parse_request


def test_valid_requests() -> None:
    assert parse_request(b'{"cmd": "status"}') == {"cmd": "status"}
    assert parse_request(b'{"cmd": "start", "experiment": "/x.yaml", "id": 3}')["experiment"] == "/x.yaml"


@pytest.mark.parametrize("line", [b"{", b"3", b'{"cmd": "fly"}', b'{"cmd": "stop", "now": 1}', b'{"cmd": "start"}',
                                  b'{"cmd": "start", "experiment": true}', b'{"id": 1}', b'{"cmd": "arm", "id": false}',
                                  b"\xff\xfe"])
def test_invalid_requests(line: bytes) -> None:
    with pytest.raises(RequestError) as e:
        parse_request(line)
    assert e.value.code == "invalid"


def test_permissions() -> None:
    me = 4242
    assert may_command(Peer(1, 0, 0), None, me)  # root
    assert may_command(Peer(1, me, 5), None, me)  # the daemon's own user
    assert not may_command(Peer(1, 65534, 65534), None, me)
    assert may_command(Peer(1, 65534, 100), 100, me)  # primary group
    assert not may_command(Peer(1, 65534, 65534), 100, me)


def test_service_yaml(tmp_path) -> None:  # noqa: ANN001
    (tmp_path / "service.yaml").write_text('socket: /tmp/x.sock\nsocket_mode: "0640"\nmotion_group: root\n')
    c = ServiceConfig.load(tmp_path)
    assert c.socket == "/tmp/x.sock" and c.socket_mode == 0o640 and c.gid("motion_group") == 0
    assert ServiceConfig.load(tmp_path / "nowhere").socket_mode == 0o660  # defaults
    (tmp_path / "service.yaml").write_text('socket_mode: "rw"\n')
    with pytest.raises(ConfigError, match="socket_mode"):
        ServiceConfig.load(tmp_path)
    (tmp_path / "service.yaml").write_text("sockets: /x\n")
    with pytest.raises(ConfigError, match="sockets"):
        ServiceConfig.load(tmp_path)


def test_status_block_round_trip() -> None:
    writer = ipc.StatusBlock()
    try:
        reader = ipc.StatusBlock(writer.name, create=False)
        v = writer.values
        v[ipc.CYCLE_INDEX["heartbeat"]] = 7
        v[ipc.CYCLE_INDEX["state"]] = 3
        v[ipc.CYCLE_INDEX["force_N"]] = 1.5
        v[ipc.CYCLE_INDEX["events_total"]] = 1
        writer.publish()
        ev = types.SimpleNamespace(kind=2, cycle=10, value=1.0, limit=0.0, index=-1)
        writer.publish_events([ev], b"fig9")
        snap = reader.read()
        assert snap["heartbeat"] == 7 and snap["state"] == 3 and snap["force_N"] == 1.5
        assert snap.experiment == "fig9" and snap.events == ((2, 10, 1.0, 0.0, -1),)
        reader.close()
    finally:
        writer.close()


def test_daemon_writes_the_fields_by_their_order() -> None:
    # RtDriver.between() assigns by position for speed; the positions it uses are these
    names = ["heartbeat", "pid", "ready", "exiting", "state", "cycle", "rate_hz", "cmd_ack", "run_token",
             "run_t0_cycle", "run_end_cycle", "run_time_s", "finished_runs", "active_kind", "active_cycle",
             "active_value", "active_limit", "active_index", "events_total", "wakeup_latency_us", "wakeup_max_us",
             "compute_us", "compute_max_us", "missed_total", "overruns_in_a_row", "drive_missing", "ft_age_periods",
             "estop_reason", "estop_pressed", "force_N", "meas_x", "meas_y", "meas_z", "meas_roll", "meas_pitch",
             "meas_yaw", "ring_count"]
    assert list(ipc.CYCLE_NAMES) == names


def test_event_pipe_never_blocks() -> None:
    p = ipc.EventPipe()
    for _ in range(100_000):
        p.send("x" * 100)
    assert p.dropped > 0
    assert p.receive()[0] == "x" * 100
    os.close(p.r)
    os.close(p.w)
