"""Whole-cycle cost: one control cycle through the real drivers and codecs, the supervisor, the law
and the telemetry record, in lockstep against the embedded simulator (the simulator's own time is
excluded: it stands for the hardware on the other side of the wire).

Beside it, interleaved cycle by cycle so both see the same host: a fixed pure-Python workload
(no I/O, no allocation to speak of) sized to the cycle's median, timed the same way. Its p99/p50
is what the host alone does to a workload of that length (preemption, other tenants, frequency);
the cycle's p99/p50 beyond it is the cycle's own (I/O, branches, Newton iterations).
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from rtcontrol.control.supervisor import State
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.runs.session import SimSession
from rtcontrol.runs.setup import Setup
from rtcontrol.runtime import rt
from rtcontrol.runtime.loop import CYCLE_SPLIT, ControlLoop

# The cycle's parts, timed one by one in a second run (a wrapper per call adds ~0.3 us to each):
# label -> (attribute path from the loop, method). The rest of the cycle is reported as "other".
# SYNC and the RPDOs are timed on the driver inside the simulator's wrapper (rtcontrol.runs.sim.devices),
# without the simulator's step.
PARTS: dict[str, tuple[str, str]] = {
    "sync": ("dev.drives.inner", "send_sync"),
    "tpdo_collect": ("dev.drives", "collect"),
    "ft_read": ("dev.ft", "read"),
    "estop_poll": ("dev.estop", "poll"),
    "fk": ("law", "estimate_pose"),
    "supervisor": ("sup", "check_motion"),
    "law": ("law", "step"),
    "rpdo_write": ("dev.drives.inner", "write"),
    "record": ("", "_record"),
}


@contextlib.contextmanager
def running_loop(cycles: int, config_dir: Path, applied: list[str] | None = None) -> Iterator[ControlLoop]:
    """The loop against the embedded simulator, Fig 9 started (approach, contact, force control).

    `applied`, when given, receives what the real-time settings applied (or why none were).
    """
    s = Setup.load(config_dir / "experiments" / "fig9-sponge-5N.yaml", config_dir)
    s.experiment = dataclasses.replace(s.experiment, duration_s=cycles * s.law.dt + 1.0)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "config").mkdir()
        session = SimSession(s, folder)
        try:
            if not session.prepare():
                raise RuntimeError("bench: the loop did not reach HOLD")
            loop = session.loop
            assert loop is not None
            loop.command("start", s.experiment)  # the busy path
            # as the real-time process runs: controller.yaml timing (SCHED_FIFO, CPU, mlockall) where
            # permitted; the collector is handled by _collector_off around the measured cycles
            host = rt.RtHost(dataclasses.replace(s.timing, freeze_gc=False))
            report = host.apply()
            if applied is not None:
                applied[:] = report.applied or ["none (not permitted: " + "; ".join(report.warnings) + ")"]
                applied.append("compiled" if getattr(loop.dev.drives.inner, "_c_ctx", None) is not None else "python")
            # as run_wallclock does against the real clock: the e-stop board's writes on their thread
            estop = loop.dev.estop
            off_cycle = getattr(estop, "writes_off_cycle", None)
            if off_cycle is not None:
                off_cycle(True)
            try:
                yield loop
            finally:
                if off_cycle is not None:
                    off_cycle(False)
                host.release()
            if loop.sup.state is not State.RUNNING:
                raise RuntimeError(f"bench: the run left RUNNING ({loop.sup.state.name})")
        finally:
            session.close()


@contextlib.contextmanager
def _collector_off() -> Iterator[None]:
    """As in the real-time process (rtcontrol.runtime.rt): the collector frozen and off while cycling."""
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.enable()
        gc.unfreeze()


def bench(cycles: int = 6000, config_dir: Path = CONFIG_DIR) -> dict[str, float]:
    applied: list[str] = []
    out: dict[str, float | str] = dict(_whole_cycle(cycles, config_dir, applied))
    out.update(_per_part(cycles, config_dir))
    out.update(_io_floor(cycles, config_dir))
    # which cyclic CAN path the driver ran: compiled (drivers/canopen402/_cyclic.c) or pure Python
    out["cycle_can_path"] = applied[-1] if applied and applied[-1] in ("compiled", "python") else "unknown"
    out["cycle_realtime_settings"] = ", ".join(a for a in applied if a not in ("compiled", "python"))
    return out  # type: ignore[return-value]


def _whole_cycle(cycles: int, config_dir: Path, applied: list[str] | None = None) -> dict[str, float]:
    with running_loop(cycles, config_dir, applied) as loop:
        samples = [0.0] * cycles
        ref = [0.0] * cycles
        for _ in range(200):  # warm up, then size the reference workload to the cycle's median
            loop.step()
        warm = sorted(_cycle_us(loop) for _ in range(300))[150]
        reps = _reference_reps(warm)
        split = loop.split_ns
        parts = [[0] * cycles for _ in CYCLE_SPLIT]  # the loop's own split of each measured cycle (no wrappers)
        with _collector_off():
            for i in range(cycles):
                loop.step()
                samples[i] = loop.compute_us
                for j, ns in enumerate(split):
                    parts[j][i] = ns
                ref[i] = _reference_us(reps)
    samples.sort()
    ref.sort()
    n = len(samples)
    p99 = min(n - 1, int(0.99 * n))
    return {
        "cycle_compute_us_p50": statistics.median(samples),
        "cycle_compute_us_p99": samples[p99],
        "cycle_compute_us_max": samples[-1],
        "cycle_compute_cycles": float(n),
        "host_reference_us_p50": statistics.median(ref),
        "host_reference_us_p99": ref[p99],
        "host_reference_p99_over_p50": ref[p99] / statistics.median(ref),
        "cycle_p99_over_p50": samples[p99] / statistics.median(samples),
        **_split_figures(parts),
    }


def _split_figures(parts: list[list[int]]) -> dict[str, float]:
    """`cycle_split_<part>_us_p50/_p99`: ControlLoop.split_ns of the whole-cycle run (record: outside compute_us)."""
    out: dict[str, float] = {}
    for name, v in zip(CYCLE_SPLIT, parts, strict=True):
        v.sort()
        n = len(v)
        out[f"cycle_split_{name}_us_p50"] = v[n // 2] / 1000.0
        out[f"cycle_split_{name}_us_p99"] = v[min(n - 1, int(0.99 * n))] / 1000.0
    return out


def _per_part(cycles: int, config_dir: Path) -> dict[str, float]:
    """Per part of the cycle, p50/p99 in us over `cycles` (Fig 9 again, a run of its own)."""
    times: dict[str, int] = {}
    pc = time.perf_counter_ns

    def timed(label: str, method):  # noqa: ANN001, ANN202
        def call(*args, **kw):  # noqa: ANN002, ANN003, ANN202
            t0 = pc()
            r = method(*args, **kw)
            times[label] = times.get(label, 0) + pc() - t0
            return r
        return call

    rows: list[dict[str, int]] = []
    with running_loop(cycles, config_dir) as loop:
        for label, (path, name) in PARTS.items():
            obj = loop
            for attr in filter(None, path.split(".")):
                obj = getattr(obj, attr)
            if obj is not None:
                setattr(obj, name, timed(label, getattr(obj, name)))  # on the instance: gone with the session
        for _ in range(200):
            loop.step()
        with _collector_off():
            for _ in range(cycles):
                times.clear()
                loop.step()
                row = dict(times)
                row["other"] = round(loop.compute_us * 1000) - sum(times.values())
                rows.append(row)
    out: dict[str, float] = {}
    n = len(rows)
    for label in (*PARTS, "other"):
        v = sorted(r.get(label, 0) / 1000.0 for r in rows)
        out[f"cycle_part_{label}_us_p50"] = v[n // 2]
        out[f"cycle_part_{label}_us_p99"] = v[min(n - 1, int(0.99 * n))]
    return out


# What the floor run makes free (instance attributes, gone with the session): the law, FK and the
# supervisor's per-cycle checks. What is left is I/O: SYNC, TPDOs, the F/T datagram, the e-stop board,
# RPDOs, the record and the loop's own bookkeeping, as the real cycle does them.
FREE_IN_FLOOR: tuple[tuple[str, str], ...] = (
    ("law", "step"), ("law", "estimate_pose"), ("sup", "check_motion"), ("sup", "check_tracking"),
)


def make_floor(loop: ControlLoop) -> None:
    """Make FREE_IN_FLOOR free on this loop's instances (the law holds zero volts, FK the last pose)."""
    zeros = [0.0] * 6
    law = loop.law
    free = {"step": lambda *a, **k: zeros, "estimate_pose": lambda lengths: law.measured_pose}
    for owner, name in FREE_IN_FLOOR:
        setattr(getattr(loop, owner), name, free.get(name, lambda *a, **k: None))


def _io_floor(cycles: int, config_dir: Path) -> dict[str, float]:
    """The cycle with the law, FK and the supervisor's checks made free (`cycle_io_floor_us_*`).

    No law however fast (compiled, or none) brings the whole cycle below this: it is what the
    drivers' I/O and codecs, the telemetry record and the loop cost against the embedded simulator
    on this host. The law holds zero volts and FK keeps the last pose, so the platform sits still;
    the run stays in RUNNING (checked on leaving), so the cycle takes the same path as the full one.
    """
    with running_loop(cycles, config_dir) as loop:
        for _ in range(200):
            loop.step()
        make_floor(loop)
        samples = [0.0] * cycles
        with _collector_off():
            for i in range(cycles):
                loop.step()
                samples[i] = loop.compute_us
    samples.sort()
    return {
        "cycle_io_floor_us_p50": statistics.median(samples),
        "cycle_io_floor_us_p99": samples[min(cycles - 1, int(0.99 * cycles))],
    }


def _cycle_us(loop) -> float:  # noqa: ANN001
    loop.step()
    return loop.compute_us


def _work(reps: int) -> float:
    acc = 0.0
    for i in range(reps):
        acc += (i * 1.0001) * 0.5
    return acc


def _reference_us(reps: int) -> float:
    t0 = time.perf_counter_ns()
    _work(reps)
    return (time.perf_counter_ns() - t0) / 1000.0


def _reference_reps(target_us: float) -> int:
    """Repetitions of the reference workload that take about target_us on this host now."""
    reps = 1000
    per = sorted(_reference_us(reps) for _ in range(21))[10] / reps
    return max(1, round(target_us / per))
