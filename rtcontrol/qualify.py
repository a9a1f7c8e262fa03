"""`rtcontrol qualify [--seconds N] [--json]`: is this host fit to run the loop in real time?

Runs cyclictest (rt-tests: the latency yardstick, SCHED_FIFO, mlockall, absolute clock_nanosleep)
for N seconds at the control period, then the real control loop for the same duration in
wall-clock mode against the embedded simulator (Fig 9: approach, contact, force hold), and reports
both wake-up latency distributions, the ratio of their p99s (ours / cyclictest's: what Python and
our cycle add on top of the host), the loop's compute p99 and overruns, and whether the host meets
the timing contract: p99(wake-up) + p99(compute) within `timing.contract_fraction` of the period
and no more than `timing.max_overrun_fraction` of cycles overrun.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from rtcontrol import rt
from rtcontrol.errors import RtControlError
from rtcontrol.run import CONFIG_DIR, Setup, SimSession
from rtcontrol.supervisor import State


def cyclictest(seconds: float, period_us: int, priority: int, cpu: int | None) -> dict:
    exe = shutil.which("cyclictest")
    if exe is None:
        raise RtControlError("cyclictest not found: install rt-tests (apt-get install rt-tests)")
    args = [exe, "-m", "-p", str(max(1, priority)), "-i", str(period_us), "-D", f"{max(1, int(seconds))}",
            "-q", "-h", "20000", "-t", "1"]
    if cpu is not None:
        args += ["-a", str(cpu)]
    out = subprocess.run(args, capture_output=True, text=True, timeout=seconds + 30, check=False).stdout
    bins, counts = [], []
    for line in out.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        parts = line.split()
        if len(parts) >= 2 and parts[0].isdigit():
            bins.append(int(parts[0]))
            counts.append(int(parts[1]))
    overflow = 0
    for line in out.splitlines():
        if line.startswith("# Histogram Overflows:"):
            overflow = int(line.split(":")[1].split()[0])
        if line.startswith("# Max Latencies:"):
            max_us = int(line.split(":")[1].split()[0])
    total = sum(counts) + overflow
    if total == 0:
        raise RtControlError(f"cyclictest produced no samples: {out[-500:]}")
    cum = np.cumsum(counts)

    def pct(q: float) -> float:
        k = int(np.searchsorted(cum, q * total))
        return float(bins[k]) if k < len(bins) else float(max_us)

    return {"p50": pct(0.5), "p99": pct(0.99), "max": float(max_us), "samples": total}


def own_loop(seconds: float, config_dir: Path) -> dict:
    s = Setup.load(config_dir / "experiments" / "fig9-sponge-5N.yaml", config_dir)
    s.experiment = dataclasses.replace(s.experiment, duration_s=seconds + 5.0)
    session = SimSession(s, None, lockstep=False, telemetry=False)
    host = rt.RtHost(s.timing)
    report = host.apply()
    try:
        if not session.prepare():
            raise RtControlError("qualify: the loop did not reach HOLD against the simulator")
        loop = session.loop
        assert loop is not None
        loop.command("start", s.experiment)
        cycles = int(seconds / s.law.dt)
        late = np.zeros(cycles)
        compute = np.zeros(cycles)
        k = 0

        def sample() -> bool:
            nonlocal k
            late[k] = loop.wakeup_latency_us
            compute[k] = loop.compute_us
            k += 1
            return k >= cycles

        missed0 = loop.missed_total
        loop.run_wallclock(cycles, until=sample)
        state = loop.sup.state
    finally:
        host.release()
        session.close()
    late, compute = late[:k], compute[:k]
    return {
        "wakeup_latency_us": _pct(late),
        "compute_us": _pct(compute),
        "overruns": int(loop.missed_total - missed0),
        "cycles": k,
        "final_state": state.name,
        "rt_applied": report.applied,
        "rt_warnings": report.warnings,
        "rate_hz": 1.0 / s.law.dt,
        "state_ok": state in (State.RUNNING, State.HOLD, State.STOPPING),
    }


def _pct(a: np.ndarray) -> dict:
    return {"p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1),
            "max": round(float(np.max(a)), 1)}


def main(seconds: float, as_json: bool, config_dir: Path = CONFIG_DIR) -> int:
    s = Setup.load(config_dir / "experiments" / "fig9-sponge-5N.yaml", config_dir)
    period_us = int(round(s.law.dt * 1e6))
    print(f"qualify: cyclictest for {seconds:g} s at {period_us} us ...", file=sys.stderr)
    ct = cyclictest(seconds, period_us, s.timing.priority or 80, s.timing.cpu)
    print(f"qualify: the control loop for {seconds:g} s against the simulator ...", file=sys.stderr)
    ours = own_loop(seconds, config_dir)
    ratio = ours["wakeup_latency_us"]["p99"] / ct["p99"] if ct["p99"] > 0 else float("inf")
    budget = ours["wakeup_latency_us"]["p99"] + ours["compute_us"]["p99"]
    contract = 0.8 * period_us
    overrun_fraction = ours["overruns"] / max(1, ours["cycles"])
    meets = budget <= contract and overrun_fraction <= 0.001 and ours["state_ok"]
    result = {
        "seconds": seconds,
        "period_us": period_us,
        "cyclictest_wakeup_latency_us": ct,
        "rtcontrol": ours,
        "p99_ratio": round(ratio, 3),
        "timing_contract": {
            "wakeup_p99_plus_compute_p99_us": round(budget, 1),
            "limit_us": contract,
            "overrun_fraction": overrun_fraction,
            "overrun_fraction_limit": 0.001,
            "met": meets,
        },
    }
    if as_json:
        print(json.dumps(result, sort_keys=True))
    else:
        w, c = ours["wakeup_latency_us"], ours["compute_us"]
        print(f"cyclictest   wake-up latency p50 {ct['p50']:8.1f}  p99 {ct['p99']:8.1f}  max {ct['max']:8.1f} us")
        print(f"rtcontrol    wake-up latency p50 {w['p50']:8.1f}  p99 {w['p99']:8.1f}  max {w['max']:8.1f} us")
        print(f"rtcontrol    compute         p50 {c['p50']:8.1f}  p99 {c['p99']:8.1f}  max {c['max']:8.1f} us")
        print(f"p99 ratio (rtcontrol / cyclictest): {ratio:.2f}")
        print(f"overruns: {ours['overruns']} of {ours['cycles']} cycles; final state {ours['final_state']}")
        for warn in ours["rt_warnings"]:
            print(f"warning: {warn}")
        print(f"timing contract (wake-up p99 + compute p99 <= {contract:.0f} us, overruns <= 0.1 %): "
              f"{'MET' if meets else 'NOT MET'} ({budget:.0f} us)")
    return 0 if meets else 1
