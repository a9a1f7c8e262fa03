"""`hil-sim`: the simulator process. Subcommands: `netft` (the F/T sensor emulator alone).

Structured as one argparse subparser per device/mode so the full simulator can be added as another
subcommand without touching the existing ones.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence

from hil_sim.netft_emulator import NetFTEmulator
from rtcontrol.core.paths import CONFIG_DIR


def _wrench(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be 6 comma-separated numbers (got {text!r})") from None
    if len(values) != 6:
        raise argparse.ArgumentTypeError(f"must be 6 comma-separated numbers (got {text!r})")
    return values


def _add_netft(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("netft", help="run the ATI Net F/T emulator alone (RDT over UDP + netftapi2.xml over HTTP)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=49152, help="RDT UDP port (default 49152; 0 = any free port)")
    p.add_argument("--http-port", type=int, default=8080, help="HTTP port for netftapi2.xml (default 8080; 0 = any)")
    p.add_argument("--cpf", type=float, default=1_000_000.0, help="counts per N (default 1e6)")
    p.add_argument("--cpt", type=float, default=1_000_000.0, help="counts per N m (default 1e6)")
    p.add_argument("--rate", type=float, default=1000.0, help="RDT output rate in Hz (default 1000)")
    p.add_argument("--wrench", type=_wrench, default=(0.0,) * 6, help="constant Fx,Fy,Fz,Tx,Ty,Tz in N, N m")
    p.add_argument("--noise-n", type=float, default=0.0, help="force noise standard deviation (N)")
    p.add_argument("--noise-nm", type=float, default=0.0, help="torque noise standard deviation (N m)")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.set_defaults(run=_run_netft)


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="the whole simulator as a process: plant, CAN drives, Net F/T, e-stop, haptic")
    p.add_argument("--config", default=str(CONFIG_DIR),
                   help="config folder (platform, controller, devices; default the checkout's config/, installed: "
                        "the packaged defaults)")
    p.add_argument("--experiment", help="experiment YAML whose environment (objects, stylus) to simulate")
    p.add_argument("--lockstep", action="store_true", help="advance one control period per SYNC (default: wall clock)")
    p.add_argument("--info", help="write the addresses (F/T port, pty paths, CAN channels) as JSON here")
    p.add_argument("--max-seconds", type=float, default=None, help="stop after this much wall time")
    p.add_argument("--busy-poll", action="store_true",
                   help="spin instead of sleeping between frames (give it a CPU: SYNCs answered without a wake-up)")
    p.add_argument("--no-wire-time", action="store_true",
                   help="wall clock: send TPDOs at once instead of after their bit time on the configured bitrate")
    p.add_argument("--exact-stuffing", action="store_true",
                   help="wire time from each frame's real stuff bits (default: the worst case, as check-config)")
    p.add_argument("--stats", help="on exit write where each SYNC's round trip went in the simulator (JSON) here")
    p.add_argument("--fifo", type=int, default=0, metavar="PRIORITY",
                   help="wall clock: run SCHED_FIFO at this priority when permitted (qualify: one below the loop)")
    p.add_argument("--cpus", type=_cpus, default=None, metavar="LIST",
                   help="wall clock: every thread on these CPUs, e.g. 0 or 0-1 (default: as started)")
    p.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                   help="stop when process PID is no longer this one's parent (how rtcontrol starts it: a "
                        "killed qualify or run does not leave a SCHED_FIFO simulator behind)")
    p.set_defaults(run=_run_serve)


def _cpus(text: str) -> set[int]:
    from hil_sim.rt_host import parse_cpus

    try:
        return parse_cpus(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _run_serve(args: argparse.Namespace) -> int:
    from hil_sim import serve  # the whole simulator (plant, numpy, every emulator): not for `hil-sim netft`

    return serve.main(args)


def _wait_for_signal() -> None:
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    while not stop.wait(0.5):
        pass


def _run_netft(args: argparse.Namespace) -> int:
    wrench = args.wrench
    try:
        emu = NetFTEmulator(
            lambda: wrench,
            host=args.host,
            port=args.port,
            http_port=args.http_port,
            counts_per_force=args.cpf,
            counts_per_torque=args.cpt,
            rate_hz=args.rate,
            noise_N=args.noise_n,
            noise_Nm=args.noise_nm,
            seed=args.seed,
        )
    except (OSError, ValueError) as exc:
        print(f"hil-sim netft: cannot start: {exc}", file=sys.stderr)
        return 2
    with emu:
        emu.start()
        host, port = emu.address
        print(f"netft: RDT udp://{host}:{port}  calibration {emu.http_url}  rate {args.rate:g} Hz", flush=True)
        _wait_for_signal()
        print(f"netft: stopped after {emu.records_sent} records", flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil-sim", description="Hardware-in-the-loop simulator for rtcontrol")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_netft(sub)
    _add_serve(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
