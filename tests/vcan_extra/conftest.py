"""The by-hand VM tests need SocketCAN vcan0..2 as tests/vcan does: the same check (tests/vcan/vcan_presence.py)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "vcan"))
from vcan_presence import vcan_present  # noqa: E402, F401 - autouse, once per module
