"""The `rtcontrol` command line."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path

from rtcontrol.core.errors import RtControlError
from rtcontrol.core.paths import CONFIG_DIR


def _cmd_bench(args: argparse.Namespace) -> int:
    from rtcontrol.lab import bench

    return bench.main(args.json)


def _cmd_demo(args: argparse.Namespace) -> int:
    """The paper's Fig 9 experiment on the embedded simulator, in lockstep."""
    if args.model:
        from rtcontrol.lab import model_demo

        return model_demo.main(Path(args.out) / "model-demo", Path(args.config))
    return _run(Path(args.config) / "experiments" / "fig9-sponge-5N.yaml", args.out, Path(args.config), False)


def _cmd_run(args: argparse.Namespace) -> int:
    if not args.sim and not args.sim_info:
        from rtcontrol.cli.run_on_daemon import run_on_daemon

        return run_on_daemon(Path(args.experiment), args.socket, args.json, args.timeout)
    return _run(Path(args.experiment), args.out, Path(args.config), args.json, args.sim_info, args.lockstep)


def _run(experiment: Path, out: str, config: Path, as_json: bool, sim_info: str | None = None,
         lockstep: bool = True) -> int:
    import json

    from rtcontrol.runs.run import run_experiment

    info = json.loads(Path(sim_info).read_text()) if sim_info else None
    result = run_experiment(experiment, out, config_dir=config, sim_info=info, lockstep=lockstep,
                            progress=None if as_json else lambda m: print(f"  {m}", file=sys.stderr))
    print_summary(result.summary, result.folder, as_json)
    return 0 if result.summary["safety"]["completed"] else 1


def print_summary(s: dict, folder: Path, as_json: bool) -> None:
    """A run's summary.json, as JSON or the few lines an operator reads."""
    import json

    if as_json:
        print(json.dumps(s, sort_keys=True, default=str))
    else:
        f, c, t = s["force"], s["contact"], s["timing"]
        events = len(s["safety"]["events"])
        print(f"run {s['name']}: final state {s['safety']['final_state']}, {events} safety event(s)")
        if c["time_s"] is not None:
            print(f"  contact at {c['time_s']:.3f} s; force overshoot {f['overshoot_N']:.3f} N, "
                  f"settling {_fmt(f['settling_time_s'], 's')}, steady-state error {f['steady_state_error_N']:.4f} N")
        print(f"  position steady-state error {_fmt(s['position']['steady_state_error_um'], 'um')}, "
              f"orientation {_fmt(s['orientation']['steady_state_error_udeg'], 'udeg')}")
        print(f"  compute p50/p99/max {t['compute_us']['p50']}/{t['compute_us']['p99']}/{t['compute_us']['max']} us, "
              f"{t['cycles']} cycles, {t.get('mode', '?')}")
        if t.get("mode") != "lockstep":
            w = t["wakeup_latency_us"]
            print(f"  wake-up latency p50/p99/max {w['p50']}/{w['p99']}/{w['max']} us, "
                  f"{t['deadline_misses']} missed period(s)")
        print(f"  folder {folder}")
        print(f"  plot   {folder / 'plot.png'}")


def _fmt(v: object, unit: str) -> str:
    return "n/a" if v is None else f"{v:.4g} {unit}"


def _cmd_plot(args: argparse.Namespace) -> int:
    import json

    from rtcontrol.model.platform import Platform
    from rtcontrol.runs.plot import load_csv, plot_run

    folder = Path(args.run)
    summary = json.loads((folder / "summary.json").read_text())
    platform = Platform.from_yaml(folder / "config" / "platform.yaml")
    from rtcontrol.control.experiment import Experiment

    exp = Experiment.from_yaml(folder / "config" / "experiment.yaml")
    obj = exp.environment.get("object", {})
    out = plot_run(load_csv(folder / "telemetry.csv"), folder / "plot.png", summary.get("name", folder.name),
                   float(platform.home[2]), obj.get("z_mm") if isinstance(obj, dict) else None)
    print(out)
    return 0


def _cmd_check_config(args: argparse.Namespace) -> int:
    from rtcontrol.lab import check_config

    return check_config.main(Path(args.config), args.experiment)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rtcontrol", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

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
                   help="without --sim/--sim-info: the daemon's control socket (default $RTCONTROL_SOCKET or "
                        "service.yaml's); the daemon runs it on its devices, this waits and prints the summary")
    p.add_argument("--timeout", type=float, default=None,
                   help="without --sim: give up waiting after this many seconds (default: duration + 60 s)")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("qualify", help="cyclictest beside the real loop in wall-clock mode: is this host fit?")
    p.add_argument("--seconds", type=float, default=10.0, help="duration of each of the three runs (default 10)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--config", default=str(CONFIG_DIR), help="config folder")
    p.add_argument("--busy-poll", action="store_true",
                   help="the simulator spins instead of sleeping on its sockets (a real-time host's model)")
    p.set_defaults(func=lambda a: __import__("rtcontrol.lab.qualify", fromlist=["main"]).main(
        a.seconds, a.json, Path(a.config), a.busy_poll))

    p = sub.add_parser("plot", help="(re)draw plot.png of a run folder")
    p.add_argument("run", help="run folder")
    p.set_defaults(func=_cmd_plot)

    p = sub.add_parser("check-config", help="validate every configuration file the daemon reads")
    p.add_argument("--config", default=str(CONFIG_DIR), help="config folder")
    p.add_argument("experiment", nargs="*", help="experiment YAML files to check as well")
    p.set_defaults(func=_cmd_check_config)
    # Command families with their own modules: the service (daemon, status, arm, start, ...), gain
    # tuning (tune, sweep) and the drills. Each registers its sub-commands.
    for name in ("service", "tuning", "drill"):
        importlib.import_module(f"rtcontrol.cli.{name}").add_subcommands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except RtControlError as exc:
        print(f"rtcontrol: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
