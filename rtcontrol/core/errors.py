"""One exception tree for the whole project (python-can style): catch RtControlError for all."""

from __future__ import annotations


class RtControlError(Exception):
    """Base of every error rtcontrol raises on purpose."""


class ConfigError(RtControlError, ValueError):
    """A configuration file is missing a key, has a wrong type or an out-of-range value.

    The message always names the file, the dotted key and the offending value.
    """

    def __init__(self, file: str, key: str, problem: str, value: object = None) -> None:
        self.file = file
        self.key = key
        self.problem = problem
        self.value = value
        shown = "" if value is None else f" (got {value!r})"
        super().__init__(f"{file}: {key}: {problem}{shown}")


class KinematicsError(RtControlError):
    """Forward kinematics did not converge (or the pose is unreachable)."""

    def __init__(self, message: str, iterations: int = 0, residual: float = float("nan")) -> None:
        self.iterations = iterations
        self.residual = residual
        super().__init__(message)


class DriverError(RtControlError):
    """A hardware driver failed (base of the device-specific errors)."""


class DeviceTimeout(DriverError):
    """A device did not answer within its deadline."""


class ProtocolError(DriverError):
    """A frame/datagram on the wire could not be understood."""
