"""Start `hil-sim serve` as a child process and hand back the addresses it serves.

    with SimulatorChild(config_dir, experiment, lockstep=True) as sim:
        run_experiment(experiment, out, config_dir=config_dir, sim_info=sim.info)

For two-process runs and the tests and drills that need them: the simulator writes its addresses
(CAN channels with their options, F/T UDP/HTTP, pty paths) to an info file once everything is
listening; the context waits for that file (or the child's death, with its stderr in the error).
`local_config()` makes a copy of a config folder whose CAN buses are `localcan` channels
(drivers.canbus_local): two processes on a host without SocketCAN (no AF_CAN) still talk CAN.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rtcontrol.core import overlay
from rtcontrol.core.errors import RtControlError


class SimulatorChild:
    """`hil-sim serve` in a child process (lockstep or wall clock)."""

    def __init__(self, config_dir: Path, experiment: Path | None = None, *, lockstep: bool = True,
                 start_timeout_s: float = 300.0, settle_s: float = 0.3, busy_poll: bool = False,
                 fifo_priority: int = 0, extra_args: tuple[str, ...] = ()) -> None:
        """`fifo_priority` > 0: the child runs SCHED_FIFO at that priority when permitted (`self.fifo` says if),
        above a controller that polls for its answers, as the drives' own hardware would (wall clock)."""
        self.config_dir = Path(config_dir)
        self.experiment = experiment
        self.lockstep = lockstep
        self.start_timeout_s = start_timeout_s
        self.settle_s = settle_s
        self.busy_poll = busy_poll
        self.fifo_priority = fifo_priority
        self.fifo = False
        self.extra_args = tuple(extra_args)  # more `hil-sim serve` options (--stats FILE, --no-wire-time)
        self.proc: subprocess.Popen | None = None
        self.info: dict = {}
        self._dir = tempfile.TemporaryDirectory(prefix="hil-sim-")

    def start(self) -> dict:
        info = Path(self._dir.name) / "sim.json"
        err = open(Path(self._dir.name) / "stderr.txt", "w+")  # noqa: SIM115 - read back on failure
        args = [sys.executable, "-m", "hil_sim.cli", "serve", "--config", str(self.config_dir), "--info", str(info)]
        if self.lockstep:
            args.append("--lockstep")
        if self.busy_poll:
            args.append("--busy-poll")
        if self.experiment is not None:
            args += ["--experiment", str(self.experiment)]
        args += ["--parent-pid", str(os.getpid()), *self.extra_args]
        self.fifo = fifo_permitted(self.fifo_priority)
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True,
                                     preexec_fn=fifo_preexec(self.fifo_priority) if self.fifo else None)
        self._err = err
        deadline = time.monotonic() + self.start_timeout_s
        while not info.exists():
            if self.proc.poll() is not None:
                err.seek(0)
                raise RtControlError(f"hil-sim serve exited with {self.proc.returncode}: {err.read()[-2000:]}")
            if time.monotonic() > deadline:
                self.stop()
                raise RtControlError(f"hil-sim serve did not start within {self.start_timeout_s:g} s")
            time.sleep(0.05)
        while True:  # written in one go, but read it whole
            try:
                self.info = json.loads(info.read_text())
                break
            except json.JSONDecodeError:
                time.sleep(0.05)
        time.sleep(self.settle_s)  # the serving loop is entered right after the file is written
        return self.info

    def stop(self, timeout_s: float = 30.0) -> int | None:
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self._err.close()
        self._dir.cleanup()
        return proc.returncode

    def __enter__(self) -> SimulatorChild:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def fifo_permitted(priority: int) -> bool:
    """Whether this process may start a child at SCHED_FIFO `priority` (probed here: a failing preexec_fn
    would fail the child's start)."""
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        return False
    return True


def fifo_preexec(priority: int):  # noqa: ANN202 - a preexec_fn
    def preexec() -> None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))

    return preexec


VCAN_CHANNELS = ("vcan0", "vcan1", "vcan2")  # the `can:` buses of config/devices.yaml
VCAN = re.compile(r"vcan\d+")  # a channel local_config moves to localcan


def vcan_missing(channels: tuple[str, ...] | list[str] = VCAN_CHANNELS) -> str | None:
    """None if SocketCAN works here and every channel exists, else why not (with what to do)."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        return f"no SocketCAN (AF_CAN) in this kernel: {exc}; run `python tests/vcan/vm.py`"
    missing = [c for c in channels if not Path(f"/sys/class/net/{c}").exists()]
    if missing:
        return f"no {', '.join(missing)} (ip link add dev vcan0 type vcan); run `python tests/vcan/vm.py`"
    return None


def local_config(base: Path, folder: Path, tag: str | None = None) -> Path:
    """Copy config folder `base` into `folder` with every SocketCAN bus moved to `localcan`.

    drivers.canbus_local carries CAN frames between processes on a host without AF_CAN. The
    channels are named `<vcanN>-<tag>` (default: this pid), so concurrent runs do not meet.
    Returns the new config folder.
    """
    out = Path(folder)
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(base, out)
    devices = out / "devices.yaml"
    tag = tag or str(os.getpid())
    data = overlay.load(devices)
    buses = data.get("can", {}).get("buses", {})
    moved = 0
    for name, bus in buses.items():
        if isinstance(bus, dict) and bus.get("interface") == "socketcan" and VCAN.fullmatch(str(bus.get("channel"))):
            buses[name] = {**bus, "interface": "localcan", "channel": f"{bus['channel']}-{tag}"}
            moved += 1
    if moved == 0:
        raise RtControlError(f"{devices}: no `{{interface: socketcan, channel: vcanN}}` bus to move to localcan")
    overlay.dump(data, devices, header=f"{base / 'devices.yaml'} with its SocketCAN buses on localcan (local_config)")
    return out
