"""Whole-cycle cost: one control cycle through the real drivers and codecs, the supervisor, the law
and the telemetry record, in lockstep against the embedded simulator (the simulator's own time is
excluded: it stands for the hardware on the other side of the wire)."""

from __future__ import annotations

import gc
import statistics
from pathlib import Path

from rtcontrol.run import CONFIG_DIR, Setup, SimSession
from rtcontrol.supervisor import State


def bench(cycles: int = 6000, config_dir: Path = CONFIG_DIR) -> dict[str, float]:
    import dataclasses
    import tempfile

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
            loop.command("start", s.experiment)  # approach, contact and force control: the busy path
            samples = [0.0] * cycles
            # as in the real-time process (rtcontrol.rt): the collector frozen and off while cycling
            gc.collect()
            gc.freeze()
            gc.disable()
            try:
                for i in range(cycles):
                    loop.step()
                    samples[i] = loop.compute_us
            finally:
                gc.enable()
                gc.unfreeze()
            if loop.sup.state is not State.RUNNING:
                raise RuntimeError(f"bench: the run left RUNNING ({loop.sup.state.name})")
        finally:
            session.close()
    samples.sort()
    n = len(samples)
    return {
        "cycle_compute_us_p50": statistics.median(samples),
        "cycle_compute_us_p99": samples[min(n - 1, int(0.99 * n))],
        "cycle_compute_us_max": samples[-1],
        "cycle_compute_cycles": float(n),
    }
