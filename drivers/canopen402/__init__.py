"""CANopen CiA 402 leg drives over python-can: start-up with `canopen`, a lean 1 kHz cyclic path."""

from drivers.canopen402.config import CanConfig, load_can_config
from drivers.canopen402.driver import DriveEvent, DriveEventKind, DriveHealth, DriveStartError, LegDrives, LegFeedback
from drivers.canopen402.statemachine import State402, Target

__all__ = [
    "CanConfig", "DriveEvent", "DriveHealth", "DriveStartError", "DriveEventKind", "LegDrives", "LegFeedback",
    "State402", "Target", "load_can_config",
]  # fmt: skip
