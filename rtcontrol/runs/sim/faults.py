"""Fault injection of the simulator, as runs and drills use it: the experiment's `faults:` schema and schedule."""

from hil_sim.faults import Fault, FaultInjector, Fired, load_faults, schedule_experiment_faults

__all__ = ["Fault", "FaultInjector", "Fired", "load_faults", "schedule_experiment_faults"]
