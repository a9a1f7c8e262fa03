"""The drill's child processes (`hil-sim serve`, the daemon, the bare controller), and waiting on them."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

from rtcontrol.core.paths import ROOT
from rtcontrol.runs.sim.process import fifo_permitted, fifo_preexec


class ChildProcess:
    """A child process with its output in a log file, SCHED_FIFO at `fifo_priority` when permitted."""

    def __init__(self, name: str, cmd: list[str], log: Path, fifo_priority: int = 0) -> None:
        self.name = name
        self.log_path = log
        self._log = log.open("w")
        self.fifo = fifo_permitted(fifo_priority)
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                     preexec_fn=fifo_preexec(fifo_priority) if self.fifo else None)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, n: int = 2000) -> str:
        with contextlib.suppress(OSError):
            self._log.flush()
            return self.log_path.read_text()[-n:]
        return ""

    def stop(self, timeout_s: float = 30.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()
        return self.proc.returncode


def wait_for(what: str, cond: Callable[[], bool], timeout_s: float, procs: list[ChildProcess],
             poll_s: float = 0.05) -> None:
    """Until cond(); a DrillSetupError when a child exits first or after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        for p in procs:
            if not p.alive():
                raise DrillSetupError(f"{p.name} exited ({p.proc.returncode}) while waiting for {what}:\n{p.tail()}")
        if time.monotonic() > deadline:
            tails = "".join(f"\n--- {p.name}:\n{p.tail(800)}" for p in procs)
            raise DrillSetupError(f"no {what} within {timeout_s:g} s{tails}")
        time.sleep(poll_s)


class DrillSetupError(RuntimeError):
    """The drill could not bring the two processes to the kill (the fault was never injected)."""
