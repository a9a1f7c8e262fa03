"""The daemon through its control socket, against the embedded simulator (wall clock, subprocesses).

Each test starts `python -m rtcontrol.cli daemon --sim` on a test config: 250 Hz (this 2-core
machine is shared with other jobs) and a plant whose disabled legs barely sink under gravity
(B raised 1000x: the stock ball screws let the platform settle onto its end stops within ~2 s of
the drives being disabled, and arming from there trips LEG_LENGTH). Timeouts are generous; no
assertion depends on the machine's speed.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from rtcontrol.runtime.telemetry import FIELDS
from rtcontrol.service import client

ROOT = Path(__file__).resolve().parents[1]
RATE = 250
NOBODY = 65534
MOTION_GID = 100  # "users": the test's motion group

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="the daemon tests switch uids (run as root)")


def _make_config(folder: Path) -> Path:
    cfg = folder / "config"
    cfg.mkdir()
    for f in ("platform.yaml", "controller.yaml", "devices.yaml", "leg_drive.eds"):
        shutil.copy(ROOT / "config" / f, cfg / f)
    ctl = (cfg / "controller.yaml").read_text()
    ctl = re.sub(r"(?m)^rate_hz: .*$", f"rate_hz: {RATE}", ctl)
    ctl = re.sub(r"(?m)^  cpu: .*$", "  cpu: null", ctl)
    ctl = re.sub(r"(?m)^  dma_latency: .*$", "  dma_latency: false", ctl)
    ctl = re.sub(r"(?m)^  sched_fifo_priority: .*$", "  sched_fifo_priority: 40", ctl)
    ctl = re.sub(r"(?m)^  overruns_in_a_row: .*$", "  overruns_in_a_row: 200", ctl)
    # a 200 ms stall of this shared machine is not the REALTIME_STALL these tests are about (the drills test it);
    # 100 ms was not enough: at load ~6 the serial wall-clock part saw a 112 ms gap (28 periods) fault a run
    ctl, n = re.subn(r"(?m)^  feedback_timeout_periods: .*$", f"  feedback_timeout_periods: {RATE // 5}", ctl)
    assert n == 1
    (cfg / "controller.yaml").write_text(ctl)
    plat = (cfg / "platform.yaml").read_text()
    plat, n = re.subn(r"B_Nm_s_per_rad: [0-9.e+-]+", "B_Nm_s_per_rad: 2.0e-2", plat)
    assert n == 1
    (cfg / "platform.yaml").write_text(plat)
    # generous heartbeat timeouts: this shared machine stalls processes for 100+ ms at times
    dev = (cfg / "devices.yaml").read_text()
    for key in ("drive_consumer_timeout_ms", "drive_heartbeat_timeout_ms", "heartbeat_timeout_ms"):
        dev, n = re.subn(rf"(?m)^(\s*){key}: \d+", rf"\g<1>{key}: 1500", dev)
        assert n == 1, key
    (cfg / "devices.yaml").write_text(dev)
    (cfg / "service.yaml").write_text(f'socket_mode: "0666"\nmotion_group: {MOTION_GID_NAME}\n')
    (cfg / "experiments").mkdir()
    shutil.copy(ROOT / "config" / "experiments" / "fig9-sponge-5N.yaml", cfg / "experiments")
    (cfg / "slow.yaml").write_text(
        "name: slow\nduration_s: 30.0\nreference:\n  waypoints:\n    - {t_s: 0.0, z_mm: 0.0}\n"
        "    - {t_s: 3.0, z_mm: 3.0}\n  force_N: 0.0\n")
    return cfg


MOTION_GID_NAME = "users"


class Daemon:
    """`rtcontrol daemon` in a subprocess: `--sim` on _make_config's config unless told `cfg` and `devices`
    (e.g. ["--sim-info", FILE]); returns once it is ready (devices up) or fails with its log."""

    def __init__(self, base: Path, env: dict[str, str] | None = None, *, cfg: Path | None = None,
                 devices: list[str] | None = None, ready_s: float = 90,
                 preexec_fn: Callable[[], None] | None = None) -> None:
        self.base = base
        self.cfg = cfg if cfg is not None else _make_config(base)
        self.sock = str(base / "control.sock")
        self.runs = base / "runs"
        self.log = (base / "daemon.log").open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rtcontrol.cli", "daemon", *(devices or ["--sim"]), "--config", str(self.cfg),
             "--socket", self.sock, "--runs", str(self.runs)],
            stdout=self.log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}, cwd=ROOT,
            preexec_fn=preexec_fn)
        try:
            wait_for(lambda: os.path.exists(self.sock) and self.try_status().get("ready"), ready_s, "daemon ready",
                     self)
        except BaseException:
            self.stop()
            raise

    def req(self, **kw: object) -> dict:
        return client.request(self.sock, kw, timeout_s=30)

    def status(self) -> dict:
        return self.req(cmd="status")

    def try_status(self) -> dict:
        if self.proc.poll() is not None:
            raise AssertionError(f"daemon exited {self.proc.returncode}:\n{self.logtext()}")
        try:
            return self.status()
        except client.Unreachable:
            return {}

    def logtext(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return (self.base / "daemon.log").read_text()

    def arm(self) -> None:
        assert self.status()["state"] == "ESTOP"  # the board starts latched (fail-safe)
        assert self.req(cmd="reset")["ok"]
        reply = self.req(cmd="arm")
        assert reply["ok"], (reply, self.logtext())
        assert reply["state"] == "HOLD"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


def wait_for(pred: Callable[[], object], timeout: float, what: str, d: Daemon | None = None) -> object:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}" + (f"\n{d.logtext()}" if d else ""))


@pytest.fixture
def base() -> Iterator[Path]:
    # not pytest's tmp_path: its parents are 0700, and the unprivileged client must reach the socket
    path = Path(tempfile.mkdtemp(prefix="rtcd-"))
    path.chmod(0o755)
    yield path
    shutil.rmtree(path, ignore_errors=True)


class NotifyListener:
    """A fake $NOTIFY_SOCKET (abstract address): a thread collects every datagram, in order."""

    def __init__(self) -> None:
        self.name = f"@rtcontrol-test-{os.getpid()}-{time.monotonic_ns()}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name[1:])
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self.running = True
        self.thread = threading.Thread(target=self._collect, daemon=True)
        self.thread.start()

    def _collect(self) -> None:
        while self.running:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            now = time.monotonic()
            self.messages.extend((now, m) for m in data.decode().split("\n"))

    def since(self, t: float) -> list[str]:
        return [m for ts, m in list(self.messages) if ts >= t]

    def close(self) -> None:
        self.running = False
        self.thread.join(5)
        self.sock.close()


@pytest.fixture
def notify() -> Iterator[NotifyListener]:
    n = NotifyListener()
    yield n
    n.close()


def as_user(uid: int, gid: int, fn: Callable[[], object]) -> object:
    """Run fn() in a forked child with the given uid/gid (no supplementary groups); return its JSON result."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(gid)
            os.setuid(uid)
            try:
                result = fn()
            except BaseException as exc:  # noqa: BLE001 - reported to the parent
                result = {"child_error": repr(exc)}
            os.write(w, json.dumps(result).encode())
        finally:
            os._exit(0)
    os.close(w)
    data = b""
    while chunk := os.read(r, 65536):
        data += chunk
    os.close(r)
    os.waitpid(pid, 0)
    return json.loads(data)


def read_csv(path: Path) -> list[dict[str, float]]:
    with path.open() as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == FIELDS
    assert all(len(r) == len(FIELDS) for r in rows[1:]), "a truncated row"
    return [dict(zip(FIELDS, map(float, r), strict=True)) for r in rows[1:]]


def run_cli(d: Daemon, *args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "rtcontrol.cli", *args, "--socket", d.sock, "--timeout", "60"]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_operator_session(base: Path, notify: NotifyListener) -> None:
    """arm, start, status while running, stop, start again, e-stop mid-run (from an unprivileged user),
    latched, reset does not move; sd_notify READY/STATUS/WATCHDOG, and no pings while the loop stalls."""
    d = Daemon(base, env={"NOTIFY_SOCKET": notify.name, "WATCHDOG_USEC": "400000"})
    try:
        wait_for(lambda: "READY=1" in notify.since(0), 30, "READY=1", d)
        st = d.status()
        assert st["state"] == "ESTOP" and st["fault"]["kind"] == "ESTOP_LINK"
        assert st["sim"] and st["rate_hz"] == RATE and st["you"]["may_command"]
        assert os.stat(d.sock).st_mode & 0o777 == 0o666

        # the CLI: exit codes and --json
        r = run_cli(d, "arm")
        assert r.returncode == 1 and "reset" in r.stderr  # latched: arm is refused until a reset
        r = run_cli(d, "reset", "--json")
        assert r.returncode == 0 and json.loads(r.stdout)["state"] == "DISABLED"
        r = run_cli(d, "arm")
        assert r.returncode == 0 and "HOLD" in r.stdout, r.stderr
        r = run_cli(d, "status")
        assert r.returncode == 0 and "state      HOLD" in r.stdout

        # run 1: start, status while running, stop
        rep = d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"), id=7)
        assert rep["ok"] and rep["id"] == 7 and rep["state"] == "RUNNING", rep
        run1 = Path(rep["run"])
        wait_for(lambda: (d.status()["experiment"]["run_time_s"] or 0) > 1.0, 30, "run time > 1 s", d)
        st = d.status()
        assert st["state"] == "RUNNING" and st["experiment"]["name"] == "slow"
        assert st["experiment"]["run"] == str(run1) and st["timing"]["compute_us"] > 0
        assert d.req(cmd="arm")["code"] == "refused"
        rep = d.req(cmd="stop")
        assert rep["ok"] and rep["state"] == "HOLD", rep
        wait_for(lambda: (run1 / "summary.json").exists(), 60, "summary of run 1", d)
        summary = json.loads((run1 / "summary.json").read_text())
        assert summary["safety"]["final_state"] == "HOLD" and summary["name"] == "slow"
        rows = read_csv(run1 / "telemetry.csv")
        states = {int(r["state"]) for r in rows}
        assert 3 in states and int(rows[-1]["state"]) == 2  # RUNNING recorded, then back to HOLD
        assert (run1 / "config" / "experiment.yaml").exists()
        # run.mcap after the summary (a child process of the service): one message per row on the time base
        wait_for(lambda: (run1 / "run.mcap").exists(), 60, "run.mcap of run 1", d)
        from mcap.reader import make_reader

        with (run1 / "run.mcap").open("rb") as f:
            reader = make_reader(f)
            s = reader.get_summary()
            assert s is not None and s.statistics is not None
            counts = {s.channels[i].topic: n for i, n in s.statistics.channel_message_counts.items()}
            assert counts["/telemetry/state"] == len(rows) == summary["rows"]
            t0_ns = int({m.name: m.metadata for m in reader.iter_metadata()}["time_base"]["t0_unix_ns"])
            first = next(reader.iter_messages(topics=["/telemetry/state"]))[2]
        assert first.log_time == t0_ns and float(rows[0]["t_s"]) == 0.0  # t = 0: the run's first cycle
        assert abs(t0_ns / 1e9 - time.time()) < 600  # the daemon's t = 0 is on the wall clock

        # run 2: an unprivileged user may not start anything, but may e-stop
        def unprivileged() -> dict:
            return {"status": d.req(cmd="status"), "start": d.req(cmd="start", experiment=str(d.cfg / "slow.yaml")),
                    "arm": d.req(cmd="arm")}

        res = as_user(NOBODY, NOBODY, unprivileged)
        assert res["status"]["ok"] and res["status"]["you"]["may_command"] is False
        assert res["start"]["code"] == "unauthorized" and res["arm"]["code"] == "unauthorized"
        assert d.status()["state"] == "HOLD"
        rep = d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"))
        assert rep["ok"], rep
        run2 = Path(rep["run"])
        wait_for(lambda: (d.status()["experiment"]["run_time_s"] or 0) > 1.0, 30, "run 2 > 1 s", d)
        rep = as_user(NOBODY, NOBODY, lambda: d.req(cmd="estop"))
        assert rep["ok"] and rep["state"] == "ESTOP", rep
        st = d.status()
        assert st["state"] == "ESTOP" and st["fault"]["kind"] == "ESTOP_SOFTWARE"
        wait_for(lambda: (run2 / "summary.json").exists(), 60, "summary of run 2", d)
        summary = json.loads((run2 / "summary.json").read_text())
        assert summary["safety"]["final_state"] == "ESTOP"
        assert [e["kind"] for e in summary["safety"]["events"]] == ["ESTOP_SOFTWARE"]
        rows = read_csv(run2 / "telemetry.csv")
        k = next(i for i, r in enumerate(rows) if int(r["state"]) == 6)
        assert int(rows[k]["fault"]) == 2  # ESTOP_SOFTWARE
        after = rows[k + 1:]
        assert after and all(int(r["state"]) == 6 for r in after)  # latched
        assert all(r[f"volt_{i}"] == 0.0 for r in after for i in range(1, 7))  # quick stop: no voltage
        time.sleep(0.5)
        assert d.status()["state"] == "ESTOP"  # still latched
        assert d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"))["code"] == "refused"

        # reset: DISABLED, and nothing moves
        z0 = d.status()["pose"][2]
        rep = d.req(cmd="reset")
        assert rep["ok"] and rep["state"] == "DISABLED", rep
        time.sleep(1.0)
        st = d.status()
        assert st["state"] == "DISABLED" and st["fault"] is None
        assert abs(st["pose"][2] - z0) < 2e-4, (st["pose"][2], z0)

        # sd_notify: STATUS lines followed the states, WATCHDOG pings arrived while the loop ran
        msgs = notify.since(0)
        assert msgs.index("READY=1") < msgs.index("STATUS=RUNNING, running slow")
        assert any(m.startswith("STATUS=ESTOP (ESTOP_SOFTWARE)") for m in msgs)
        assert msgs.count("WATCHDOG=1") >= 5
        # a stalled loop (SIGSTOP) gets no pings; they resume when it runs again
        os.kill(st["pid"], signal.SIGSTOP)
        try:
            time.sleep(0.5)  # a ping already decided may still arrive
            t_stall = time.monotonic()
            time.sleep(1.5)
            stalled = notify.since(t_stall)
        finally:
            os.kill(st["pid"], signal.SIGCONT)
        assert "WATCHDOG=1" not in stalled
        t_cont = time.monotonic()
        wait_for(lambda: "WATCHDOG=1" in notify.since(t_cont), 30, "pings after SIGCONT", d)
    finally:
        d.stop()
    assert d.proc.returncode == 0, d.logtext()
    assert not os.path.exists(d.sock)


MALFORMED = [
    (b"not json\n", "not a JSON line"),
    (b"[1, 2]\n", "JSON object"),
    (b'{"cmd": "fly"}\n', "unknown command"),
    (b'{"cmd": 3}\n', "cmd"),
    (b'{"cmd": "start"}\n', "missing field"),
    (b'{"cmd": "start", "experiment": 5}\n', "must be a str"),
    (b'{"cmd": "arm", "force": true}\n', "unknown field"),
    (b'{"cmd": "status", "id": [1]}\n', "id"),
    (b'{"cmd": "start", "experiment": "relative.yaml"}\n', "absolute"),
    (b'{"cmd": "status", "id": "' + b"x" * 9000 + b'"}\n', "longer than"),
]


def test_bad_requests_change_nothing(base: Path) -> None:
    d = Daemon(base)
    try:
        before = d.status()
        for line, expect in MALFORMED:
            reply = json.loads(client.raw_request(d.sock, line, timeout_s=30))
            assert reply["ok"] is False and expect in reply["error"], (line[:60], reply)
            assert reply["code"] == "invalid"
        rep = d.req(cmd="start", experiment=str(base / "missing.yaml"))
        assert rep["ok"] is False and rep["code"] in ("config", "refused")
        after = d.status()
        assert after["state"] == before["state"] == "ESTOP"
        assert after["faults_total"] == before["faults_total"]
        # a motion group member may command; others may not (peer credentials, not the request's word)
        res = as_user(NOBODY, MOTION_GID, lambda: d.req(cmd="reset"))
        assert res["ok"] and res["state"] == "DISABLED", res
        res = as_user(NOBODY, NOBODY, lambda: [d.req(cmd=c) for c in ("arm", "disarm", "stop", "reset")])
        assert [r["code"] for r in res] == ["unauthorized"] * 4
        assert d.status()["state"] == "DISABLED"
        # the CLI's exit codes for that user (in-process: the venv's interpreter is root's)
        from rtcontrol.cli import main as cli

        cli.build_parser()  # import everything first: the child may not read root's venv
        codes = as_user(NOBODY, NOBODY, lambda: [cli.main([c, "--socket", d.sock, "--json"])
                                                 for c in ("arm", "status")])
        assert codes == [1, 0]
    finally:
        d.stop()
    r = subprocess.run([sys.executable, "-m", "rtcontrol.cli", "status", "--socket", d.sock], capture_output=True,
                       text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 3  # not reachable


def test_sigterm_mid_run_completes_the_run_folder(base: Path) -> None:
    d = Daemon(base)
    try:
        d.arm()
        rep = d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"))
        assert rep["ok"], rep
        run = Path(rep["run"])
        wait_for(lambda: (d.status()["experiment"]["run_time_s"] or 0) > 1.0, 30, "run time > 1 s", d)
        d.proc.send_signal(signal.SIGTERM)
        assert d.proc.wait(60) == 0, d.logtext()
    finally:
        d.stop()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["safety"]["final_state"] in ("HOLD", "DISABLED") and not summary["safety"]["daemon_died"]
    # --sim: the buses are inproc, inside the loop's process: no can.log, and the summary and the log say why
    assert summary["can_log"]["file"] is None and "inproc" in summary["can_log"]["reason"], summary["can_log"]
    assert not (run / "can.log").exists()
    assert "can.log: not recorded in the run folders: --sim" in (base / "daemon.log").read_text()
    assert (run / "plot.png").stat().st_size > 0
    rows = read_csv(run / "telemetry.csv")
    assert int(rows[-1]["state"]) in (2, 0)  # the stop reached HOLD (then the disarm) before the exit
    assert any(int(r["state"]) == 3 for r in rows) and not any(int(r["state"]) in (5, 6) for r in rows)
    assert not os.path.exists(d.sock)


def test_sigkill_leaves_a_readable_run_folder(base: Path) -> None:
    d = Daemon(base)
    try:
        d.arm()
        rep = d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"))
        assert rep["ok"], rep
        run = Path(rep["run"])
        wait_for(lambda: (d.status()["experiment"]["run_time_s"] or 0) > 1.5, 30, "run time > 1.5 s", d)
        last = d.status()
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(30)
        wait_for(lambda: (run / "summary.json").exists(), 60, "the service finishing the run folder", d)
        wait_for(lambda: not _alive(last["service_pid"]), 30, "the service process exiting", d)
    finally:
        d.stop()
    rows = read_csv(run / "telemetry.csv")
    assert rows[-1]["cycle"] >= last["cycle"] - 0.2 * RATE, (rows[-1]["cycle"], last["cycle"])
    # the run folder's time base: t = 0 at the run's first RUNNING cycle, as the status's run_time_s
    assert rows[-1]["t_s"] >= last["experiment"]["run_time_s"] - 0.2
    assert next(r["t_s"] for r in rows if int(r["state"]) == 3) == 0.0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["safety"]["daemon_died"] is True and summary["safety"]["completed"] is False
    assert summary["can_log"]["file"] is None
    assert summary["time_base"]["t0_cycle"] == int(rows[0]["cycle"])
    assert (run / "run.mcap").stat().st_size > 0  # written by the service once the folder is finished


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (reaped by init soon) counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False
