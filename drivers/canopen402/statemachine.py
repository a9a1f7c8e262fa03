"""CiA 402 drive state machine: statusword decoding and the controlword that moves a drive on.

Pure functions and tables only; both the driver (controller side) and the emulated drive use them.
Statusword masks and controlword values: CiA 402 / protocols.md §2.2-2.3.
"""

from __future__ import annotations

from enum import IntEnum


class State402(IntEnum):
    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7
    UNKNOWN = 8  # a bit pattern no CiA 402 state has


class Target(IntEnum):
    """What the controller wants a drive to do; the controlword follows from it and the state."""

    DISABLED = 0  # disable voltage: amplifier off
    ENABLED = 1  # walk to and hold Operation enabled
    QUICK_STOP = 2  # quick stop, then (option code 2) Switch on disabled


# (mask, value, state), checked in order.
_SW_TABLE = (
    (0x4F, 0x00, State402.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State402.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State402.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State402.SWITCHED_ON),
    (0x6F, 0x27, State402.OPERATION_ENABLED),
    (0x6F, 0x07, State402.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State402.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State402.FAULT),
)


def _classify(low7: int) -> State402:
    for mask, value, state in _SW_TABLE:
        if low7 & mask == value:
            return state
    return State402.UNKNOWN


# Every mask lies inside bits 0-6, so a 128-entry table indexed by sw & 0x7F decodes in one lookup.
_DECODE = tuple(_classify(v) for v in range(128))

# Statusword bit patterns an emulated drive reports per state (bit 5 'quick stop' is active low).
STATUSWORD_BITS = {
    State402.NOT_READY_TO_SWITCH_ON: 0x0000,
    State402.SWITCH_ON_DISABLED: 0x0040,
    State402.READY_TO_SWITCH_ON: 0x0021,
    State402.SWITCHED_ON: 0x0023,
    State402.OPERATION_ENABLED: 0x0027,
    State402.QUICK_STOP_ACTIVE: 0x0007,
    State402.FAULT_REACTION_ACTIVE: 0x000F,
    State402.FAULT: 0x0008,
}
SW_VOLTAGE_ENABLED = 0x0010
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_FOLLOWS_COMMAND = 0x1000  # bit 12 in cyclic modes: the drive follows the command value

# Controlword commands (bits 7,3,2,1,0), the values canopen's BaseNode402 uses.
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_DISABLE_OPERATION = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080


def decode_state(statusword: int) -> State402:
    """The CiA 402 state a statusword reports."""
    return _DECODE[statusword & 0x7F]


# Controlword per (target, state): the next step towards the target. Faults need fault_reset().
_TOWARDS_ENABLED = {
    State402.NOT_READY_TO_SWITCH_ON: CW_DISABLE_VOLTAGE,
    State402.SWITCH_ON_DISABLED: CW_SHUTDOWN,
    State402.READY_TO_SWITCH_ON: CW_SWITCH_ON,
    State402.SWITCHED_ON: CW_ENABLE_OPERATION,
    State402.OPERATION_ENABLED: CW_ENABLE_OPERATION,
    State402.QUICK_STOP_ACTIVE: CW_ENABLE_OPERATION,  # transition 16, only after an explicit enable()
    State402.FAULT_REACTION_ACTIVE: CW_DISABLE_VOLTAGE,
    State402.FAULT: CW_DISABLE_VOLTAGE,
    State402.UNKNOWN: CW_DISABLE_VOLTAGE,
}
_CONTROLWORDS = (
    tuple(CW_DISABLE_VOLTAGE for _ in State402),
    tuple(_TOWARDS_ENABLED[s] for s in State402),
    tuple(CW_QUICK_STOP for _ in State402),
)


def controlword_towards(target: Target, state: State402) -> int:
    """The controlword that takes a drive in `state` one transition closer to `target`."""
    return _CONTROLWORDS[target][state]


def next_state(state: State402, controlword: int, *, powered: bool = True) -> State402:
    """Drive-side CiA 402 FSA: the state after the drive applies `controlword` (fault reset excluded).

    Used by the emulated drive. `powered` is the amplifier's power input: without it a drive cannot
    switch on (transition 3) - real drives refuse with DC link under-voltage.
    """
    if state in (State402.FAULT, State402.FAULT_REACTION_ACTIVE, State402.NOT_READY_TO_SWITCH_ON):
        return state
    if controlword & 0x0002 == 0:  # disable voltage: transitions 7, 9, 10, 12
        return State402.SWITCH_ON_DISABLED
    if controlword & 0x0004 == 0:  # quick stop: 7, 10 from the lower states, 11 from Operation enabled
        if state in (State402.OPERATION_ENABLED, State402.QUICK_STOP_ACTIVE):
            return State402.QUICK_STOP_ACTIVE
        return State402.SWITCH_ON_DISABLED
    low = controlword & 0x000F
    if state == State402.QUICK_STOP_ACTIVE:
        return State402.OPERATION_ENABLED if low == CW_ENABLE_OPERATION else state
    if low & 0x0001 == 0:  # shutdown: transitions 2, 6, 8
        return State402.READY_TO_SWITCH_ON
    if state == State402.SWITCH_ON_DISABLED:
        return state  # switch on / enable need Ready to switch on first
    if not powered:
        return state
    if low == CW_SWITCH_ON:  # 3 (switch on) or 5 (disable operation)
        return State402.SWITCHED_ON
    if low == CW_ENABLE_OPERATION:  # 4 (and 3+4 from Ready to switch on)
        return State402.OPERATION_ENABLED
    return state
