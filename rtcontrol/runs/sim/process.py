"""The simulator as a process of its own (`hil-sim serve`): spawning it, its configs, the vcan check."""

from hil_sim.spawn import VCAN_CHANNELS, SimulatorChild, fifo_permitted, fifo_preexec, local_config, vcan_missing

__all__ = ["VCAN_CHANNELS", "SimulatorChild", "fifo_permitted", "fifo_preexec", "local_config", "vcan_missing"]
