"""`rtcontrol drill estop [--sim] [--json] [--wallclock] [--rate-hz HZ] [--can IF] [--only NAME] [--out DIR]`.

Runs the safety drills of rtcontrol.lab.drills against the embedded simulator and prints a table (or
one JSON object); exit 0 when every drill passed, 1 when any failed, 2 on a usage/config error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rtcontrol.core.paths import CONFIG_DIR


def _cmd_estop(args: argparse.Namespace) -> int:
    # here, not at the top: every `rtcontrol` command imports this module, and the drills pull in the
    # simulator, the drivers and numpy
    from rtcontrol.lab.drills import report, suite

    if not args.sim:
        print("rtcontrol drill estop: the drills inject their faults through the simulator; use --sim. "
              "On the platform itself, follow the manual checklist in docs/drills.md.", file=sys.stderr)
        return 2
    rate = args.rate_hz
    if args.wallclock and rate is None:
        rate = suite.WALLCLOCK_RATE_HZ
    # wall clock runs as the service does: controller.yaml's timing applied (best effort) unless --no-realtime
    realtime = args.wallclock if args.realtime is None else args.realtime
    progress = None if args.json else (lambda m: print(f"  {m}", file=sys.stderr))
    sigkill_rate = args.sigkill_rate_hz or rate or suite.WALLCLOCK_RATE_HZ
    try:
        result = suite.run_drills(lockstep=not args.wallclock, rate_hz=rate, only=args.only or None,
                                  out=Path(args.out) if args.out else None, config_dir=Path(args.config),
                                  progress=progress, realtime=realtime, process_rate_hz=sigkill_rate,
                                  can_interface=args.can)
    except ValueError as exc:
        print(f"rtcontrol drill estop: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result.as_dict(), sort_keys=True, default=str))
    else:
        print(report.format_table(result))
    return 0 if result.passed else 1


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("drill", help="safety drills against the simulator (e-stop, faults, daemon kill)")
    drills = p.add_subparsers(dest="drill", required=True)
    e = drills.add_parser(
        "estop", help="e-stop and fault drills with measured reaction times",
        description="Each drill injects one fault (e-stop in free motion / contact / force hold, board heartbeat "
                    "lost, F/T stream lost, one drive's TPDOs lost, drive fault, overrun burst, daemon SIGKILL) "
                    "and checks its final state, reaction bounds, that reset did not move the platform and "
                    "that the run's telemetry is complete. Exit 0: all passed; 1: a drill failed; 2: usage.")
    e.add_argument("--sim", action="store_true", help="against the embedded HIL simulator (required)")
    e.add_argument("--json", action="store_true", help="one JSON object on stdout")
    e.add_argument("--wallclock", action="store_true",
                   help="real time on absolute deadlines instead of lockstep (default rate: see --rate-hz)")
    e.add_argument("--rate-hz", type=float, default=None,
                   help="control rate for the drills (a temporary copy of the config; wall clock default 1000)")
    e.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=None,
                   help="wall clock: apply controller.yaml's timing section (SCHED_FIFO, CPU pin, mlockall, ...) "
                        "as the service does, where permitted (default with --wallclock; --no-realtime: not)")
    e.add_argument("--can", choices=("auto", "socketcan", "udp_multicast"), default="auto",
                   help="daemon_sigkill's cross-process CAN (auto: vcan0..2 if present, else udp_multicast)")
    e.add_argument("--sigkill-rate-hz", type=float, default=None,
                   help="daemon_sigkill: the daemon's control rate (wall clock, two processes; default: the "
                        "wall-clock drills' rate, 1000)")
    e.add_argument("--only", action="append", metavar="NAME", help="run only this drill (repeatable)")
    e.add_argument("--out", default=None, help="keep each drill's run folder here (default: a temporary folder)")
    e.add_argument("--config", default=str(CONFIG_DIR), help="config folder")
    e.set_defaults(func=_cmd_estop)
