"""A simulator process started by rtcontrol stops when its parent dies, even of SIGKILL.

It runs in a session of its own (the terminal's Ctrl-C is the parent's), often SCHED_FIFO: left behind
by a killed qualify it held a CPU at 94 % and disturbed every later run on the host.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

PARENT = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from hil_sim.spawn import SimulatorChild, local_config
    from rtcontrol.core.paths import CONFIG_DIR
    cfg = local_config(CONFIG_DIR, Path(sys.argv[1]) / "config", "pw%d" % __import__("os").getpid())
    sim = SimulatorChild(cfg, None, lockstep=True)
    sim.start()
    print(sim.proc.pid, flush=True)
    time.sleep(120)
""")


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")  # exited; reaped by whoever adopted it (or not, in a container)


@pytest.mark.timeout(120)
def test_the_simulator_stops_when_its_parent_is_killed(tmp_path: Path) -> None:
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE,
                              text=True)
    try:
        line = parent.stdout.readline() if parent.stdout else ""
        assert line.strip().isdigit(), f"the parent did not start a simulator: {line!r}"
        sim_pid = int(line)
        time.sleep(1.0)
        assert not _gone(sim_pid), "the simulator stopped while its parent lives"
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 30.0  # two checks a second; generous for a loaded host
        while not _gone(sim_pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        alive = not _gone(sim_pid)
        if alive:
            os.kill(sim_pid, signal.SIGKILL)
        assert not alive, "the simulator outlived its SIGKILLed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
