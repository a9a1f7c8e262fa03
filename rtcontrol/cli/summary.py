"""A run's summary as `rtcontrol run` prints it, with or without --sim (the operator's lines, or --json)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def print_summary(s: dict[str, Any], folder: Path, as_json: bool) -> None:
    """A run's summary.json, as JSON or the few lines an operator reads."""
    if as_json:
        print(json.dumps(s, sort_keys=True, default=str))
    else:
        f, c, t = s["force"], s["contact"], s["timing"]
        print(f"run {s['name']}: final state {s['safety']['final_state']}, {_events_line(s['safety'])}")
        if c["time_s"] is not None and f.get("regulated", True):
            print(f"  contact at {c['time_s']:.3f} s; force overshoot {_fmt(f['overshoot_N'], 'N')}, "
                  f"settling {_fmt(f['settling_time_s'], 's')}, "
                  f"steady-state error {_fmt(f['steady_state_error_N'], 'N')}")
        elif c["time_s"] is not None:  # a position run that touched something: nothing regulated the force
            print(f"  contact at {c['time_s']:.3f} s for {c['duration_s']:.3f} s, peak {_fmt(f.get('max_N'), 'N')}, "
                  f"mean {_fmt(f.get('mean_N'), 'N')}; no force reference (position control): no force "
                  f"overshoot, settling or steady-state error")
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
        if (folder / "run.mcap").exists():
            print(f"  mcap   {folder / 'run.mcap'} (Foxglove, PlotJuggler)")


def _fmt(v: object, unit: str) -> str:
    return "n/a" if v is None else f"{v:.4g} {unit}"


def _events_line(safety: dict[str, Any]) -> str:
    """The safety events of the run itself, and apart from them the latches cleared before it started
    (the e-stop board's ESTOP_LINK until its first heartbeat is one on every start: no fault of the run)."""
    n = len(safety["events"])
    line = f"{n} safety event{'' if n == 1 else 's'} during the run"
    startup = safety.get("startup_events") or []
    if startup:
        kinds = ", ".join(dict.fromkeys(str(e.get("kind")) for e in startup))
        line += f" ({len(startup)} at start-up, cleared by the start-up reset: {kinds})"
    return line
