"""sd_notify client and the watchdog rule against a fake NOTIFY_SOCKET (path and abstract)."""

from __future__ import annotations

import os
import socket

import pytest

from rtcontrol.service.sdnotify import Notifier, WatchdogGate, watchdog_usec


@pytest.fixture(params=["path", "abstract"])
def listener(request, tmp_path):  # noqa: ANN001, ANN201
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        addr = str(tmp_path / "notify.sock")
        s.bind(addr)
    else:
        name = f"rtcontrol-sdnotify-test-{os.getpid()}"
        s.bind("\0" + name)
        addr = "@" + name
    s.settimeout(5)
    yield addr, s
    s.close()


def test_messages_reach_the_socket(listener) -> None:  # noqa: ANN001
    addr, s = listener
    n = Notifier(addr)
    assert n.enabled
    assert n.ready("DISABLED")
    assert s.recv(4096) == b"READY=1\nSTATUS=DISABLED"
    assert n.watchdog()
    assert s.recv(4096) == b"WATCHDOG=1"
    assert n.status("RUNNING, running fig9")
    assert s.recv(4096) == b"STATUS=RUNNING, running fig9"
    assert n.stopping()
    assert s.recv(4096) == b"STOPPING=1"
    n.close()


def test_environment_and_no_systemd(monkeypatch) -> None:  # noqa: ANN001
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled and n.ready() is False and n.watchdog() is False
    assert watchdog_usec({"WATCHDOG_USEC": "2000000"}) == 2_000_000
    assert watchdog_usec({"WATCHDOG_USEC": "junk"}) == 0
    assert watchdog_usec({}) == 0


def test_full_receiver_queue_never_blocks(tmp_path) -> None:  # noqa: ANN001
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(tmp_path / "n.sock"))
    n = Notifier(str(tmp_path / "n.sock"))
    results = [n.watchdog() for _ in range(2000)]  # nobody reads: the queue fills, sends fail fast
    assert results[0] and not all(results) and n.failures > 0
    s.close()


def test_a_gone_socket_is_a_failure_not_an_exception(tmp_path) -> None:  # noqa: ANN001
    n = Notifier(str(tmp_path / "missing.sock"))
    assert n.watchdog() is False and n.failures == 1


def test_watchdog_pings_only_while_the_heartbeat_advances() -> None:
    g = WatchdogGate(0.5)
    assert g.due(0.0, 100, True)
    assert not g.due(0.2, 150, True)  # too soon
    assert g.due(0.6, 250, True)
    assert not g.due(1.2, 250, True)  # the loop stalled: heartbeat did not move
    assert not g.due(1.8, 250, True)
    assert not g.due(2.4, 300, False)  # moved, but the loop reports a crash
    assert g.due(3.0, 301, True)  # healthy again
    assert not WatchdogGate(0.0).due(10.0, 1, True)  # no WatchdogSec: never
