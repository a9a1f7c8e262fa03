"""The simulator as a device implementation: the leg drives' SYNC and write also step the simulator.

The loop sees only rtcontrol.runtime.devices.LegDrivesPort. Against the embedded simulator the
drives are wrapped so that send_sync() runs the simulator's after_sync (and, in lockstep, waits
for the F/T datagram it has just sent) and write() runs its after_write; the time those take is
the simulator's, written to the loop's ForeignTime and left out of compute_us. Against a
simulator process in lockstep, send_sync() waits for that process's answer to the SYNC.

Everything else is the wrapped driver's own bound method, so the rest of the cycle pays nothing.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from drivers.canopen402.driver import LegDrives, LegFeedback
from drivers.netft.driver import NetFTSensor
from hil_sim.simulator import Simulator  # re-exported: rtcontrol.runs.session builds the embedded one
from rtcontrol.core.errors import RtControlError
from rtcontrol.runtime.devices import ForeignTime

__all__ = ["EmbeddedSimDrives", "RemoteLockstepDrives", "Simulator"]

LOCKSTEP_ANSWER_S = 30.0  # lockstep, embedded simulator: the F/T datagram it has just sent (loopback UDP)


def no_answer(cycle: int, what: str, waited_s: float) -> None:
    """Lockstep never goes on without this SYNC's answer: a stale sample would silently change the run."""
    raise RtControlError(f"lockstep cycle {cycle}: {what} of this SYNC not in after {waited_s:g} s of wall time "
                         "(the simulator is stuck or gone)")


class _WrappedDrives:
    """LegDrives with send_sync/write of a subclass's making; the rest delegated at no cost per call."""

    def __init__(self, drives: LegDrives) -> None:
        self.inner = drives
        # bound methods as attributes: the loop's calls reach the driver without a wrapper frame
        self.collect = drives.collect
        self.drain_events = drives.drain_events
        self.quick_stop = drives.quick_stop
        self.disable = drives.disable
        self.enable = drives.enable
        self.fault_reset = drives.fault_reset
        self.close = drives.close
        self.health = drives.health

    @property
    def collect_deadline_ns(self) -> int:
        return self.inner.collect_deadline_ns

    @property
    def fb(self) -> LegFeedback:
        return self.inner.fb

    # No __getattr__ fallback to the driver: it would slow every attribute read of the wrapper in the
    # cycle (the interpreter does not specialise lookups on such classes). Reach other parts via `inner`.


class EmbeddedSimDrives(_WrappedDrives):
    """The drives against the simulator in this process: its step runs inline, after SYNC and after the RPDOs."""

    def __init__(self, drives: LegDrives, ft: NetFTSensor, simulator: Simulator, foreign: ForeignTime, *,
                 lockstep: bool) -> None:
        super().__init__(drives)
        self.simulator = simulator
        self._ft = ft
        self._foreign = foreign
        self._lockstep = lockstep

    def send_sync(self) -> None:
        self.inner.send_sync()
        t0 = time.perf_counter_ns()
        sim = self.simulator
        sim.after_sync()
        # loopback UDP may still be in the kernel's backlog: lockstep must read this step's sample
        if self._lockstep and sim.ft_sent and not self._ft.wait(LOCKSTEP_ANSWER_S):
            no_answer(self.inner.cycle, "the F/T datagram", LOCKSTEP_ANSWER_S)
        self._foreign.ns = time.perf_counter_ns() - t0  # the first of the cycle's simulator time

    def write(self, volts: Sequence[float]) -> None:
        self.inner.write(volts)
        t0 = time.perf_counter_ns()
        self.simulator.after_write()
        self._foreign.ns += time.perf_counter_ns() - t0


class RemoteLockstepDrives(_WrappedDrives):
    """The drives against a simulator process in lockstep: its answer to a SYNC takes real time, waited for."""

    def __init__(self, drives: LegDrives, ft: NetFTSensor, wait_s: float) -> None:
        super().__init__(drives)
        self.write = drives.write  # nothing to add after the RPDOs
        self._ft = ft
        self.wait_s = wait_s

    def send_sync(self) -> None:
        drives, wait_s = self.inner, self.wait_s
        drives.send_sync()
        if not drives.wait_for_feedback(wait_s):
            no_answer(drives.cycle, "every TPDO", wait_s)
        if not self._ft.wait(wait_s):  # sent before the TPDOs
            no_answer(drives.cycle, "the F/T datagram", wait_s)
