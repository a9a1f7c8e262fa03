"""The bench's whole cycle and floor with the compiled cyclic CAN path and without it, interleaved.

    .venv/bin/python bench/cycle_compiled_ab.py [--rounds 3] [--cycles 3000]

Each round runs rtcontrol.lab.loop_bench's whole-cycle and floor runs once per path (pure Python:
RTCONTROL_CAN_PURE_PYTHON=1; compiled: drivers/canopen402/_cyclic, when built), the order alternating
between rounds so neither always runs first; prints every run and the medians per path, with the host's
calibration and reference workload beside. Benchmark only: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from rtcontrol.core.paths import CONFIG_DIR  # noqa: E402
from rtcontrol.lab import bench as lab_bench  # noqa: E402
from rtcontrol.lab import loop_bench as lb  # noqa: E402

KEYS = ("cycle_compute_us_p50", "cycle_compute_us_p99", "cycle_io_floor_us_p50", "cycle_io_floor_us_p99",
        "host_reference_p99_over_p50")


def one(mode: str, cycles: int) -> dict[str, float]:
    if mode == "python":
        os.environ["RTCONTROL_CAN_PURE_PYTHON"] = "1"
    else:
        os.environ.pop("RTCONTROL_CAN_PURE_PYTHON", None)
    try:
        out = lb._whole_cycle(cycles, CONFIG_DIR)
        out.update(lb._io_floor(cycles, CONFIG_DIR))
    finally:
        os.environ.pop("RTCONTROL_CAN_PURE_PYTHON", None)
    out["calibration_us"] = lab_bench.calibration_us()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cycles", type=int, default=3000)
    args = ap.parse_args()
    from drivers.canopen402 import driver

    modes = ["python", "compiled"] if driver._compiled is not None else ["python"]
    if len(modes) == 1:
        print("cycle_compiled_ab: drivers/canopen402/_cyclic is not built: the Python path only", file=sys.stderr)
    runs: dict[str, list[dict[str, float]]] = {m: [] for m in modes}
    for r in range(args.rounds):
        for mode in modes if r % 2 == 0 else modes[::-1]:
            fig = one(mode, args.cycles)
            runs[mode].append(fig)
            load = " ".join(f"{x:.1f}" for x in os.getloadavg())
            print(f"round {r} {mode:8s} calibration {fig['calibration_us']:.2f} us load {load}: "
                  + ", ".join(f"{k} {fig[k]:.1f}" for k in KEYS), flush=True)
    for mode, figs in runs.items():
        print(f"median {mode:8s}: " + ", ".join(f"{k} {statistics.median(f[k] for f in figs):.1f}" for k in KEYS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
