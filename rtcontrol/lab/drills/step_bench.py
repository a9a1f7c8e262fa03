"""What the embedded simulator's step costs inside the controller's cycle (`loop.foreign_us`), and the cycle's own.

    python -m rtcontrol.lab.drills.step_bench [--cycles N] [--lockstep] [--json]

A session against the embedded simulator, armed, Fig 9 started (approach, contact, force control), then
N cycles back to back (`loop.step()`, no sleeping between them: the cost, not the schedule). Wall clock
(the default) is the session the wall-clock drills run (the raw frame path, hil_sim.frame_log's record);
`--lockstep` the one lockstep runs (python-can Messages, the tap's can.log). Prints p50 / p99 / max of the
simulator's time per cycle (after SYNC + after the RPDOs) and of the controller's compute_us. A benchmark:
the figures depend on the host (say its load beside them).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
from pathlib import Path

from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.runs.session import SimSession
from rtcontrol.runs.setup import Setup

WARM_UP_CYCLES = 200


def _pct(values: list[float]) -> dict[str, float]:
    v = sorted(values)
    return {"p50": round(v[len(v) // 2], 1), "p99": round(v[min(len(v) - 1, int(0.99 * len(v)))], 1),
            "max": round(v[-1], 1)}


def bench(cycles: int = 3000, *, lockstep: bool = False, config_dir: Path = CONFIG_DIR) -> dict[str, dict[str, float]]:
    """{"embedded_sim_us": ..., "controller_compute_us": ...} over `cycles` cycles after a warm-up."""
    s = Setup.load(config_dir / "experiments" / "fig9-sponge-5N.yaml", config_dir)
    s.experiment = dataclasses.replace(s.experiment, duration_s=60.0)
    tmp = Path(tempfile.mkdtemp(prefix="rtcontrol-step-bench-"))
    try:
        (tmp / "config").mkdir()
        session = SimSession(s, tmp, lockstep=lockstep)
        try:
            if not session.prepare():
                raise RuntimeError("step bench: the loop did not reach HOLD")
            loop = session.loop
            assert loop is not None
            loop.command("start", s.experiment)
            for _ in range(WARM_UP_CYCLES):
                loop.step()
            sim, ctl = [0.0] * cycles, [0.0] * cycles
            for i in range(cycles):
                loop.step()
                sim[i], ctl[i] = loop.foreign_us, loop.compute_us
        finally:
            session.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"embedded_sim_us": _pct(sim), "controller_compute_us": _pct(ctl)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--lockstep", action="store_true", help="the lockstep session (Message path) instead")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    out = bench(a.cycles, lockstep=a.lockstep)
    if a.json:
        print(json.dumps(out))
        return
    for name, p in out.items():
        print(f"{name:22s} p50 {p['p50']:7.1f}  p99 {p['p99']:7.1f}  max {p['max']:8.1f} us")


if __name__ == "__main__":
    main()
