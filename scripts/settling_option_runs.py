"""The paper's contact scenarios under the shipped settling metric and the averaged option, side by side.

Runs each experiment as `rtcontrol run --sim --lockstep` does (rtcontrol.runs.run.run_experiment) with a
config folder, then reads its telemetry.csv and summarizes the RUNNING cycles as summary.json does, once
more with the averaged settling option (rtcontrol.runs.metrics SETTLING_AVERAGE_S). Prints one CSV row per
experiment: overshoot, shipped settling, averaged settling, steady-state error.

    .venv/bin/python scripts/settling_option_runs.py [--config DIR] [EXPERIMENT.yaml ...]

Default experiments: Figs 9, 10, 17, 18, 19 (config/experiments). Lockstep, deterministic.
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rtcontrol.control.supervisor import State  # noqa: E402
from rtcontrol.runs import metrics  # noqa: E402
from rtcontrol.runs.plot import load_csv  # noqa: E402
from rtcontrol.runs.run import run_experiment  # noqa: E402

PAPER = ("fig9-sponge-5N", "fig10-sponge-10N", "fig17-leave-contact", "fig18-spring-2300", "fig19-spring-5000")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiments", nargs="*", type=Path)
    p.add_argument("--config", type=Path, default=ROOT / "config")
    p.add_argument("--threshold", type=float, default=0.3, help="contact threshold N (controller.yaml's)")
    args = p.parse_args()
    exps = args.experiments or [ROOT / "config" / "experiments" / f"{n}.yaml" for n in PAPER]
    w = csv.writer(sys.stdout)
    w.writerow(("experiment", "completed", "overshoot_N", "settling_time_s", "settling_time_averaged_s",
                "steady_state_error_N"))
    with tempfile.TemporaryDirectory() as tmp:
        for exp in exps:
            result = run_experiment(exp, tmp, config_dir=args.config, plot=False, mcap=False)
            cols = load_csv(result.folder / "telemetry.csv")
            running = cols["state"] == int(State.RUNNING)
            sel = {k: v[running] for k, v in cols.items()}
            sel["t_s"] = sel["t_s"] - sel["t_s"][0]
            f = metrics.summarize(sel, args.threshold, settling_average_s=metrics.SETTLING_AVERAGE_S)["force"]
            w.writerow((exp.stem, result.summary["safety"]["completed"],
                        f.get("overshoot_N"), f.get("settling_time_s"), f.get("settling_time_averaged_s"),
                        f.get("steady_state_error_N")))
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
