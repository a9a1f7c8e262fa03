"""Every test module here needs SocketCAN vcan0..2: skipped without it, failed with RTCONTROL_VCAN=1."""

from vcan_presence import vcan_present  # noqa: F401 - autouse, once per module
