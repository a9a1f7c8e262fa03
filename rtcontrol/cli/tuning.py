"""`rtcontrol tune` and `rtcontrol sweep` (registered by rtcontrol.cli.main through add_subcommands).

rtcontrol.lab.tuning is imported inside the commands: every `rtcontrol` command registers these
sub-commands, and the tuning package brings in numpy, the drivers and the simulator.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from rtcontrol.core.paths import CONFIG_DIR

if TYPE_CHECKING:
    from rtcontrol.lab.tuning import Executor, Paths


def _executor(tuning: ModuleType, args: argparse.Namespace) -> Executor:
    return tuning.Executor(args.executor, args.workers, args.executor_address)


def _paths(tuning: ModuleType, args: argparse.Namespace) -> Paths:
    controller = args.controller or str(Path(args.config) / "controller.yaml")
    return tuning.Paths(str(Path(controller).resolve()), str(Path(args.config).resolve()))


def _cmd_tune(args: argparse.Namespace) -> int:
    from rtcontrol.lab import tuning  # start-up cost (module docstring)

    cfg = tuning.TuningConfig.from_yaml(args.tuning or Path(args.config) / "tuning.yaml")
    paths = _paths(tuning, args)
    if args.score:
        with _executor(tuning, args) as ex:
            cost, details = tuning.score(paths, cfg, force_gains=args.force_gains, executor=ex)
        print(f"cost {cost:.6g} um for {paths.controller}")
        for d in details:
            print(f"  {d}")
        return 0
    if not args.out:
        print("rtcontrol tune: --out GAINS.yaml is required (or --score)", file=sys.stderr)
        return 2
    swarm, iterations = args.swarm or cfg.swarm, args.iterations or cfg.iterations
    checkpoint = checkpoint_path(args.out)
    with _executor(tuning, args) as ex:
        try:
            result = tuning.tune(paths, cfg, force_gains=args.force_gains, swarm=swarm, iterations=iterations,
                                 seed=args.seed, executor=ex, progress=not args.quiet, checkpoint=checkpoint,
                                 resume=args.resume)
        except KeyboardInterrupt:
            if checkpoint.exists():
                print(f"\nrtcontrol tune: interrupted; continue with the same options and --resume {checkpoint}",
                      file=sys.stderr)
            return 130
        executor = ex.describe()
    rec = tuning.record(result, seed=args.seed, swarm=swarm, iterations=iterations, executor=executor,
                        controller=paths.controller, tuning_file=cfg.file, force_gains=args.force_gains,
                        resumed_from=args.resume)
    out = tuning.write_gains(args.out, paths.controller, result, rec)
    print(f"tuned in {result.wall_s:.1f} s ({result.evaluations} simulator runs, {executor})")
    print(f"  start cost {result.start_cost:.6g} um  {result.start_gains}")
    print(f"  best  cost {result.cost:.6g} um  {result.gains}")
    print(f"  wrote {out} (a controller config) and {out.name}.meta.yaml")
    return 0


def checkpoint_path(out: str | Path) -> Path:
    """Where `tune --out GAINS.yaml` keeps its checkpoint: GAINS.yaml.checkpoint.json beside it."""
    out = Path(out)
    return out.with_name(out.name + ".checkpoint.json")


def _cmd_sweep(args: argparse.Namespace) -> int:
    from rtcontrol.lab import tuning  # start-up cost (module docstring)
    from rtcontrol.lab.tuning import sweep  # the same

    cfg = tuning.TuningConfig.from_yaml(args.tuning or Path(args.config) / "tuning.yaml")
    paths = _paths(tuning, args)
    if args.envelope or args.robust:
        return _envelope(args, tuning, paths, cfg)
    for flag, value in (("--surface", args.surface), ("--ref-above", args.ref_above)):
        if value is not None:
            print(f"rtcontrol sweep: {flag} needs --envelope", file=sys.stderr)
            return 2
    stiffness = sweep.parse_grid(args.stiffness or "1000:20000:10", "--stiffness")
    forces = sweep.parse_grid(args.force or "1:50:8", "--force")
    name = Path(args.experiment).stem
    folder = Path(args.out) / f"{name}-sweep-{time.strftime('%Y%m%d-%H%M%S')}"
    folder.mkdir(parents=True, exist_ok=False)
    with _executor(tuning, args) as ex:
        result = sweep.run_sweep(args.experiment, stiffness, forces, paths, cfg, executor=ex, progress=not args.quiet)
    table = sweep.write_csv(result, folder / "sweep.csv")
    plots = sweep.plot_heatmaps(result, folder, name, cfg)
    fails = result.failing
    print(f"sweep {name}: {len(result.rows)} cells, {len(fails)} outside the Fig 9 bounds")
    for r in fails:
        print(f"  K {r['stiffness_N_per_m']:g} N/m, F {r['force_N']:g} N: {r['reasons']}")
    print(f"  table {table}")
    for p in plots:
        print(f"  plot  {p}")
    return 0


def _envelope(args: argparse.Namespace, tuning: ModuleType, paths: Paths, cfg: object) -> int:
    """`sweep --envelope [coarse|fine]` (and `--robust`): issue 18's grid, the pass fraction, a table, a heat map."""
    from rtcontrol.lab.tuning import envelope_sweep, sweep

    def axis(text: str | None, flag: str) -> list[float] | None:
        return None if text is None else [float(v) for v in sweep.parse_grid(text, flag)]

    grid = envelope_sweep.grid_from(args.envelope or "coarse", axis(args.stiffness, "--stiffness"),
                                    axis(args.force, "--force"), axis(args.surface, "--surface"),
                                    axis(args.ref_above, "--ref-above"))
    name = Path(args.experiment).stem
    kind = "robust" if args.robust else "envelope"
    folder = Path(args.out) / f"{name}-{kind}-{time.strftime('%Y%m%d-%H%M%S')}"
    folder.mkdir(parents=True, exist_ok=False)
    with _executor(tuning, args) as ex:
        result = envelope_sweep.run_envelope(args.experiment, grid, paths, cfg, robust=args.robust, executor=ex,
                                             progress=not args.quiet)
        executor = ex.describe()
    table = envelope_sweep.write_csv(result, folder / f"{kind}.csv")
    plot = envelope_sweep.plot_heatmap(result, folder / f"heatmap-{kind}.png", name)
    for line in envelope_sweep.report(result, name):
        print(line)
    print(f"  ({executor}; {paths.controller})")
    print(f"  table {table}")
    print(f"  plot  {plot}")
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=str(CONFIG_DIR), help="config folder (platform, devices, tuning)")
    p.add_argument("--controller", help="controller YAML (default: <config>/controller.yaml)")
    p.add_argument("--tuning", help="tuning YAML: ranges, scenarios, bounds (default: <config>/tuning.yaml)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="parallel evaluations (default: the CPU count; 1 runs in this process)")
    p.add_argument("--executor", choices=("process", "ray", "dask"), default="process",
                   help="process: a local process pool (default); ray / dask: an existing cluster (docs/tuning.md)")
    p.add_argument("--executor-address", help="ray / dask scheduler address (default: start a local one)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune", help="PSO tuning of the leg servo (and force law) gains on the lockstep simulator")
    _common(p)
    p.add_argument("--swarm", type=int, help="particles (default: tuning.yaml pso.swarm, 10)")
    p.add_argument("--iterations", type=int, help="swarm evaluations incl. the first (default: tuning.yaml)")
    p.add_argument("--seed", type=int, default=0, help="PSO random seed (same seed, same result)")
    p.add_argument("--force-gains", action="store_true",
                   help="also tune force_law.k_f and k_int_per_s (eq 20's gains: refused unless force_law.kind "
                        "is paper; with --score: add the force scenarios to the cost, any kind)")
    p.add_argument("--out", help="output controller YAML with the tuned gains")
    p.add_argument("--score", action="store_true", help="only print the cost of the controller's own gains")
    p.add_argument("--resume", metavar="CHECKPOINT",
                   help="continue an interrupted run from its checkpoint (<out>.checkpoint.json, written after "
                        "every swarm evaluation); same options and seed give the uninterrupted result; a larger "
                        "--iterations extends a finished run")
    p.set_defaults(func=_cmd_tune)

    p = sub.add_parser("sweep", help="an experiment over a stiffness x force grid: CSV, heat maps, Fig 9 flags; "
                                     "--envelope: issue 18's envelope grid and its pass fraction (docs/envelope.md)")
    p.add_argument("experiment", help="experiment YAML with one environment.object (and a fixed reference.pose)")
    _common(p)
    p.add_argument("--stiffness", help="object stiffness N/m, lo:hi:n[:log] or a,b,c (default 1000:20000:10; "
                                       "with --envelope the preset's)")
    p.add_argument("--force", help="force reference N, lo:hi:n[:log] or a,b,c (default 1:50:8; with --envelope the "
                                   "preset's)")
    p.add_argument("--envelope", nargs="?", const="coarse", choices=("coarse", "fine"),
                   help="the envelope grid (coarse: 20 cells, fine: 123), each cell judged by the envelope's bounds; "
                        "--stiffness/--force/--surface/--ref-above replace the preset's axes")
    p.add_argument("--robust", action="store_true",
                   help="the envelope grid with the plant's mass, motor constants and friction each +-30 %% (one "
                        "corner per cell, round-robin) and the F/T noise tripled (simulator-only); implies --envelope")
    p.add_argument("--surface", help="--envelope: object surface heights above home, mm (lo:hi:n or a,b,c; "
                                     "given: every cell at every height)")
    p.add_argument("--ref-above", help="--envelope: reference pose z above the surface, mm (given: every cell at "
                                       "every offset)")
    p.add_argument("--out", default="sweeps", help="folder for the sweep's folder (default sweeps/)")
    p.set_defaults(func=_cmd_sweep)
