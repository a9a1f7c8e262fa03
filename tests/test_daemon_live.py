"""The live view against `daemon --sim`: `rtcontrol status --watch` on a pty, and the `--live` Foxglove
server through a plain WebSocket client speaking the Foxglove WebSocket protocol (subscribe, binary
message frames). Rates are printed (`pytest -s`) and asserted only against generous floors."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import pty
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_daemon import ROOT, Daemon

from rtcontrol.runtime import ipc
from rtcontrol.service import client

needs_root = pytest.mark.skipif(os.geteuid() != 0, reason="the daemon tests switch uids (run as root)")


def test_the_live_part_of_the_status_block() -> None:
    # written every live_every(rate) cycles only, in the same seqlock write as the cycle's part
    assert ipc.live_every(250) == 1 and ipc.live_every(500) == 2 and ipc.live_every(1000) == 4
    writer = ipc.StatusBlock()
    try:
        reader = ipc.StatusBlock(writer.name, create=False)
        writer.values[ipc.CYCLE_INDEX["cycle"]] = 8
        writer.live_values[:] = [8, *range(1, 20)]
        writer.publish(True)
        writer.values[ipc.CYCLE_INDEX["cycle"]] = 9
        writer.live_values[1] = -1.0  # not published: publish() leaves the live part as it was
        writer.publish()
        snap = reader.read()
        assert snap["cycle"] == 9 and snap["live_cycle"] == 8 and snap["ref_x"] == 1 and snap["wrench_tz"] == 19
        assert [snap[k] for k in ipc.LEG_FIELDS] == [8, 9, 10, 11, 12, 13]
        assert set(snap.values) == set(ipc.CYCLE_NAMES)  # the cycle's part is the same 37 fields as before
        reader.close()
    finally:
        writer.close()


def test_quaternion_matches_the_platforms_rotation() -> None:
    from rtcontrol.model.platform import rotation_rpy
    from rtcontrol.service.live import quaternion

    r, p, y = 0.1, -0.2, 0.3
    qx, qy, qz, qw = quaternion(r, p, y)
    m = [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw),
         2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw),
         2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]
    assert all(abs(a - b) < 1e-12 for a, b in zip(m, [float(v) for v in rotation_rpy(r, p, y)], strict=True))


@needs_root
def test_status_watch_redraws_until_ctrl_c(tmp_path: Path) -> None:
    d = Daemon(tmp_path)
    try:
        pid, fd = pty.fork()
        if pid == 0:  # the child: `rtcontrol status --watch` on the pty (a terminal: ANSI redraws)
            os.chdir(ROOT)
            # a suite started as a background job inherits SIGINT ignored, and exec keeps it so: Ctrl-C
            # must reach the child as it does from a terminal
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.execv(sys.executable, [sys.executable, "-m", "rtcontrol.cli", "status", "--watch", "--rate", "20",
                                      "--socket", d.sock])
        out = b""
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            if select.select([fd], [], [], 0.1)[0]:
                try:
                    out += os.read(fd, 65536)
                except OSError:
                    break
        os.kill(pid, signal.SIGINT)  # Ctrl-C
        deadline = time.monotonic() + 10
        code = None
        while time.monotonic() < deadline:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                code = os.waitstatus_to_exitcode(status)
                break
            if select.select([fd], [], [], 0.05)[0]:
                with contextlib.suppress(OSError):
                    out += os.read(fd, 65536)
        os.close(fd)
        text = out.decode("utf-8", "replace")
        frames = text.count("\x1b[H")  # one cursor-home per redraw
        print(f"\nstatus --watch: {frames} redraws in ~1.5 s at --rate 20")
        assert code == 0, text[-2000:]
        assert frames >= 5, text[-2000:]
        last = text.rsplit("\x1b[H", 1)[-1]
        assert "state      ESTOP" in last and "pose" in last and "reference" in last and "timing" in last, last
        assert "\x1b[?25h" in text  # the cursor is given back
    finally:
        d.stop()


def test_status_watch_exits_3_without_a_daemon(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "rtcontrol.cli", "status", "--watch", "--socket",
                        str(tmp_path / "none.sock")], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == client.EXIT_UNREACHABLE, r.stderr


def test_live_needs_foxglove_or_says_how(tmp_path: Path) -> None:
    # foxglove-sdk hidden from the daemon (a module of that name that is None): exit 2 with the install hint
    hide = tmp_path / "hide"
    hide.mkdir()
    (hide / "sitecustomize.py").write_text("import sys\nsys.modules['foxglove'] = None\n")
    env = {**os.environ, "PYTHONPATH": f"{hide}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    r = subprocess.run([sys.executable, "-m", "rtcontrol.cli", "daemon", "--sim", "--live", "127.0.0.1:0",
                        "--socket", str(tmp_path / "s.sock"), "--runs", str(tmp_path / "runs")],
                       capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert r.returncode == 2, r.stderr
    assert "pip install rtcontrol[live]" in r.stderr


SECONDS = 2.0
FLOOR_HZ = 50.0


async def _watch(url: str, seconds: float) -> tuple[dict[str, int], dict[str, dict], dict[str, dict], dict[str, str]]:
    """Subscribe to every channel; count the message frames per topic for `seconds`; the first and last JSON
    message of each topic, and each topic's schema name."""
    import websockets

    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                  max_size=None) as ws:
        topics: dict[int, str] = {}
        schemas: dict[str, str] = {}
        encodings: dict[int, str] = {}
        deadline = time.monotonic() + 10
        while len(topics) < 8 and time.monotonic() < deadline:
            msg = await asyncio.wait_for(ws.recv(), 10)
            if isinstance(msg, str):
                m = json.loads(msg)
                if m["op"] == "advertise":
                    for ch in m["channels"]:
                        topics[ch["id"]] = ch["topic"]
                        schemas[ch["topic"]] = ch["schemaName"]
                        encodings[ch["id"]] = ch["encoding"]
        subs = list(topics)
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": i, "channelId": c} for i, c in enumerate(subs)]}))
        counts = dict.fromkeys(topics.values(), 0)
        first: dict[str, dict] = {}
        last: dict[str, dict] = {}
        t0 = None
        while True:
            msg = await asyncio.wait_for(ws.recv(), 10)
            if not isinstance(msg, bytes) or msg[0] != 1:  # 1: message data
                continue
            sub, _log_time = struct.unpack_from("<IQ", msg, 1)
            topic = topics[subs[sub]]
            if t0 is None:
                t0 = time.monotonic()  # from the first frame: the subscription's set-up is not the rate
            if time.monotonic() - t0 > seconds:
                break
            counts[topic] += 1
            if encodings[subs[sub]] == "json":
                last[topic] = json.loads(msg[13:])
                first.setdefault(topic, last[topic])
        return counts, first, last, schemas


@needs_root
def test_live_server_streams_pose_and_force_at_50_hz(tmp_path: Path) -> None:
    pytest.importorskip("foxglove", reason="foxglove-sdk not installed (pip install rtcontrol[live])")
    pytest.importorskip("websockets")
    d = Daemon(tmp_path, devices=["--sim", "--live", "127.0.0.1:0"])  # port 0: the status reply names it
    try:
        url = d.status()["live"]
        assert url and url.startswith("ws://127.0.0.1:"), d.logtext()
        d.arm()
        rep = d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"))  # z up 3 mm in 3 s: the legs move
        assert rep["ok"], rep
        counts, first, last, schemas = asyncio.run(_watch(url, SECONDS))
        print(f"\nlive: {', '.join(f'{t} {n / SECONDS:.0f} Hz' for t, n in sorted(counts.items()))}")
        assert schemas["/platform/pose"] == "foxglove.PoseInFrame"
        assert schemas["/tf"] == "foxglove.FrameTransforms"
        for topic in ("/platform/pose", "/platform/wrench", "/platform/reference", "/platform/legs",
                      "/platform/state", "/tf"):
            assert counts[topic] >= 0.8 * FLOOR_HZ * SECONDS, (topic, counts)
        w, legs, st = last["/platform/wrench"], last["/platform/legs"], last["/platform/state"]
        assert all(math.isfinite(w[k]) for k in ("force_N", "fx_N", "fz_N", "tz_Nm")), w
        assert len(legs["length_m"]) == 6 and all(0.1 < v < 2.0 for v in legs["length_m"]), legs
        moved = max(abs(a - b) for a, b in zip(legs["length_m"], first["/platform/legs"]["length_m"], strict=True))
        assert moved > 2e-4, (first["/platform/legs"], legs)  # ~1 mm/s for 2 s
        assert st["state"] == "RUNNING" and st["experiment"] == "slow" and st["running"], st
        assert st["faults"] and st["faults"][0] == "ESTOP_LINK", st  # the board's start-up latch, by name
    finally:
        d.stop()
