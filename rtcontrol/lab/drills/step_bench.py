"""What the embedded simulator's step costs inside the controller's cycle (`loop.foreign_us`), and the cycle's own.

    python -m rtcontrol.lab.drills.step_bench [--cycles N] [--lockstep | --paced] [--json]

A session against the embedded simulator, armed, Fig 9 started (approach, contact, force control), then
N cycles back to back (`loop.step()`, no sleeping between them: the cost, not the schedule). Wall clock
(the default) is the session the wall-clock drills run (the raw frame path; no can.log, as in a drill's
temporary folder); `--lockstep` the one lockstep runs (python-can Messages, the tap's can.log);
`--paced` the wall-clock session at its rate on absolute deadlines with controller.yaml's real-time
settings, as the drills run it (a step after a sleep costs more than back to back: colder caches), with
each cycle's busy time (deadline -> work done) and the periods missed. Prints p50 / p99 / max of the
simulator's time per cycle (after SYNC + after the RPDOs) and of the controller's compute_us. A
benchmark: the figures depend on the host (say its load beside them).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.runs.session import SimSession
from rtcontrol.runs.setup import Setup
from rtcontrol.runtime import rt

WARM_UP_CYCLES = 200


def _pct(values: list[float]) -> dict[str, float]:
    v = sorted(values)
    return {"p50": round(v[len(v) // 2], 1), "p99": round(v[min(len(v) - 1, int(0.99 * len(v)))], 1),
            "max": round(v[-1], 1)}


def bench(cycles: int = 3000, *, lockstep: bool = False, paced: bool = False,
          config_dir: Path = CONFIG_DIR) -> dict[str, Any]:
    """{"embedded_sim_us": ..., "controller_compute_us": ...} over `cycles` cycles after a warm-up (paced:
    also "busy_us" and "missed_periods")."""
    s = Setup.load(config_dir / "experiments" / "fig9-sponge-5N.yaml", config_dir)
    s.experiment = dataclasses.replace(s.experiment, duration_s=60.0)
    tmp = Path(tempfile.mkdtemp(prefix="rtcontrol-step-bench-"))
    out: dict[str, Any] = {}
    try:
        (tmp / "config").mkdir()
        session = SimSession(s, tmp, lockstep=lockstep and not paced, can_log=lockstep and not paced)
        host = rt.RtHost(s.timing) if paced else None
        try:
            if not session.prepare():
                raise RuntimeError("step bench: the loop did not reach HOLD")
            loop = session.loop
            assert loop is not None
            loop.command("start", s.experiment)
            sim: list[float] = []
            ctl: list[float] = []
            busy: list[float] = []
            if paced:
                assert host is not None
                out["realtime"] = host.apply().applied
                now = session.clock.ns

                def record() -> bool:
                    sim.append(loop.foreign_us)
                    ctl.append(loop.compute_us)
                    busy.append((now() - loop.deadline_ns) / 1000.0)
                    return False

                loop.run_wallclock(WARM_UP_CYCLES)
                missed = loop.missed_total
                loop.run_wallclock(cycles, until=record)
                out["busy_us"] = _pct(busy)
                out["missed_periods"] = loop.missed_total - missed
            else:
                for _ in range(WARM_UP_CYCLES):
                    loop.step()
                for _ in range(cycles):
                    loop.step()
                    sim.append(loop.foreign_us)
                    ctl.append(loop.compute_us)
        finally:
            if host is not None:
                host.release()
            session.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"embedded_sim_us": _pct(sim), "controller_compute_us": _pct(ctl), **out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--lockstep", action="store_true", help="the lockstep session (Message path) instead")
    ap.add_argument("--paced", action="store_true", help="wall clock at the rate, real-time settings, as a drill")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    out = bench(a.cycles, lockstep=a.lockstep, paced=a.paced)
    if a.json:
        print(json.dumps(out))
        return
    for name, p in out.items():
        if isinstance(p, dict):
            print(f"{name:22s} p50 {p['p50']:7.1f}  p99 {p['p99']:7.1f}  max {p['max']:8.1f} us")
        else:
            print(f"{name:22s} {p}")


if __name__ == "__main__":
    main()
