"""`rtcontrol run EXPERIMENT.yaml` without --sim: the experiment goes to the daemon, which runs it on its
devices; the command waits for the run's summary and prints it. The daemon is test_daemon's (--sim, 250 Hz)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import test_daemon
from test_daemon import RATE, Daemon, wait_for

ROOT = Path(__file__).resolve().parents[1]
base = test_daemon.base  # the fixture: a temporary folder the unprivileged client can reach
pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="the daemon tests switch uids (run as root)")


def _default_sigint() -> None:
    # a suite started as a background job inherits SIGINT ignored, and exec keeps it so: the Ctrl-C this
    # test sends must reach the client as it does from a terminal
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _run(exp: Path, sock: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rtcontrol.cli", "run", str(exp), "--socket", sock, "--json",
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            preexec_fn=_default_sigint)


def test_run_goes_to_the_daemon_waits_and_prints_the_summary_and_ctrl_c_stops_it(base: Path) -> None:
    d = Daemon(base)
    try:
        d.arm()
        short = d.cfg / "short.yaml"
        short.write_text("name: short\nduration_s: 1.0\nreference:\n  waypoints:\n    - {t_s: 0.0, z_mm: 0.0}\n"
                         "    - {t_s: 0.5, z_mm: 1.0}\n  force_N: 0.0\n")
        p = _run(short, d.sock)
        out, err = p.communicate(timeout=180)
        assert p.returncode == 0, err[-3000:] + d.logtext()[-3000:]
        s = json.loads(out)
        assert s["name"] == "short" and s["safety"]["completed"] and s["timing"]["mode"] == "wallclock"
        (folder,) = [f for f in d.runs.iterdir() if f.name.startswith("short-")]
        assert (folder / "summary.json").exists() and (folder / "telemetry.csv").exists()
        assert d.status()["state"] == "HOLD"

        # Ctrl-C while the 30 s run goes on: a controlled stop, back to HOLD, and the summary of what ran
        p = _run(d.cfg / "slow.yaml", d.sock)
        wait_for(lambda: d.status()["state"] == "RUNNING", 60, "the slow run RUNNING", d)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=120)
        assert "controlled stop" in err, err[-3000:]
        s = json.loads(out)
        assert s["name"] == "slow" and s["rows"] < 20 * RATE  # stopped long before its 30 s
        wait_for(lambda: d.status()["state"] == "HOLD", 60, "HOLD after the stop", d)
    finally:
        d.stop()


def test_run_without_a_daemon_says_where_experiments_go(tmp_path: Path) -> None:
    exp = ROOT / "config" / "experiments" / "fig9-sponge-5N.yaml"
    p = _run(exp, str(tmp_path / "nobody.sock"))
    out, err = p.communicate(timeout=120)
    assert p.returncode == 3 and "--sim runs it on the simulator" in err, err
