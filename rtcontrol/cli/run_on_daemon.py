"""`rtcontrol run EXPERIMENT.yaml` without --sim: the experiment on the daemon's devices (the platform).

The daemon (`rtcontrol daemon`, the systemd service) owns the hardware, so this is a client of its
control socket: it asks for `start` (the platform must be armed: HOLD), waits until the run has
ended (the service writes the run folder's summary.json then: HOLD, FAULT, ESTOP, or the real-time
process gone) and prints the summary as `rtcontrol run --sim` does. Ctrl-C asks the daemon for a
controlled `stop` (back to HOLD) and still prints what the run folder then holds.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from pathlib import Path

import yaml

from rtcontrol.cli.service import socket_path as resolve_socket
from rtcontrol.cli.summary import print_summary
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.service import client

WAIT_MARGIN_S = 60.0  # beyond the experiment's duration: arming the stop, the tail, the summary and plot
INTERRUPT_WAIT_S = 60.0  # after Ctrl-C: the controlled stop and the summary (a loaded host took > 15 s;
# a second Ctrl-C leaves at once)


def _duration_s(path: Path) -> float | None:
    with contextlib.suppress(OSError, yaml.YAMLError, TypeError, ValueError, AttributeError):
        return float(yaml.safe_load(path.read_text())["duration_s"])
    return None  # the daemon validates the experiment and says what is wrong


def _read_summary(path: Path, tries: int = 50) -> dict | None:
    for _ in range(tries):  # the service writes it in one go, but not atomically: retry a partial read
        with contextlib.suppress(OSError, json.JSONDecodeError):
            return json.loads(path.read_text())
        time.sleep(0.1)
    return None


def _wait_for(path: Path, until: float, poll_s: float) -> bool:
    while not path.exists():
        if time.monotonic() > until:
            return False
        time.sleep(poll_s)
    return True


def run_on_daemon(experiment: Path, socket_path: str | None, as_json: bool, timeout_s: float | None = None,
                  *, poll_s: float = 0.2, config_dir: Path = CONFIG_DIR) -> int:
    """Start `experiment` on the daemon, wait for its summary, print it; exit codes as `rtcontrol start`.

    The socket: `socket_path`, else $RTCONTROL_SOCKET, else config_dir's service.yaml (the daemon's --config).
    """
    if not experiment.is_file():
        print(f"rtcontrol run: {experiment}: no such file", file=sys.stderr)
        return client.EXIT_USAGE
    sock = resolve_socket(socket_path, config_dir)
    wait_s = timeout_s if timeout_s is not None else (_duration_s(experiment) or 600.0) + WAIT_MARGIN_S
    folder: Path | None = None
    try:  # Ctrl-C from the moment the start may have reached the daemon: a controlled stop
        try:
            reply = client.request(sock, {"cmd": "start", "experiment": str(experiment.resolve())})
        except client.Unreachable as exc:
            print(f"rtcontrol run: {exc}; without --sim an experiment runs on the daemon's devices "
                  "(`rtcontrol daemon`); --sim runs it on the simulator", file=sys.stderr)
            return client.EXIT_UNREACHABLE
        if not reply.get("ok"):
            print(f"rtcontrol run: the daemon refused: {reply.get('error')} [{reply.get('code')}]", file=sys.stderr)
            return client.exit_code(reply)
        folder = Path(reply["run"])
        if not as_json:
            print(f"  running {experiment.name} on the daemon: {folder}", file=sys.stderr)
        done = _wait_for(folder / "summary.json", time.monotonic() + wait_s, poll_s)
    except KeyboardInterrupt:
        with contextlib.suppress(client.Unreachable):
            stop = client.request(sock, {"cmd": "stop"})
            print(f"  interrupted: asked the daemon for a controlled stop ({stop.get('state', stop.get('error'))})",
                  file=sys.stderr)
        if folder is None:
            return client.EXIT_REFUSED
        wait_s = INTERRUPT_WAIT_S
        try:
            done = _wait_for(folder / "summary.json", time.monotonic() + wait_s, poll_s)
        except KeyboardInterrupt:  # a second Ctrl-C: do not wait for the summary (the stop is asked)
            print(f"  not waiting for the summary: it will be in {folder}", file=sys.stderr)
            return client.EXIT_REFUSED
    summary_file = folder / "summary.json"
    if not done:
        print(f"rtcontrol run: no summary in {folder} after {wait_s:g} s (the run goes on; "
              "`rtcontrol status` shows it)", file=sys.stderr)
        return client.EXIT_REFUSED
    summary = _read_summary(summary_file)
    if summary is None:
        print(f"rtcontrol run: {summary_file} is not readable JSON", file=sys.stderr)
        return client.EXIT_REFUSED
    print_summary(summary, folder, as_json)
    return 0 if summary.get("safety", {}).get("completed") else 1
