"""The measured force beside the true contact force, per cycle, for envelope cells (issue 18's settling gap).

The run summary judges settling on the telemetry's `force_N`: the F/T driver's 100 Hz low-passed,
noisy force. The embedded simulator knows the force the object really exerts (hil_sim's plant,
`contact_force()`). This script runs cells in lockstep exactly as `rtcontrol sweep --envelope` does
(rtcontrol.lab.tuning.simulate, same cell construction), reads the plant's contact force after every
cycle through simulate's `on_cycle` hook (the controller is not told it), and reports per cell:

* settling on force_N (the shipped metric) and settling on the true force (the same metric, same code);
* sigma of (force_N - true force) over the steady-state window: the measurement's part;
* sigma of the true force over that window: the control's part (the law moving the platform on noise);
* the largest |true force - f_r| after the settling bound, against the band +-max(2 % f_r, 0.1 N);
* settle_ideal_s: the shipped metric on f_r + (force_N - true force) minus that error's mean over the
  window, i.e. what it would say of a law that held the measured mean at its reference with no ripple of
  the true force at all, the sensor's error as it was: the ceiling of any controller under that metric.

    .venv/bin/python scripts/force_truth.py --csv SWEEP/robust.csv [--failing] [--traces DIR]
    .venv/bin/python scripts/force_truth.py --cell 1500 2 8 -3 mass_scale=1.3,motor_constant_scale=0.7,...

Lockstep, deterministic. `--traces DIR` writes one CSV per cell (t, force_N, true force, reference).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rtcontrol.lab.tuning import envelope  # noqa: E402
from rtcontrol.lab.tuning.config import Paths, TuningConfig, experiment_scenario  # noqa: E402
from rtcontrol.lab.tuning.controller import load_controller  # noqa: E402
from rtcontrol.lab.tuning.envelope import Cell  # noqa: E402
from rtcontrol.lab.tuning.simulate import simulate  # noqa: E402
from rtcontrol.runs import metrics  # noqa: E402

STEADY_S = 0.5  # the summary's steady-state window (the last 0.5 s of contact)


def parse_plant(text: str) -> tuple[tuple[str, float], ...]:
    """'mass_scale=1.3 motor_constant_scale=0.7' (spaces or commas) -> the Cell's plant tuple."""
    out = []
    for item in text.replace(",", " ").split():
        k, v = item.split("=")
        out.append((k, float(v)))
    return tuple(out)


def cells_from_csv(path: Path, failing_only: bool) -> list[Cell]:
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return [Cell(float(r["stiffness_N_per_m"]), float(r["force_N"]), float(r["surface_mm"]),
                 float(r["ref_above_mm"]), parse_plant(r["plant"]))
            for r in rows if not failing_only or r["pass"] != "True"]


def run_cell(c: Cell, experiment: str, controller_file: str, config_dir: str) -> dict[str, Any]:
    """One cell in lockstep: the shipped metric on force_N and on the true force, and the trace."""
    cfg = TuningConfig.from_yaml(Path(config_dir) / "tuning.yaml")
    paths = Paths(controller=controller_file, config_dir=config_dir)
    base = experiment_scenario(experiment, "force", cfg.bounds)
    controller = load_controller(controller_file)
    hard = (controller.get("limits") or {}).get("max_force_N")
    sc = envelope.cell(base, c, approach_speed_mm_per_s=envelope.approach_speed(controller, c.force_N),
                       hard_limit_N=float(hard) if isinstance(hard, int | float) else None)
    trace: dict[str, list[float]] = {"t_s": [], "force_N": [], "true_N": [], "force_ref_N": []}

    def probe(session: Any) -> None:  # noqa: ANN401 - the SimSession
        loop = session.loop
        trace["t_s"].append(loop.run_time)
        trace["force_N"].append(loop.force)
        trace["true_N"].append(-session.simulator.plant.contact_force())  # object pushes the tool down: < 0
        trace["force_ref_N"].append(loop.force_ref)

    result = simulate(sc, controller, paths, on_cycle=probe)
    arrays = {k: np.asarray(v) for k, v in trace.items()}
    return {"cell": c, "result": result, "trace": arrays, "threshold": _threshold(controller)}


def _threshold(controller: dict[str, Any]) -> float:
    return float((controller.get("force_law") or {}).get("contact_threshold_N", 0.3))


def _settling(t: np.ndarray, force: np.ndarray, ref: np.ndarray, threshold: float) -> float | None:
    """The summary's settling time, on any force column (rtcontrol.runs.metrics, nothing re-implemented)."""
    n = t.size
    cols = {"t_s": t, "force_N": force, "force_ref_N": ref, "ref_x": np.zeros(n), "ref_y": np.zeros(n),
            "cmd_z": np.zeros(n), "meas_x": np.zeros(n), "meas_y": np.zeros(n), "meas_z": np.zeros(n),
            "ref_roll": np.zeros(n), "ref_pitch": np.zeros(n), "ref_yaw": np.zeros(n), "meas_roll": np.zeros(n),
            "meas_pitch": np.zeros(n), "meas_yaw": np.zeros(n), "wakeup_latency_us": np.full(n, math.nan),
            "compute_us": np.zeros(n), "missed_total": np.zeros(n)}
    return metrics.summarize(cols, threshold)["force"].get("settling_time_s")


def analyse(run: dict[str, Any]) -> dict[str, Any]:
    c: Cell = run["cell"]
    tr, th = run["trace"], run["threshold"]
    t, f, true, ref = tr["t_s"], tr["force_N"], tr["true_N"], tr["force_ref_N"]
    b = envelope.bounds(c.force_N, c.stiffness_N_per_m)
    band = max(0.02 * c.force_N, 0.1)
    contact = np.nonzero(f > th)[0]
    out: dict[str, Any] = {"label": c.label, "K": c.stiffness_N_per_m, "f_r": c.force_N, "band_N": band,
                           "settling_bound_s": b.settling_time_s,
                           "reasons": "; ".join(envelope.judge(run["result"], c.force_N, c.stiffness_N_per_m))}
    if contact.size == 0:
        return out
    t0 = t[contact[0]]
    out["settle_meas_s"] = _settling(t, f, ref, th)
    out["settle_true_s"] = _settling(t, true, ref, th)
    # the sensor's zero-mean error only: its mean over the window (the F/T's software bias, estimated at start
    # from noisy samples) is an offset the law regulates out of force_N whatever the true force does
    off = float(np.mean((f - true)[t >= t[-1] - STEADY_S]))
    ideal = np.where(f > th, ref + (f - true) - off, f)  # before contact as measured: the same contact instant
    out["settle_ideal_s"] = _settling(t, ideal, ref, th)
    tail = t >= t[-1] - STEADY_S
    out["sigma_meas_minus_true_N"] = float(np.std(f[tail] - true[tail]))
    out["sigma_true_N"] = float(np.std(true[tail]))
    out["sigma_meas_N"] = float(np.std(f[tail]))
    out["mean_true_err_N"] = float(np.mean(true[tail] - ref[tail]))
    late = t >= t0 + b.settling_time_s  # what the bound asks to be inside the band
    if np.any(late):
        out["max_meas_dev_late_N"] = float(np.max(np.abs(f[late] - ref[late])))
        out["max_true_dev_late_N"] = float(np.max(np.abs(true[late] - ref[late])))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--csv", type=Path, help="an envelope sweep's envelope.csv / robust.csv: its cells")
    p.add_argument("--failing", action="store_true", help="with --csv: only the cells that failed there")
    p.add_argument("--cell", nargs=5, action="append", default=[], metavar=("K", "F", "SURFACE", "REF", "PLANT"),
                   help="one cell: stiffness N/m, force N, surface mm, reference offset mm, plant (k=v,... or -)")
    p.add_argument("--experiment", default=str(ROOT / "config/experiments/fig9-sponge-5N.yaml"))
    p.add_argument("--config", default=str(ROOT / "config"))
    p.add_argument("--controller", help="controller YAML (default: <config>/controller.yaml)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--traces", type=Path, help="write one trace CSV per cell into this folder")
    args = p.parse_args()
    todo: list[Cell] = cells_from_csv(args.csv, args.failing) if args.csv else []
    for k, f, s, r, plant in args.cell:
        todo.append(Cell(float(k), float(f), float(s), float(r), () if plant == "-" else parse_plant(plant)))
    if not todo:
        p.error("no cells: give --csv or --cell")
    controller = args.controller or str(Path(args.config) / "controller.yaml")
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as ex:
        runs = list(ex.map(run_cell, todo, *zip(*[(args.experiment, controller, args.config)] * len(todo),
                                                 strict=True)))
    cols = ("label", "f_r", "band_N", "settling_bound_s", "settle_meas_s", "settle_true_s", "settle_ideal_s",
            "sigma_meas_minus_true_N", "sigma_true_N", "sigma_meas_N", "mean_true_err_N", "max_meas_dev_late_N",
            "max_true_dev_late_N", "reasons")
    w = csv.writer(sys.stdout)
    w.writerow(cols)
    for run in runs:
        a = analyse(run)
        w.writerow([_fmt(a.get(k)) for k in cols])
        if args.traces:
            args.traces.mkdir(parents=True, exist_ok=True)
            tr = run["trace"]
            with (args.traces / f"{run['cell'].label}.csv").open("w", newline="") as fh:
                tw = csv.writer(fh)
                tw.writerow(list(tr))
                tw.writerows(zip(*[np.round(v, 7) for v in tr.values()], strict=True))
    return 0


def _fmt(v: object) -> object:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else v


if __name__ == "__main__":
    raise SystemExit(main())
