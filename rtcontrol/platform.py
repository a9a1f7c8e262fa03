"""Public name of the platform model (DESIGN.md): `from rtcontrol.platform import Platform`."""

from rtcontrol.model.platform import ForwardTracker, Platform

__all__ = ["ForwardTracker", "Platform"]
