"""The `rtcontrol` command line.

The commands that run the loop, the simulator, drills or plots import their modules inside the command
function: `rtcontrol --help` and the socket clients (status, arm, ..., `run` without --sim) then load
no numpy, CAN or simulator module (docs/service.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path

from rtcontrol.cli import drill, service, tuning
from rtcontrol.cli.run_on_daemon import run_on_daemon
from rtcontrol.cli.summary import print_summary
from rtcontrol.core.errors import RtControlError
from rtcontrol.core.paths import CONFIG_DIR, init_config


def _cmd_bench(args: argparse.Namespace) -> int:
    from rtcontrol.lab import bench  # lazy: start-up cost (the loop, numpy)

    return bench.main(args.json)


def _cmd_demo(args: argparse.Namespace) -> int:
    """The paper's Fig 9 experiment on the embedded simulator, in lockstep."""
    if args.model:
        from rtcontrol.lab import model_demo  # lazy: start-up cost (numpy, plots)

        return model_demo.main(Path(args.out) / "model-demo", Path(args.config))
    return _run(Path(args.config) / "experiments" / "fig9-sponge-5N.yaml", args.out, Path(args.config), False)


def _cmd_run(args: argparse.Namespace) -> int:
    if not args.sim and not args.sim_info:
        return run_on_daemon(Path(args.experiment), args.socket, args.json, args.timeout,
                             config_dir=Path(args.config))
    return _run(Path(args.experiment), args.out, Path(args.config), args.json, args.sim_info, args.lockstep)


def _run(experiment: Path, out: str, config: Path, as_json: bool, sim_info: str | None = None,
         lockstep: bool = True) -> int:
    from rtcontrol.runs.run import run_experiment  # lazy: start-up cost (the loop, drivers, simulator, numpy)

    info = json.loads(Path(sim_info).read_text()) if sim_info else None
    result = run_experiment(experiment, out, config_dir=config, sim_info=info, lockstep=lockstep,
                            progress=None if as_json else lambda m: print(f"  {m}", file=sys.stderr))
    print_summary(result.summary, result.folder, as_json)
    return 0 if result.summary["safety"]["completed"] else 1


def _cmd_plot(args: argparse.Namespace) -> int:
    # lazy: start-up cost (numpy, matplotlib)
    from rtcontrol.control.experiment import Experiment
    from rtcontrol.core.config import load_yaml
    from rtcontrol.model.platform import Platform
    from rtcontrol.runs.plot import load_csv, plot_run

    folder = Path(args.run)
    summary = json.loads((folder / "summary.json").read_text())
    platform = Platform.from_yaml(folder / "config" / "platform.yaml")
    exp = Experiment.from_yaml(folder / "config" / "experiment.yaml")
    obj = exp.environment.get("object", {})
    # the run's own contact threshold, so the markers are summary.json's (without it: the phase column's)
    threshold = None
    controller = folder / "config" / "controller.yaml"
    if controller.is_file():
        threshold = load_yaml(controller).section("force_law").number("contact_threshold_N", ge=0)
    out = plot_run(load_csv(folder / "telemetry.csv"), folder / "plot.png", summary.get("name", folder.name),
                   float(platform.home[2]), obj.get("z_mm") if isinstance(obj, dict) else None,
                   contact_threshold=threshold)
    print(out)
    return 0


def _cmd_summarize(args: argparse.Namespace) -> int:
    # lazy: start-up cost (numpy, the run modules)
    from rtcontrol.runs.folder import INCOMPLETE
    from rtcontrol.runs.run import summarize_interrupted

    folder = Path(args.run)
    if not (folder / "telemetry.csv").is_file():
        raise RtControlError(f"summarize: {folder} is not a run folder (no telemetry.csv)")
    if (folder / "summary.json").exists() and not (folder / INCOMPLETE).exists() and not args.force:
        print(f"{folder}: already summarized (summary.json; --force rewrites it from telemetry.csv)",
              file=sys.stderr)
        return 0
    summary = summarize_interrupted(folder)
    print_summary(summary, folder, args.json)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from rtcontrol.runs import export_mcap  # lazy: start-up cost (the mcap library, the run modules)

    folder = Path(args.run)
    if not (folder / "telemetry.csv").is_file():
        raise RtControlError(f"export: {folder} is not a run folder (no telemetry.csv)")
    if not args.mcap:
        raise RtControlError("export: say the format (--mcap)")
    r = export_mcap.export(folder, args.out)
    print(f"{r.path}: {r.rows} telemetry rows, {r.frames} CAN frames, {r.events} safety events "
          f"({r.path.stat().st_size} bytes; telemetry.csv {(folder / 'telemetry.csv').stat().st_size})")
    return 0


def _cmd_qualify(args: argparse.Namespace) -> int:
    from rtcontrol.lab import qualify  # lazy: start-up cost (the loop, the simulator)

    return qualify.main(args.seconds, args.json, Path(args.config), args.busy_poll, not args.no_stall_witness)


def _cmd_check_config(args: argparse.Namespace) -> int:
    from rtcontrol.lab import check_config  # lazy: start-up cost (every config module, the drivers' configs)

    return check_config.main(Path(args.config), args.experiment)


def _cmd_init_config(args: argparse.Namespace) -> int:
    dest = Path(args.dir)
    written = init_config(dest, force=args.force)
    print(f"wrote {len(written)} files from {CONFIG_DIR} to {dest}/; use it with --config {dest}")
    return 0


def _version() -> str:
    try:
        return metadata.version("rtcontrol")
    except metadata.PackageNotFoundError:  # a checkout on sys.path that was never installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rtcontrol", description=__doc__)
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("init-config", help="copy the default config folder to DIR (then pass --config DIR)")
    p.add_argument("dir", help="folder to create or fill (platform, controller, devices, service, experiments/)")
    p.add_argument("--force", action="store_true", help="overwrite files that are already there")
    p.set_defaults(func=_cmd_init_config)

    p = sub.add_parser("bench", help="hot-path figures (medians over >= 1000 calls)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("demo", help="the paper's Fig 9 experiment (5 N on a sponge) on the embedded simulator")
    p.add_argument("--out", default="runs", help="runs folder (default runs/)")
    p.add_argument("--config", default=str(CONFIG_DIR), help="config folder")
    p.add_argument("--model", action="store_true", help="only the model demo: filter step and fuzzy surface PNGs")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("run", help="run an experiment YAML and leave a run folder")
    p.add_argument("experiment", help="experiment YAML (see config/experiments/)")
    p.add_argument("--sim", action="store_true", help="start the HIL simulator alongside (lockstep unless told)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="lockstep with the simulator: deterministic, machine-speed independent (default)")
    mode.add_argument("--wallclock", dest="lockstep", action="store_false",
                      help="real time: absolute deadlines, controller.yaml timing: (SCHED_FIFO, mlockall, ...)")
    p.add_argument("--out", default="runs", help="runs folder (default runs/)")
    p.add_argument("--config", default=str(CONFIG_DIR), help="config folder")
    p.add_argument("--json", action="store_true", help="print summary.json instead of the human summary")
    p.add_argument("--sim-info", help="run against a simulator process: the JSON `hil-sim serve --info` wrote")
    p.add_argument("--socket", default=None,
                   help="without --sim/--sim-info: the daemon's control socket (default $RTCONTROL_SOCKET, else "
                        "the --config folder's service.yaml); the daemon runs it on its devices, this waits and "
                        "prints the summary")
    p.add_argument("--timeout", type=float, default=None,
                   help="without --sim: give up waiting after this many seconds (default: duration + 60 s)")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("qualify", help="cyclictest beside the real loop in wall-clock mode: is this host fit?")
    p.add_argument("--seconds", type=float, default=10.0, help="duration of each of the three runs (default 10)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--config", default=str(CONFIG_DIR), help="config folder")
    p.add_argument("--busy-poll", action="store_true",
                   help="the simulator spins instead of sleeping on its sockets (a real-time host's model)")
    p.add_argument("--no-stall-witness", action="store_true",
                   help="no SCHED_FIFO 99 witness on each CPU (it tells a host stall from a fault of ours)")
    p.set_defaults(func=_cmd_qualify)

    p = sub.add_parser("plot", help="(re)draw plot.png of a run folder")
    p.add_argument("run", help="run folder")
    p.set_defaults(func=_cmd_plot)

    p = sub.add_parser("summarize", help="write summary.json of an interrupted run folder from its telemetry.csv")
    p.add_argument("run", help="run folder (one marked `incomplete`: its recorder was killed)")
    p.add_argument("--force", action="store_true", help="rewrite summary.json even if the run was summarized")
    p.add_argument("--json", action="store_true", help="print summary.json instead of the human summary")
    p.set_defaults(func=_cmd_summarize)

    p = sub.add_parser("export", help="write a run folder's run.mcap (Foxglove, PlotJuggler) from its files")
    p.add_argument("run", help="run folder")
    p.add_argument("--mcap", action="store_true", help="MCAP with JSON-schema channels (docs/run-folder.md)")
    p.add_argument("--out", default=None, help="output file (default RUN/run.mcap)")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("check-config", help="validate every configuration file the daemon reads")
    p.add_argument("--config", default=str(CONFIG_DIR), help="config folder")
    p.add_argument("experiment", nargs="*", help="experiment YAML files to check as well")
    p.set_defaults(func=_cmd_check_config)
    # Command families with their own modules: the service (daemon, status, arm, start, ...), gain
    # tuning (tune, sweep) and the drills. Each registers its sub-commands.
    for family in (service, tuning, drill):
        family.add_subcommands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The console script: parse, run the command; a configuration or usage error exits 2."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except RtControlError as exc:
        print(f"rtcontrol: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
