"""The simulator's benches as `rtcontrol bench` runs them: the plant, and each driver against its emulator.

Each function imports its bench when called (function-local on purpose): rtcontrol.lab.bench
imports every part lazily, so one part's slow import does not land in another part's time.
"""

from __future__ import annotations


def plant() -> dict[str, float]:
    """HIL plant: lockstep 1 kHz, 5 kHz physics, real-time factor."""
    from hil_sim.plant_bench import bench  # lazily, see the module docstring

    return bench()


def can() -> dict[str, float]:
    """CAN leg drives' cycle on the inproc bus (and python-can virtual), against the emulated drives."""
    from hil_sim.benches.can import bench  # lazily, see the module docstring

    return bench()


def netft() -> dict[str, float]:
    """Net F/T sample read, transform and filter, against the sensor emulator."""
    from hil_sim.benches.netft import bench  # lazily, see the module docstring

    return bench()


def estop() -> dict[str, float]:
    """E-stop board poll over a pty."""
    from hil_sim.benches.estop import bench  # lazily, see the module docstring

    return bench()


def haptic() -> dict[str, float]:
    """Haptic bridge poll, mapping and force feedback over a pty."""
    from hil_sim.benches.haptic import bench  # lazily, see the module docstring

    return bench()
