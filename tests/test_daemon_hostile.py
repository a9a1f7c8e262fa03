"""The daemon under a hostile local user and a hostile disk (issue 17, items 7-12): the e-stop always gets
through, nothing a request or a file holds takes the service down, and every run folder says how it ended.

Wall clock, subprocesses, the embedded simulator at 250 Hz (tests/test_daemon.py's config). Behaviour
only: timeouts are generous and no assertion depends on the machine's speed; the e-stop latencies
are printed (`pytest -s`), not asserted.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_daemon import NOBODY, ROOT, Daemon, _alive, _make_config, as_user, wait_for

from rtcontrol.service import client

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="the daemon tests switch uids and mount (run as root)")


@pytest.fixture
def base() -> Iterator[Path]:
    # as tests/test_daemon.py's: not tmp_path (0700 parents), the unprivileged clients must reach the socket
    path = Path(tempfile.mkdtemp(prefix="rtcd-"))
    path.chmod(0o755)
    yield path
    shutil.rmtree(path, ignore_errors=True)


def _limit_fds(n: int):  # noqa: ANN202 - a preexec_fn
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (n, n))
    return apply


class Flood:
    """A forked child as `uid` that opens up to `hold` connections and keeps them, and keeps opening and
    closing more (`churn`) until stopped: the unprivileged flood of issue 17."""

    def __init__(self, sock: str, uid: int, hold: int, churn: bool = True) -> None:
        self.r, w = os.pipe()
        self.stop_r, self.stop_w = os.pipe()
        self.pid = os.fork()
        if self.pid == 0:
            try:
                os.close(self.r)
                resource.setrlimit(resource.RLIMIT_NOFILE, (hold + 256, hold + 256))
                os.setgroups([])
                os.setgid(uid)
                os.setuid(uid)
                held = []
                for _ in range(hold):
                    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                    s.setblocking(False)
                    try:
                        s.connect(sock)
                        held.append(s)
                    except (BlockingIOError, ConnectionRefusedError, OSError):
                        s.close()
                os.write(w, json.dumps({"held": len(held)}).encode())
                os.close(w)
                while churn and not select.select([self.stop_r], [], [], 0)[0]:
                    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                    s.setblocking(False)
                    with contextlib.suppress(OSError):
                        s.connect(sock)
                    s.close()
                if not churn:
                    select.select([self.stop_r], [], [])
            finally:
                os._exit(0)
        os.close(w)
        self.started = json.loads(os.read(self.r, 4096) or b"{}")

    def stop(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self.stop_w, b"x")
        os.waitpid(self.pid, 0)
        for fd in (self.r, self.stop_r, self.stop_w):
            with contextlib.suppress(OSError):
                os.close(fd)


def _timed_estop_as(uid: int, sock: str) -> dict:
    """`rtcontrol estop --json` as `uid` (in-process CLI in a forked child): exit code, reply, seconds taken."""
    from rtcontrol.cli import main as cli

    cli.build_parser()  # import everything first: the child may not read root's venv

    def run() -> dict:
        import io
        from contextlib import redirect_stdout

        out = io.StringIO()
        t0 = time.monotonic()
        with redirect_stdout(out):
            code = cli.main(["estop", "--socket", sock, "--json", "--timeout", "60"])
        return {"code": code, "reply": json.loads(out.getvalue() or "{}"), "s": time.monotonic() - t0}

    return as_user(uid, uid, run)


# --- 7, 8: connection floods and descriptor exhaustion --------------------------------------------
def test_estop_gets_through_a_flood_that_exhausts_the_services_descriptors(base: Path) -> None:
    """An unprivileged user holds thousands of idle connections and keeps opening more, against a daemon
    allowed 512 descriptors: the service neither dies (EMFILE) nor refuses, and that same user's
    `rtcontrol estop` latches ESTOP mid-run."""
    d = Daemon(base, preexec_fn=_limit_fds(512))
    flood = None
    try:
        d.arm()
        rep = d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"))
        assert rep["ok"], rep
        flood = Flood(d.sock, NOBODY, hold=3000)
        assert flood.started["held"] > 600  # far more than the service has descriptors for
        res = [_timed_estop_as(NOBODY, d.sock) for _ in range(3)]
        print(f"\ne-stop through the flood (3000 held + churn, 512 fds): {[round(r['s'], 3) for r in res]} s")
        for r in res:
            assert r["code"] == 0 and r["reply"]["ok"] and r["reply"]["state"] == "ESTOP", r
        st = d.status()  # root still gets status
        assert st["state"] == "ESTOP" and st["fault"]["kind"] == "ESTOP_SOFTWARE"
    finally:
        if flood is not None:
            flood.stop()
        log = d.logtext()
        d.stop()
    assert d.proc.returncode == 0, log
    assert "Traceback" not in log, log
    assert "service process failed" not in log


# --- 9: slow readers and a big experiment ---------------------------------------------------------
class SlowReader(threading.Thread):
    """Pipelines status requests and reads a few bytes now and then; reconnects when dropped."""

    def __init__(self, sock: str) -> None:
        super().__init__(daemon=True)
        self.sock = sock
        self.running = True
        self.drops = 0

    def run(self) -> None:
        burst = b'{"cmd": "status"}\n' * 500
        while self.running:
            try:
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
                s.connect(self.sock)
                s.setblocking(False)
                while self.running:
                    with contextlib.suppress(BlockingIOError):
                        s.send(burst)
                    with contextlib.suppress(BlockingIOError):
                        if s.recv(64) == b"":
                            break
                    time.sleep(0.05)
            except OSError:
                pass
            finally:
                s.close()
            self.drops += 1
            time.sleep(0.05)


def _big_experiment(path: Path, mbytes: int) -> None:
    """A valid experiment of `mbytes` MB (a long description): slow to parse, harmless to run."""
    with path.open("w") as f:
        f.write("name: big\nduration_s: 5.0\nreference:\n  waypoints:\n    - {t_s: 0.0, z_mm: 0.0}\n"
                "    - {t_s: 3.0, z_mm: 2.0}\n  force_N: 0.0\ndescription: >\n")
        line = "  " + "lorem ipsum dolor sit amet " * 3 + "\n"
        for _ in range(mbytes * (1 << 20) // len(line)):
            f.write(line)


@pytest.mark.timeout(900)
def test_estop_beats_slow_readers_and_a_20mb_experiment(base: Path) -> None:
    cfg = _make_config(base)
    with (cfg / "service.yaml").open("a") as f:
        f.write("max_experiment_bytes: 33554432\n")  # let the 20 MB file be read: the loading is the point
    big = base / "big.yaml"
    _big_experiment(big, 20)
    d = Daemon(base, cfg=cfg)
    readers = [SlowReader(d.sock) for _ in range(4)]
    try:
        d.arm()
        for r in readers:
            r.start()
        time.sleep(1.0)
        start_reply: dict = {}

        def start() -> None:
            start_reply.update(client.request(d.sock, {"cmd": "start", "experiment": str(big)}, timeout_s=600))

        t = threading.Thread(target=start, daemon=True)
        t.start()
        time.sleep(0.5)  # the start is in, its file being read
        t0 = time.monotonic()
        rep = client.request(d.sock, {"cmd": "estop"}, timeout_s=60)
        latency = time.monotonic() - t0
        print(f"\ne-stop with 4 slow readers and a 20 MB experiment loading: {latency * 1e3:.0f} ms")
        assert rep["ok"] and rep["state"] == "ESTOP", rep
        t.join(600)
        assert start_reply, "no reply to the start"
        # the e-stop was applied before the start: the start is refused, nothing ran
        assert start_reply["ok"] is False and start_reply["code"] == "refused", start_reply
        assert "ESTOP" in start_reply["error"]
        st = d.status()
        assert st["state"] == "ESTOP" and st["experiment"]["finished_runs"] == 0
        assert not d.runs.exists() or not any(d.runs.iterdir())
        assert sum(r.drops for r in readers) > 0  # the slow readers were dropped, not buffered without bound
    finally:
        for r in readers:
            r.running = False
        d.stop()
    assert d.proc.returncode == 0, d.logtext()


# --- 9, 10: hostile experiment files ---------------------------------------------------------------
def _hostile_files(folder: Path) -> list[tuple[str, str, str]]:
    """(name, path, what the reply's error says) for files the daemon must refuse as `config`."""
    good = "name: x\nduration_s: 1.0\nreference:\n  pose: {z_mm: 1.0}\n  force_N: 0.0\n"
    files: list[tuple[str, str, str]] = []

    def put(name: str, data: bytes, expect: str) -> None:
        p = folder / name
        p.write_bytes(data)
        files.append((name, str(p), expect))

    put("latin1.yaml", good.encode() + b"description: caf\xe9\n", "UTF-8")
    put("bigint.yaml", good.replace("1.0\n", "1" + "0" * 399 + "\n", 1).encode(), "too large")
    put("deep.yaml", ("name: x\nduration_s: 1.0\nreference: " + "[" * 20000 + "]" * 20000 + "\n").encode(), "")
    put("nul.yaml", (good + 'platform: "/tmp/a\\0b.yaml"\n').encode(), "")
    put("huge.yaml", good.encode() + b"description: >\n" + b"  lorem ipsum\n" * 200000, "larger than")
    fifo = folder / "fifo.yaml"
    os.mkfifo(fifo)
    files.append(("fifo", str(fifo), "FIFO"))
    files.append(("device", "/dev/zero", "device"))
    files.append(("folder", str(folder), "folder"))
    return files


def test_hostile_experiment_files_are_refused_and_change_nothing(base: Path) -> None:
    d = Daemon(base)
    try:
        d.arm()
        before = d.status()
        for name, path, expect in _hostile_files(base):
            rep = d.req(cmd="start", experiment=path)
            assert rep["ok"] is False and rep["code"] == "config", (name, rep)
            assert expect in rep["error"], (name, rep)
        rep = json.loads(client.raw_request(d.sock, b'{"cmd": "start", "experiment": "/tmp/a\\u0000b.yaml"}\n',
                                            timeout_s=30))
        assert rep["ok"] is False and rep["code"] == "invalid" and "NUL" in rep["error"], rep
        after = d.status()
        assert after["state"] == "HOLD" and after["faults_total"] == before["faults_total"]
        assert not d.runs.exists() or not any(d.runs.iterdir())
        rep = d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"))  # and a good one still runs
        assert rep["ok"] and rep["state"] == "RUNNING", rep
        assert d.req(cmd="stop")["ok"]
    finally:
        d.stop()
    assert d.proc.returncode == 0, d.logtext()
    assert "Traceback" not in d.logtext()


# --- 10: a full and a read-only runs folder --------------------------------------------------------
@contextlib.contextmanager
def _tmpfs(path: Path, size: str) -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size},mode=0755", "tmpfs", str(path)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _remount(path: Path, opts: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{opts}", str(path)], check=True)


def test_a_read_only_runs_folder_is_refused_at_start(base: Path) -> None:
    cfg = _make_config(base)
    with _tmpfs(base / "runs", "1m") as runs:
        _remount(runs, "ro")
        r = subprocess.run([sys.executable, "-m", "rtcontrol.cli", "daemon", "--sim", "--config", str(cfg),
                            "--socket", str(base / "control.sock"), "--runs", str(runs)],
                           capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "runs folder is not writable" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (base / "control.sock").exists()


def test_a_disk_that_fills_during_a_run_stops_it_and_the_daemon_stays_up(base: Path) -> None:
    with _tmpfs(base / "runs", "400k") as runs:
        d = Daemon(base)
        try:
            d.arm()
            rep = d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"))  # 30 s: far more than 400 kB of rows
            assert rep["ok"], rep
            run = Path(rep["run"])
            wait_for(lambda: d.status()["state"] == "HOLD", 120, "the controlled stop on the full disk", d)
            st = d.status()
            assert st["fault"] is None and st["loop_alive"]  # a stop, not a fault; the daemon is up
            assert (run / "incomplete").exists()  # what was recorded is marked incomplete
            rows = read_csv_prefix(run / "telemetry.csv")
            assert rows > 10
            assert "stopping the run" in d.logtext()
            # a start on the full disk, then on a read-only one: `io` replies, nothing else changes
            rep = d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"))
            assert rep["ok"] is False and rep["code"] == "io", rep
            _remount(runs, "ro")
            rep = d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"))
            assert rep["ok"] is False and rep["code"] == "io", rep
            assert d.status()["state"] == "HOLD"
        finally:
            d.stop()
            log = d.logtext()
    assert d.proc.returncode == 0, log
    assert "service process failed" not in log, log


def read_csv_prefix(path: Path) -> int:
    """Rows of a telemetry.csv cut anywhere (a full disk): the complete lines after the header."""
    text = path.read_text()
    return max(0, text.count("\n") - 1)


# --- 11: the socket path ---------------------------------------------------------------------------
def test_a_file_at_the_socket_path_is_left_alone_and_empty_sockets_are_refused(base: Path) -> None:
    cfg = _make_config(base)
    precious = base / "precious.txt"
    precious.write_text("keep me")
    r = subprocess.run([sys.executable, "-m", "rtcontrol.cli", "daemon", "--sim", "--config", str(cfg),
                        "--socket", str(precious), "--runs", str(base / "runs")],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2 and "not a socket" in r.stderr, (r.returncode, r.stderr[-2000:])
    assert precious.read_text() == "keep me"
    (cfg / "service.yaml").write_text('socket: ""\n')
    for args in (["daemon", "--sim", "--config", str(cfg)], ["check-config", "--config", str(cfg)]):
        r = subprocess.run([sys.executable, "-m", "rtcontrol.cli", *args], capture_output=True, text=True,
                           timeout=120, cwd=ROOT)
        assert r.returncode != 0 and "socket" in (r.stdout + r.stderr), (args, r.stdout, r.stderr)
        assert "Traceback" not in r.stderr, r.stderr


# --- 12: how every run folder ended ----------------------------------------------------------------
def test_every_run_folder_says_whether_it_completed_and_why_not(base: Path) -> None:
    cfg = _make_config(base)
    (cfg / "short.yaml").write_text("name: short\nduration_s: 1.0\nreference:\n  pose: {z_mm: 1.0}\n  force_N: 0.0\n")
    d = Daemon(base, cfg=cfg)
    try:
        d.arm()
        # a run that runs its course
        rep = d.req(cmd="start", experiment=str(cfg / "short.yaml"))
        assert rep["ok"], rep
        done = Path(rep["run"])
        wait_for(lambda: (done / "summary.json").exists(), 60, "summary of the short run", d)
        s = json.loads((done / "summary.json").read_text())
        assert s["safety"]["completed"] is True and s["safety"]["end_reason"] is None, s["safety"]
        assert not (done / "incomplete").exists()
        assert s["whole_run"]["cycles"] == s["rows"] and "metrics_window" in s
        assert s["whole_run"]["force_max_N"] is not None
        # a run cut by `stop`
        rep = d.req(cmd="start", experiment=str(cfg / "slow.yaml"))
        assert rep["ok"], rep
        stopped = Path(rep["run"])
        assert (stopped / "incomplete").exists()
        wait_for(lambda: (d.status()["experiment"]["run_time_s"] or 0) > 0.5, 30, "run time > 0.5 s", d)
        assert d.req(cmd="stop")["ok"]
        wait_for(lambda: (stopped / "summary.json").exists(), 60, "summary of the stopped run", d)
        s = json.loads((stopped / "summary.json").read_text())
        assert s["safety"]["completed"] is False and "stop" in s["safety"]["end_reason"], s["safety"]
        assert not (stopped / "incomplete").exists()
        # a run cut by SIGTERM
        rep = d.req(cmd="start", experiment=str(cfg / "slow.yaml"))
        assert rep["ok"], rep
        termed = Path(rep["run"])
        wait_for(lambda: (d.status()["experiment"]["run_time_s"] or 0) > 0.5, 30, "run time > 0.5 s", d)
        d.proc.send_signal(signal.SIGTERM)
        assert d.proc.wait(60) == 0, d.logtext()
    finally:
        d.stop()
    s = json.loads((termed / "summary.json").read_text())
    assert s["safety"]["completed"] is False and "SIGTERM" in s["safety"]["end_reason"], s["safety"]


def _summarize(folder: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtcontrol.cli", "summarize", str(folder), "--json"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)


def test_sigkill_of_the_daemon_leaves_a_marked_folder_that_the_next_start_summarizes(base: Path) -> None:
    d = Daemon(base)
    try:
        d.arm()
        rep = d.req(cmd="start", experiment=str(d.cfg / "slow.yaml"))
        assert rep["ok"], rep
        run = Path(rep["run"])
        wait_for(lambda: (d.status()["experiment"]["run_time_s"] or 0) > 1.0, 30, "run time > 1 s", d)
        st = d.status()
        os.kill(st["service_pid"], signal.SIGKILL)  # the recorder first: nobody finishes the folder
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(30)
        wait_for(lambda: not _alive(st["service_pid"]), 30, "the service process gone", d)
    finally:
        d.stop()
    assert (run / "incomplete").exists() and not (run / "summary.json").exists()
    (base / "daemon.log").rename(base / "daemon-1.log")
    d = Daemon(base, cfg=d.cfg)  # the next start summarizes what the killed one left
    try:
        wait_for(lambda: (run / "summary.json").exists(), 120, "the interrupted run summarized at start", d)
    finally:
        d.stop()
    s = json.loads((run / "summary.json").read_text())
    assert s["safety"]["completed"] is False and "interrupted" in s["safety"]["end_reason"], s["safety"]
    assert s["rows"] > 0 and s["name"] == "slow" and s["whole_run"]["cycles"] == s["rows"]
    assert not (run / "incomplete").exists()
    r = _summarize(run)  # already summarized: left as it is
    assert r.returncode == 0 and "already summarized" in r.stderr


def test_sigkill_of_run_sim_leaves_a_marked_folder_that_summarize_finishes(base: Path) -> None:
    cfg = _make_config(base)
    out = base / "out"
    proc = subprocess.Popen([sys.executable, "-m", "rtcontrol.cli", "run", "--sim", "--out", str(out), "--config",
                             str(cfg), str(cfg / "slow.yaml")], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        def rows() -> int:
            files = list(out.glob("*/telemetry.csv"))
            return read_csv_prefix(files[0]) if files else 0

        wait_for(lambda: rows() > 2000 or proc.poll() is not None, 300, "telemetry of the lockstep run")
        assert proc.poll() is None, "the run ended before it could be killed"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    (run,) = [p for p in out.iterdir() if p.is_dir()]
    assert (run / "incomplete").exists() and not (run / "summary.json").exists()
    r = _summarize(run)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["safety"]["completed"] is False and s["rows"] > 0 and s["name"] == "slow"
