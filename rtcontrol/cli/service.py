"""The service's subcommands: `daemon`, and the socket clients `status arm start stop estop reset disarm`.

Human output by default, `--json` prints the daemon's reply as one JSON object. Exit codes are
rtcontrol.service.client's: 0 ok, 1 refused/failed, 2 usage/config error, 3 daemon not reachable.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.service import client
from rtcontrol.service.config import DEFAULT_SOCKET, ServiceConfig


def socket_path(explicit: str | None, config_dir: Path) -> str:
    """The control socket a client talks to: --socket, else $RTCONTROL_SOCKET, else config_dir's service.yaml.

    config_dir is the folder the daemon was started with (`--config`, the unit's /etc/rtcontrol), so a
    client given the same folder looks at the socket that daemon serves.
    """
    return explicit or os.environ.get("RTCONTROL_SOCKET") or _configured_socket(config_dir)


def _configured_socket(config_dir: Path) -> str:
    try:
        return ServiceConfig.load(config_dir).socket
    except Exception:  # noqa: BLE001 - a broken service.yaml must not break `rtcontrol status`
        return DEFAULT_SOCKET


def _cmd_daemon(args: argparse.Namespace) -> int:
    # Imported when the daemon runs, not when it is registered: the drivers, canopen and numpy it
    # brings would otherwise load for every socket client (`rtcontrol status` stays lean).
    from rtcontrol.service import daemon

    return daemon.main(args.config, sim=args.sim, environment=args.sim_environment, socket_path=args.socket,
                       runs_dir=args.runs, sim_info=args.sim_info, live_address=args.live)


def _client(args: argparse.Namespace) -> int:
    if args.command == "status" and args.watch:
        return watch(socket_path(args.socket, Path(args.config)), args.rate, args.timeout)
    req: dict[str, Any] = {"cmd": args.command}
    if args.command == "start":
        path = Path(args.experiment)
        if not path.is_file():
            print(f"rtcontrol start: {path}: no such file", file=sys.stderr)
            return client.EXIT_USAGE
        req["experiment"] = str(path.resolve())
    sock = socket_path(args.socket, Path(args.config))
    try:
        reply = client.request(sock, req, timeout_s=args.timeout)
    except client.Unreachable as exc:
        if args.json:
            print(json.dumps({"ok": False, "code": "unreachable", "error": str(exc)}))
        else:
            print(f"rtcontrol {args.command}: {exc}", file=sys.stderr)
        return client.EXIT_UNREACHABLE
    if args.json:
        print(json.dumps(reply, sort_keys=True))
    elif args.command == "status":
        print(format_status(reply))
    elif reply.get("ok"):
        extra = "".join(f", {k} {reply[k]}" for k in ("run", "warning", "note") if reply.get(k))
        print(f"{args.command}: ok, state {reply.get('state')}{extra}")
    else:
        print(f"rtcontrol {args.command}: {reply.get('error')} [{reply.get('code')}]", file=sys.stderr)
    return client.exit_code(reply)


def _num(v: object, fmt: str = ".1f") -> str:
    return "n/a" if not isinstance(v, int | float) or (isinstance(v, float) and not math.isfinite(v)) else \
        format(v, fmt)


def format_status(r: dict[str, Any]) -> str:
    if not r.get("ok"):
        return f"error: {r.get('error')}"
    exp, t, d = r["experiment"], r["timing"], r["devices"]
    lines = [f"state      {r['state']}{'' if r['ready'] else ' (devices coming up)'}"
             f"{' (shutting down)' if r['exiting'] else ''}",
             f"loop       cycle {r['cycle']} at {r['rate_hz']:.0f} Hz, pid {r['pid']}{' [sim]' if r['sim'] else ''}"]
    if exp["running"]:
        lines.append(f"experiment {exp['name']} t = {_num(exp['run_time_s'], '.2f')} s -> {exp['run']}")
    else:
        lines.append(f"experiment none running ({exp['finished_runs']} finished"
                     f"{', last ' + exp['run'] if exp['run'] else ''})")
    if r["fault"]:
        f = r["fault"]
        lines.append(f"fault      {f['kind']} at cycle {f['cycle']}: {_num(f['value'], '.6g')} vs "
                     f"{_num(f['limit'], '.6g')}")
    if r["faults"]:
        lines.append("last faults " + ", ".join(f"{e['kind']}@{e['cycle']}" for e in r["faults"]))
    lines.append(f"timing     wake-up {_num(t['wakeup_latency_us'])} us (max {_num(t['wakeup_max_us'])}), compute "
                 f"{_num(t['compute_us'])} us (max {_num(t['compute_max_us'])}), missed {t['missed_total']}")
    lines.append(f"devices    drives missing {d['drive_missing']}, F/T age {d['ft_age_periods']} periods, e-stop "
                 f"{'OPEN' if d['estop_pressed'] else 'closed'} (reason {d['estop_reason']})")
    lines.append(f"pose       z {r['pose'][2] * 1000:.3f} mm, force {r['force_N']:.3f} N")
    if "you" in r:
        may = "may" if r["you"]["may_command"] else "may not"
        lines.append(f"you        uid {r['you']['uid']}, {may} command motion")
    return "\n".join(lines)


# --- `rtcontrol status --watch`: a terminal view redrawn in place (plain ANSI: no curses needed) ----------
_HOME, _CLEAR_EOL, _CLEAR_BELOW, _HIDE, _SHOW = "\x1b[H", "\x1b[K", "\x1b[J", "\x1b[?25l", "\x1b[?25h"
WATCH_MAX_HZ = 50.0


def watch(sock: str, rate_hz: float = 10.0, timeout_s: float = client.DEFAULT_TIMEOUT_S) -> int:
    """Poll `status` at rate_hz and redraw until Ctrl-C (exit 0). Exit 3 if the daemon is not reachable at
    the start; later it shows "not reachable" and keeps polling (a restarting daemon comes back in view)."""
    period = 1.0 / min(max(rate_hz, 0.5), WATCH_MAX_HZ)
    poll_timeout = min(timeout_s, 2.0)  # a frame never waits long for a stuck daemon
    try:
        reply = client.request(sock, {"cmd": "status"}, timeout_s=timeout_s)
    except client.Unreachable as exc:
        print(f"rtcontrol status: {exc}", file=sys.stderr)
        return client.EXIT_UNREACHABLE
    out = sys.stdout
    tty = out.isatty()
    next_t = time.monotonic()
    try:
        if tty:
            out.write(_HIDE + "\x1b[2J")
        while True:
            frame = format_watch(reply, sock, 1.0 / period)
            if tty:  # home, rewrite each line clearing its tail, clear what an older, longer frame left below
                out.write(_HOME + frame.replace("\n", _CLEAR_EOL + "\n") + _CLEAR_EOL + "\n" + _CLEAR_BELOW)
            else:  # a pipe or a file: one frame after the other
                out.write(frame + "\n\n")
            out.flush()
            next_t += period
            now = time.monotonic()
            if next_t > now:
                time.sleep(next_t - now)
            else:
                next_t = now  # fell behind (a slow reply): no burst to catch up
            try:
                reply = client.request(sock, {"cmd": "status"}, timeout_s=poll_timeout)
            except client.Unreachable as exc:
                reply = {"ok": False, "error": str(exc)}
    except KeyboardInterrupt:
        pass
    except BrokenPipeError:  # `| head`: the reader is gone
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nothing left to flush at exit
        return client.EXIT_OK
    finally:
        if tty:
            with contextlib.suppress(OSError):
                out.write(_SHOW)
                out.flush()
    return client.EXIT_OK


def _row(label: str, values: object, scale: tuple[float, ...], fmt: str = "9.3f") -> str:
    if not isinstance(values, list) or len(values) != len(scale):
        return f"{label:<11}n/a"
    return f"{label:<11}" + " ".join(_num(v * k if isinstance(v, int | float) else v, fmt) for v, k in
                                     zip(values, scale, strict=True))


_MM_DEG = (1000.0, 1000.0, 1000.0, 180.0 / math.pi, 180.0 / math.pi, 180.0 / math.pi)


def format_watch(r: dict[str, Any], sock: str, rate_hz: float) -> str:
    """One frame of `status --watch`: state, pose and reference (mm, deg), force, legs, timing, fault."""
    head = f"rtcontrol status --watch  {sock}  {rate_hz:.0f} Hz  {time.strftime('%H:%M:%S')}  (Ctrl-C quits)"
    if not r.get("ok"):
        return f"{head}\n\nstate      daemon not reachable: {r.get('error')}"
    exp, t, d = r["experiment"], r["timing"], r["devices"]
    state = r["state"] + ("" if r["ready"] else " (devices coming up)") + (" (shutting down)" if r["exiting"] else "")
    lines = [head, "",
             f"state      {state}",
             f"loop       cycle {r['cycle']}, t {_num(r['t_s'], '.2f')} s at {r['rate_hz']:.0f} Hz"
             f"{' [sim]' if r['sim'] else ''}"]
    if exp["running"]:
        lines.append(f"experiment {exp['name']}  t = {_num(exp['run_time_s'], '.2f')} s  -> {exp['run']}")
    else:
        lines.append(f"experiment none running ({exp['finished_runs']} finished)")
    pose, ref = r.get("pose"), r.get("reference")
    err = [a - b for a, b in zip(ref, pose, strict=True)] if isinstance(pose, list) and isinstance(ref, list) \
        and len(pose) == len(ref) else None
    lines += [f"{'':<11}" + " ".join(f"{h:>9}" for h in ("x mm", "y mm", "z mm", "roll deg", "pitch deg", "yaw deg")),
              _row("pose", pose, _MM_DEG), _row("reference", ref, _MM_DEG), _row("ref - pose", err, _MM_DEG),
              _row("legs mm", r.get("legs_m"), (1000.0,) * 6)]
    w = r.get("wrench")
    wrench = ("  wrench " + " ".join(_num(v, ".2f") for v in w) + " (N, N m)") if isinstance(w, list) else ""
    lines.append(f"force      {_num(r['force_N'], '.3f')} N (reference {_num(r.get('force_ref_N'), '.3f')} N)"
                 f"{wrench}")
    lines.append(f"timing     wake-up {_num(t['wakeup_latency_us'])} us (max {_num(t['wakeup_max_us'])}), compute "
                 f"{_num(t['compute_us'])} us (max {_num(t['compute_max_us'])}), missed {t['missed_total']}, "
                 f"overruns in a row {t['overruns_in_a_row']}")
    f = r["fault"]
    lines.append("fault      none" if not f else f"fault      {f['kind']} at cycle {f['cycle']}: "
                 f"{_num(f['value'], '.6g')} vs {_num(f['limit'], '.6g')}")
    if r["faults"]:
        lines.append(f"faults     {r['faults_total']} in all, last: " +
                     ", ".join(f"{e['kind']}@{e['cycle']}" for e in r["faults"][-4:]))
    lines.append(f"devices    drives missing {d['drive_missing']}, F/T age {d['ft_age_periods']} periods, e-stop "
                 f"{'OPEN' if d['estop_pressed'] else 'closed'} (reason {d['estop_reason']})")
    return "\n".join(lines)


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("daemon", help="the control daemon (systemd service): control socket, sd_notify")
    p.add_argument("--config", default=str(CONFIG_DIR), help="config folder (platform, controller, devices, service)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--sim", action="store_true", help="run against the embedded HIL simulator")
    where.add_argument("--sim-info", default=None, metavar="FILE",
                       help="run against a simulator process as against the platform: devices.yaml re-addressed "
                            "to the addresses `hil-sim serve --info FILE` wrote")
    p.add_argument("--sim-environment", default=None, metavar="EXPERIMENT.yaml",
                   help="experiment whose environment (objects) the simulator builds "
                        "(default config/experiments/fig9-sponge-5N.yaml; with --sim-info the simulator process "
                        "builds its own)")
    p.add_argument("--socket", default=None, help="control socket path (default: service.yaml's)")
    p.add_argument("--runs", default=None, help="runs folder (default: service.yaml's runs_dir)")
    p.add_argument("--live", default=None, metavar="HOST:PORT",
                   help="serve a live view to Foxglove (WebSocket, read-only) from the service process: pose, "
                        "legs, wrench, references, state, faults at 100 Hz. HOST defaults to 127.0.0.1 (`--live "
                        "8765`); another interface only when named. Needs `pip install rtcontrol[live]`")
    p.set_defaults(func=_cmd_daemon)

    helps = {
        "status": "state, experiment, faults, timing, device health",
        "arm": "enable the drives and hold the measured pose (from DISABLED)",
        "start": "start an experiment (from HOLD)",
        "stop": "controlled stop of the running experiment (back to HOLD)",
        "estop": "software e-stop: quick stop, latched (same path as the board's); never refused",
        "reset": "clear a latched fault/e-stop once its cause is gone (to DISABLED; never moves)",
        "disarm": "disable the drives (from HOLD)",
    }
    for name, text in helps.items():
        p = sub.add_parser(name, help=text, description=text + ". Exit codes: 0 ok, 1 refused/failed, "
                           "2 usage/config error, 3 daemon not reachable.")
        if name == "start":
            p.add_argument("experiment", help="experiment YAML")
        if name == "status":
            p.add_argument("--watch", action="store_true",
                           help="a live terminal view (state, pose, force, reference, timing, fault), redrawn "
                                "until Ctrl-C")
            p.add_argument("--rate", type=float, default=10.0, metavar="HZ",
                           help=f"--watch: redraws per second (default 10, at most {WATCH_MAX_HZ:.0f})")
        p.add_argument("--socket", default=None,
                       help="control socket (default $RTCONTROL_SOCKET, else the --config folder's service.yaml)")
        p.add_argument("--config", default=str(CONFIG_DIR),
                       help="the daemon's config folder, for its service.yaml socket (as the unit's --config)")
        p.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
        p.add_argument("--timeout", type=float, default=client.DEFAULT_TIMEOUT_S, help="seconds to wait for a reply")
        p.set_defaults(func=_client)
