"""`rtcontrol qualify [--seconds N] [--json] [--busy-poll]`: is this host fit to run the loop in real time?

Runs cyclictest (rt-tests: the latency yardstick, SCHED_FIFO, mlockall, absolute clock_nanosleep)
for N seconds at the control period on the loop's CPU, then the real control loop for the same
duration in wall-clock mode against the simulator (Fig 9: approach, contact, force hold), and
reports both wake-up latency distributions, the ratio of their p99s (ours / cyclictest's: what
Python and our cycle add on top of the host), the loop's compute p99 and overruns, and whether the
host meets the timing contract: p99(wake-up) + p99(compute) <= 80 % of the period and at most
0.1 % of cycles overrun.

It also reports the SYNC -> last TPDO distribution the controller saw (beside the bus model's wire
time for it, the figure check-config prints: `hil-sim serve` releases each TPDO when it would have
finished on the real bus at the configured bitrate) and where the cycle's time went (p50/p99 of
each part of ControlLoop.split_ns: SYNC out, TPDO wait, F/T read, e-stop poll, update, RPDO write,
telemetry record).

The simulator runs as its own process (`hil-sim serve`, wall clock), as the hardware would be: on
the other CPUs than the loop's, over SocketCAN vcan when the kernel has it, else over `localcan`
(drivers.canbus_local). The control process then holds one busy thread, as in production; compute
includes the SYNC -> TPDO round trip to the simulator, as it includes the drives' answer on the
platform.

cyclictest runs twice: on the idle host (the host's own figure), then with the simulator process
up, so that the ratio compares the loop with cyclictest under the same conditions. That matters on
a virtual machine: there a busy neighbour CPU delays the loop's CPU (on this project's 2-vCPU
Firecracker VMs a spinning simulator took cyclictest's p99 from ~1-2 ms to ~13 ms), which is also
why the simulator sleeps on its sockets unless `--busy-poll` is given (it then spins and answers a
SYNC without a wake-up of its own, the better model of always-awake drives on a real-time host).
For the same reason the loop sleeps in select() for the first TPDO (`can.tpdo_wait: block`, the
default) instead of polling: here that took the share of cycles with every TPDO in time from
42-63 % to 84-94 % (docs/timing.md).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.canopen402.busload import sync_to_last_tpdo_s
from drivers.wiring import DeviceConfig
from rtcontrol.control.supervisor import State
from rtcontrol.core.errors import RtControlError
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.lab import stall_witness
from rtcontrol.runs.session import SimSession
from rtcontrol.runs.setup import Setup
from rtcontrol.runs.sim.process import SimulatorChild, local_config, vcan_missing
from rtcontrol.runtime import rt
from rtcontrol.runtime.loop import CYCLE_SPLIT

# A fault this soon after a host stall (seen by the stall witness on any of our CPUs) follows it: the
# drives' TPDO timeout is 3 missed periods and REALTIME_STALL 3 periods, plus a period of detection.
STALL_BEFORE_FAULT_NS = 6_000_000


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


def simulator_config(config_dir: Path, work: Path) -> tuple[Path, str]:
    """The config the two processes use, and the CAN transport: as configured, or localcan."""
    buses = DeviceConfig.from_yaml(config_dir / "devices.yaml").can.buses
    if all(b.interface == "socketcan" for b in buses) and vcan_missing([b.channel for b in buses]) is not None:
        return local_config(config_dir, work / "config"), "localcan (no SocketCAN here)"
    return config_dir, buses[0].interface


def _place_simulator(pid: int, settings: rt.RtSettings, busy_poll: bool) -> list[str]:
    """Keep every thread of the simulator off the loop's CPU (best effort; what was done)."""
    import os

    done = []
    cpus = os.sched_getaffinity(0)
    if settings.cpu is not None and len(cpus) > 1:
        others = cpus - {settings.cpu}
        try:
            for tid in os.listdir(f"/proc/{pid}/task"):  # the service threads too, not the main thread only
                os.sched_setaffinity(int(tid), others)
            done.append(f"simulator on CPU {','.join(map(str, sorted(others)))}")
        except OSError as exc:
            done.append(f"simulator affinity not set: {exc}")
    if busy_poll:
        done.append("simulator busy-polling (SCHED_OTHER: its CPU's kernel workers still run)")
    return done


def beside_simulator(seconds: float, config_dir: Path, period_us: int, busy_poll: bool = False,
                     witness: bool = True) -> tuple[dict, dict]:
    """(cyclictest with the simulator process up, the loop against it), the same process placement for both.

    witness: a stall witness on every CPU for both (rtcontrol.lab.stall_witness), so that a fault can be
    told from a host stall.
    """
    import os

    with tempfile.TemporaryDirectory(prefix="rtcontrol-qualify-") as tmp:
        cfg, transport = simulator_config(config_dir, Path(tmp))
        exp = cfg / "experiments" / "fig9-sponge-5N.yaml"
        s = Setup.load(exp, cfg)
        s.experiment = dataclasses.replace(s.experiment, duration_s=seconds + 5.0)
        # The simulator stands in for the drives' own hardware, which answers a SYNC whatever else the PC
        # runs: SCHED_FIFO just below the loop when permitted (it sleeps on its sockets, so it takes a CPU
        # only for the frames; a busy-polling one stays SCHED_OTHER, or it would starve its CPU).
        fifo = 0 if busy_poll else max(1, (s.timing.priority or 80) - 1)
        stats_file = Path(tmp) / "simulator-stats.json"  # hil-sim serve --stats: written as it exits
        with SimulatorChild(cfg, exp, lockstep=False, busy_poll=busy_poll, fifo_priority=fifo,
                            extra_args=("--stats", str(stats_file))) as sim:
            placed = _place_simulator(sim.proc.pid, s.timing, busy_poll)  # type: ignore[union-attr]
            if sim.fifo:
                placed.append(f"simulator SCHED_FIFO {fifo}")
            witnesses = stall_witness.Witnesses(sorted(os.sched_getaffinity(0)) if witness else [],
                                                2 * seconds + 60, Path(tmp))
            with witnesses:
                print(f"qualify: cyclictest for {seconds:g} s beside the simulator process ...", file=sys.stderr)
                ct = cyclictest(seconds, period_us, s.timing.priority or 80, s.timing.cpu)
                print(f"qualify: the control loop for {seconds:g} s against the simulator ...", file=sys.stderr)
                result = _run_loop(s, seconds, sim.info)
            if witness:
                result["host_stalls"] = host_stalls(witnesses.report(), result.pop("window_ns"),
                                                    result.pop("fault_ns"))
            else:
                result.pop("window_ns")
                result.pop("fault_ns")
        mode = "wall clock, busy-polling" if busy_poll else "wall clock"
        split = json.loads(stats_file.read_text()) if stats_file.exists() else {}
        result["simulator"] = {"process": f"hil-sim serve ({mode})", "can": transport,
                               "placement": placed + list(split.get("host", [])), "split_us": _sim_split(split)}
        return ct, result


SIM_SPLIT = ("answer_us", "release_late_us", "sync_read_late_us", "plant_us")  # hil_sim.serve's --stats


def _sim_split(stats: dict) -> dict:
    """The simulator's own split of each SYNC (p50/p99 us), from `hil-sim serve --stats`."""
    return {k.removesuffix("_us"): {q: stats[k][q] for q in ("p50", "p99")}
            for k in SIM_SPLIT if isinstance(stats.get(k), dict) and "p50" in stats[k]}


def _run_loop(s: Setup, seconds: float, sim_info: dict) -> dict:
    session = SimSession(s, None, lockstep=False, telemetry=False, remote_info=sim_info)
    host = rt.RtHost(s.timing)
    report = host.apply()
    try:
        held = session.prepare()
        loop = session.loop
        assert loop is not None
        startup_fault = None
        if held:
            loop.command("start", s.experiment)
        else:  # a host that cannot hold the loop: still measured (the loop cycles on in FAULT), not met
            startup_fault = loop.sup.active.describe() if loop.sup.active is not None else loop.sup.state.name
        cycles = int(seconds / s.law.dt)
        late = np.zeros(cycles)
        compute = np.zeros(cycles)
        rtt = np.zeros(cycles)
        split = np.zeros((cycles, len(CYCLE_SPLIT)))
        fresh = 0
        k = 0
        fault_ns = None  # the deadline (CLOCK_MONOTONIC) of the cycle that first had a fault active

        def sample() -> bool:
            nonlocal k, fresh, fault_ns
            if fault_ns is None and loop.sup.active is not None:
                fault_ns = loop.deadline_ns
            late[k] = loop.wakeup_latency_us
            compute[k] = loop.compute_us
            rtt[k] = loop.sync_to_last_tpdo_us  # NaN: a TPDO did not come in time
            split[k] = loop.split_ns
            fresh += loop.measured.drives.all_fresh
            k += 1
            return k >= cycles

        missed0 = loop.missed_total
        start_ns = time.monotonic_ns()
        loop.run_wallclock(cycles, until=sample)
        end_ns = time.monotonic_ns()
        state = loop.sup.state
        active = loop.sup.active
    finally:
        host.release()
        session.close()
    late, compute, rtt, split = late[:k], compute[:k], rtt[:k], split[:k] / 1000.0
    got = rtt[~np.isnan(rtt)]
    can = s.devices.can
    model = max(sync_to_last_tpdo_s(sum(1 for d in can.drives if d.bus == b.name), b.bitrate) for b in can.buses)
    return {
        "wakeup_latency_us": _pct(late),
        "compute_us": _pct(compute),
        "sync_to_last_tpdo_us": {**(_pct(got) if len(got) else {}), "cycles_without_every_tpdo": int(k - len(got)),
                                 "modelled_wire_us": round(model * 1e6, 1)},
        "cycle_split_us": {name: {"p50": round(float(np.percentile(split[:, i], 50)), 1),
                                  "p99": round(float(np.percentile(split[:, i], 99)), 1)}
                           for i, name in enumerate(CYCLE_SPLIT)} if k else {},
        "overruns": int(loop.missed_total - missed0),
        "cycles": k,
        "feedback_in_time_fraction": round(fresh / max(1, k), 4),
        "final_state": state.name,
        "fault": active.describe() if active is not None else None,
        "startup_fault": startup_fault,
        "rt_applied": report.applied,
        "rt_warnings": report.warnings,
        "rate_hz": 1.0 / s.law.dt,
        "tpdo_wait": s.devices.can.tpdo_wait,
        "state_ok": held and state in (State.RUNNING, State.HOLD, State.STOPPING),
        "window_ns": (start_ns, end_ns),
        "fault_ns": fault_ns,
    }


def host_stalls(report: dict, window_ns: tuple[int, int], fault_ns: int | None) -> dict:
    """The witness's stalls while the loop ran (per CPU: count, longest) and the ones just before its fault."""
    start, end = window_ns
    during = [s for s in stall_witness.stalls_of(report) if start <= s.deadline_ns <= end]
    per_cpu = {}
    for cpu, r in report["per_cpu"].items():
        mine = [s for s in during if s.cpu == int(cpu)]
        per_cpu[cpu] = {"stalls": len(mine), "longest_us": round(max((s.late_us for s in mine), default=0.0), 1),
                        "over_1ms": sum(s.late_us > 1000 for s in mine), "warnings": r.get("warnings", [])}
    out: dict = {"witness": f"SCHED_FIFO {report['priority']} on each CPU, waking every {report['period_us']} us; "
                            f"a stall = a wake-up later than {report['over_us']} us (a lower bound of its length)",
                 "during_loop": per_cpu}
    if fault_ns is not None:
        before = stall_witness.near(report, fault_ns, STALL_BEFORE_FAULT_NS, report["period_us"] * 1000)
        # ends_ms_before_fault < 0: the stall (on the other CPU) was still going on when the loop faulted
        out["before_fault"] = [{"cpu": s.cpu, "late_us": round(s.late_us, 1),
                                "ends_ms_before_fault": round((fault_ns - s.deadline_ns - s.late_us * 1000) / 1e6, 2)}
                               for s in before]
    return out


def _pct(a: np.ndarray) -> dict:
    return {"p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1),
            "max": round(float(np.max(a)), 1)}


def main(seconds: float, as_json: bool, config_dir: Path = CONFIG_DIR, busy_poll: bool = False,
         witness: bool = True) -> int:
    s = Setup.load(config_dir / "experiments" / "fig9-sponge-5N.yaml", config_dir)
    period_us = int(round(s.law.dt * 1e6))
    print(f"qualify: cyclictest for {seconds:g} s at {period_us} us on the idle host ...", file=sys.stderr)
    idle = cyclictest(seconds, period_us, s.timing.priority or 80, s.timing.cpu)
    ct, ours = beside_simulator(seconds, config_dir, period_us, busy_poll, witness)
    ratio = ours["wakeup_latency_us"]["p99"] / ct["p99"] if ct["p99"] > 0 else float("inf")
    ratio_idle = ours["wakeup_latency_us"]["p99"] / idle["p99"] if idle["p99"] > 0 else float("inf")
    budget = ours["wakeup_latency_us"]["p99"] + ours["compute_us"]["p99"]
    contract = 0.8 * period_us
    overrun_fraction = ours["overruns"] / max(1, ours["cycles"])
    meets = budget <= contract and overrun_fraction <= 0.001 and ours["state_ok"]
    result = {
        "seconds": seconds,
        "period_us": period_us,
        "cyclictest_wakeup_latency_us": ct,  # beside the simulator process: the conditions of the loop
        "cyclictest_idle_host_wakeup_latency_us": idle,
        "rtcontrol": ours,
        "p99_ratio": round(ratio, 3),
        "p99_ratio_to_idle_host": round(ratio_idle, 3),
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
        print(f"cyclictest   wake-up latency p50 {idle['p50']:8.1f}  p99 {idle['p99']:8.1f}  max {idle['max']:8.1f} us"
              "  (idle host)")
        print(f"cyclictest   wake-up latency p50 {ct['p50']:8.1f}  p99 {ct['p99']:8.1f}  max {ct['max']:8.1f} us"
              "  (beside the simulator)")
        print(f"rtcontrol    wake-up latency p50 {w['p50']:8.1f}  p99 {w['p99']:8.1f}  max {w['max']:8.1f} us")
        print(f"rtcontrol    compute         p50 {c['p50']:8.1f}  p99 {c['p99']:8.1f}  max {c['max']:8.1f} us")
        t = ours["sync_to_last_tpdo_us"]
        if "p50" in t:
            print(f"SYNC -> last TPDO    p50 {t['p50']:8.1f}  p99 {t['p99']:8.1f}  max {t['max']:8.1f} us"
                  f"  (bus model {t['modelled_wire_us']:.0f} us: p50 {t['p50'] / t['modelled_wire_us'] - 1:+.1%}; "
                  f"{t['cycles_without_every_tpdo']} cycles without every TPDO)")
        parts = ours["cycle_split_us"]
        if parts:
            print("cycle split p50/p99 us: "
                  + ", ".join(f"{n} {v['p50']:.0f}/{v['p99']:.0f}" for n, v in parts.items()))
        print(f"p99 ratio (rtcontrol / cyclictest beside the simulator): {ratio:.2f}"
              f"  (to the idle host's: {ratio_idle:.2f})")
        print(f"overruns: {ours['overruns']} of {ours['cycles']} cycles; all TPDOs in time in "
              f"{100 * ours['feedback_in_time_fraction']:.1f} % of cycles; final state {ours['final_state']}"
              + (f" ({ours['fault']})" if ours["fault"] else ""))
        stalls = ours.get("host_stalls")
        if stalls:
            print("host stalls while the loop ran (" + stalls["witness"] + "): "
                  + "; ".join(f"CPU {c} {v['stalls']} (over 1 ms: {v['over_1ms']}, longest {v['longest_us']:.0f} us)"
                              for c, v in stalls["during_loop"].items()))
            if "before_fault" in stalls:
                print("the fault " + ("followed a host stall: " + ", ".join(
                    f"CPU {b['cpu']} stopped >= {b['late_us']:.0f} us, "
                    + (f"ending {b['ends_ms_before_fault']:.1f} ms before it" if b["ends_ms_before_fault"] >= 0
                       else f"still stopped when it came (for {-b['ends_ms_before_fault']:.1f} ms more)")
                    for b in stalls["before_fault"]) if stalls["before_fault"] else
                    f"had no host stall in the {STALL_BEFORE_FAULT_NS / 1e6:.0f} ms before it: it is the loop's or "
                    "the simulator's own"))
        if ours["startup_fault"]:
            print(f"the loop did not reach HOLD against the simulator: {ours['startup_fault']}")
        sim = ours["simulator"]
        if sim.get("split_us"):
            print("simulator split p50/p99 us (answer: a SYNC's TPDOs queued; release_late: a TPDO sent after its "
                  "end on the wire; sync_read_late: a SYNC read after its send): "
                  + ", ".join(f"{n} {v['p50']:.0f}/{v['p99']:.0f}" for n, v in sim["split_us"].items()))
        print(f"simulator: {sim['process']}, CAN over {sim['can']}; {'; '.join(sim['placement']) or 'not placed'}; "
              f"the loop waits for TPDOs by {'polling' if ours['tpdo_wait'] == 'spin' else 'sleeping in select()'} "
              "(can.tpdo_wait)")
        for warn in ours["rt_warnings"]:
            print(f"warning: {warn}")
        print(f"timing contract (wake-up p99 + compute p99 <= {contract:.0f} us, overruns <= 0.1 %): "
              f"{'MET' if meets else 'NOT MET'} ({budget:.0f} us)")
    return 0 if meets else 1
