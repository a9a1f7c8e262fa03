"""Precompiled struct codecs and COB-IDs of the leg drives' CANopen frames (CiA 301 predefined set).

All CANopen payloads are little-endian. The PDO layouts are the ones the driver maps at start-up
(docs/can.md): RPDO1 = controlword 0x6040 (U16) + target voltage 0x2010 (I16, mV);
TPDO1 = statusword 0x6041 (U16) + position actual 0x6064 (I32, counts) + velocity actual 0x2011
(I16, VELOCITY_UNIT_COUNTS_PER_S counts/s per unit).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

# Predefined connection set (CiA 301 §7.3.5): function code + node id.
COB_NMT = 0x000
COB_SYNC = 0x080
COB_EMCY = 0x080
COB_TPDO1 = 0x180
COB_RPDO1 = 0x200
COB_SDO_TX = 0x580  # server -> client
COB_SDO_RX = 0x600  # client -> server
COB_HEARTBEAT = 0x700

# NMT commands (CiA 301) and the states a heartbeat reports.
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
NMT_STATE_BOOTUP = 0x00
NMT_STATE_STOPPED = 0x04
NMT_STATE_OPERATIONAL = 0x05
NMT_STATE_PRE_OPERATIONAL = 0x7F

# Manufacturer-specific objects of config/leg_drive.eds.
OBJ_TARGET_VOLTAGE = 0x2010  # INTEGER16, mV, applied in mode MODE_VOLTAGE
OBJ_VELOCITY_ACTUAL_16 = 0x2011  # INTEGER16, VELOCITY_UNIT_COUNTS_PER_S counts/s per unit
MODE_VOLTAGE = -1  # 0x6060 manufacturer-specific "voltage mode"
# 16 counts/s per unit: +-32767 covers +-524 272 counts/s = +-256 mm/s with 2 mm / 4096 counts, above
# the motor's no-load speed (24 V / Kb 0.0302 V s/rad = 253 mm/s). Resolution 7.8 um/s.
VELOCITY_UNIT_COUNTS_PER_S = 16

TPDO1_DLC = 8
RPDO1_DLC = 4
EMCY_DLC = 8
HEARTBEAT_DLC = 1
NMT_DLC = 2

TPDO1 = struct.Struct("<Hih")  # statusword, position counts, velocity (16 counts/s)
RPDO1 = struct.Struct("<Hh")  # controlword, target voltage mV
EMCY = struct.Struct("<HB5s")  # error code, error register 0x1001, manufacturer data
NMT = struct.Struct("<BB")  # command, node id (0 = all)
HEARTBEAT = struct.Struct("<B")  # NMT state (bit 7 toggle only in node guarding)

# The PDO mapping entries (index << 16 | sub << 8 | bits) the driver writes and the emulator expects.
RPDO1_MAPPING = (0x60400010, (OBJ_TARGET_VOLTAGE << 16) | 0x10)
TPDO1_MAPPING = (0x60410010, 0x60640020, (OBJ_VELOCITY_ACTUAL_16 << 16) | 0x10)

INT16_MIN = -32768
INT16_MAX = 32767


class Emcy(NamedTuple):
    """One decoded emergency frame (CiA 301 §7.2.7)."""

    code: int
    register: int
    data: bytes

    @property
    def is_reset(self) -> bool:
        """Code 0x00xx: 'error reset or no error'."""
        return self.code & 0xFF00 == 0


def decode_emcy(data: bytes | bytearray) -> Emcy:
    code, register, extra = EMCY.unpack(data)
    return Emcy(code, register, extra)


def encode_emcy(code: int, register: int, extra: bytes = b"") -> bytes:
    return EMCY.pack(code, register, extra.ljust(5, b"\0")[:5])


# CiA 301 emergency error code classes (upper byte / nibble) and a few specific codes we use.
EMCY_CLASSES = (
    (0xFF00, 0x0000, "error reset / no error"),
    (0xF000, 0x1000, "generic error"),
    (0xF000, 0x2000, "current"),
    (0xF000, 0x3000, "voltage"),
    (0xF000, 0x4000, "temperature"),
    (0xFF00, 0x5000, "device hardware"),
    (0xF000, 0x6000, "device software"),
    (0xFF00, 0x7000, "additional modules"),
    (0xF000, 0x8000, "monitoring"),
    (0xFF00, 0x9000, "external error"),
    (0xFF00, 0xF000, "additional functions"),
    (0xFF00, 0xFF00, "device specific"),
)
EMCY_OVERCURRENT = 0x2310  # continuous over-current
EMCY_UNDERVOLTAGE = 0x3220  # DC link under-voltage: amplifier power cut
EMCY_OVERTEMPERATURE = 0x4310  # drive temperature
EMCY_HEARTBEAT = 0x8130  # life guard / heartbeat error
EMCY_PDO_LENGTH = 0x8210  # PDO not processed due to length error
EMCY_NAMES = {
    EMCY_OVERCURRENT: "continuous over-current",
    EMCY_UNDERVOLTAGE: "DC link under-voltage",
    EMCY_OVERTEMPERATURE: "drive over-temperature",
    EMCY_HEARTBEAT: "heartbeat / life guard error",
    EMCY_PDO_LENGTH: "PDO length error",
}


def describe_emcy(code: int) -> str:
    """A human name for an EMCY code: the specific name if known, else its CiA 301 class."""
    if code in EMCY_NAMES:
        return EMCY_NAMES[code]
    for mask, value, name in EMCY_CLASSES:
        if code & mask == value:
            return name
    return "unknown"


def error_register_for(code: int) -> int:
    """Error register 0x1001 bits for an EMCY code: bit 0 generic plus the class bit."""
    if code & 0xFF00 == 0:
        return 0
    cls = code & 0xF000
    bit = {0x2000: 0x02, 0x3000: 0x04, 0x4000: 0x08, 0x8000: 0x10}.get(cls, 0)
    if code & 0xFF00 == 0xFF00:
        bit = 0x80
    return 0x01 | bit
