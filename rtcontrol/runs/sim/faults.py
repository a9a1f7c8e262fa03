"""Fault injection of the simulator, as runs and drills use it: the experiment's `faults:` schema and schedule.

The schema (Fault, load_faults) comes from the light hil_sim.fault_schema, so loading a Setup validates an
experiment's faults without importing the plant and the emulators. The injector's names (FaultInjector, Fired,
schedule_experiment_faults) are imported from hil_sim.faults on first use, for the same reason.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from hil_sim.fault_schema import Fault, load_faults

if TYPE_CHECKING:
    from hil_sim.faults import FaultInjector, Fired, schedule_experiment_faults

__all__ = ["Fault", "FaultInjector", "Fired", "load_faults", "schedule_experiment_faults"]
_INJECTOR = frozenset({"FaultInjector", "Fired", "schedule_experiment_faults"})


def __getattr__(name: str) -> Any:  # noqa: ANN401 - the injector's names, imported when first asked for
    if name in _INJECTOR:
        from hil_sim import faults  # the plant and the emulators: only for runs that inject faults

        return getattr(faults, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
