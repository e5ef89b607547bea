"""CiA 402 power state machine as tables: states, statusword decode, controlword commands, transitions.

Both sides use these tables: the emulated drive decodes a controlword into a :class:`Command` and
looks up ``TRANSITIONS[(state, command)]``; the master (controller) decodes the cached statusword
with :func:`decode_statusword`, picks the next command towards a target state from
``NEXT_COMMAND[(state, target)]`` and applies its ``Op(set_mask, reset_mask)`` to the cached
controlword (ros2_canopen canopen_402_driver/src/command.cpp style). can-protocol.md 1.4-1.6.

No nested ifs: a transition is a table row; conditional transitions (12 and 16 depend on the quick
stop option 0x605A) are marked in :data:`TRANSITIONS` and resolved by :func:`quick_stop_stays`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class State(IntEnum):
    """The eight states of the CiA 402 power state machine (plus START, before transition 0)."""

    START = -1
    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


STATE_NAMES = {
    State.START: "START",
    State.NOT_READY_TO_SWITCH_ON: "NOT READY TO SWITCH ON",
    State.SWITCH_ON_DISABLED: "SWITCH ON DISABLED",
    State.READY_TO_SWITCH_ON: "READY TO SWITCH ON",
    State.SWITCHED_ON: "SWITCHED ON",
    State.OPERATION_ENABLED: "OPERATION ENABLED",
    State.QUICK_STOP_ACTIVE: "QUICK STOP ACTIVE",
    State.FAULT_REACTION_ACTIVE: "FAULT REACTION ACTIVE",
    State.FAULT: "FAULT",
}

# --- Controlword bits (0x6040) ---------------------------------------------------------------------
CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2  # active low: 0 = quick stop
CW_ENABLE_OPERATION = 1 << 3
CW_FAULT_RESET = 1 << 7  # acts on the rising edge
CW_HALT = 1 << 8

# --- Statusword bits (0x6041) -----------------------------------------------------------------------
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # active low: 0 = quick stop active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWS_COMMAND = 1 << 12  # CSP/CSV/CST: drive follows the command value
SW_FOLLOWING_ERROR = 1 << 13  # CSP: following error

# State decode, (mask, value, state); identical to canopen State402.SW_MASK and ros2_canopen.
STATUSWORD_DECODE: tuple[tuple[int, int, State], ...] = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

# The state bits a drive reports (bits 0-3, 5, 6); bit 5 (quick stop, active low) is 1 except in
# QUICK STOP ACTIVE. Voltage enabled (bit 4) and remote (bit 9) are added by the drive.
STATE_STATUSWORD: dict[State, int] = {
    State.START: 0x00,
    State.NOT_READY_TO_SWITCH_ON: 0x00,
    State.SWITCH_ON_DISABLED: 0x40 | SW_QUICK_STOP,
    State.READY_TO_SWITCH_ON: 0x21,
    State.SWITCHED_ON: 0x23,
    State.OPERATION_ENABLED: 0x27,
    State.QUICK_STOP_ACTIVE: 0x07,
    State.FAULT_REACTION_ACTIVE: 0x0F | SW_QUICK_STOP,
    State.FAULT: 0x08 | SW_QUICK_STOP,
}


def decode_statusword(statusword: int) -> State:
    """The power state a statusword reports; NOT READY TO SWITCH ON for any pattern that fits no row."""
    sw = int(statusword) & 0xFFFF
    for mask, value, state in STATUSWORD_DECODE:
        if sw & mask == value:
            return state
    return State.NOT_READY_TO_SWITCH_ON


# --- Commands ---------------------------------------------------------------------------------------
class Command(IntEnum):
    """Device control commands (can-protocol.md 1.4). SWITCH_ON and DISABLE_OPERATION share a bit pattern."""

    NONE = 0
    SHUTDOWN = 1
    SWITCH_ON = 2
    DISABLE_OPERATION = 3
    ENABLE_OPERATION = 4  # also "switch on + enable operation" from READY TO SWITCH ON (3 + 4)
    DISABLE_VOLTAGE = 5
    QUICK_STOP = 6
    FAULT_RESET = 7


@dataclass(frozen=True)
class Op:
    """A controlword edit: ``cw' = (cw | set_mask) & ~reset_mask``."""

    set_mask: int
    reset_mask: int

    def apply(self, controlword: int) -> int:
        return ((int(controlword) | self.set_mask) & ~self.reset_mask) & 0xFFFF


_QS, _EV, _SO, _EO, _FR = CW_QUICK_STOP, CW_ENABLE_VOLTAGE, CW_SWITCH_ON, CW_ENABLE_OPERATION, CW_FAULT_RESET

# ros2_canopen's Command402 table (command.cpp), the master's edits of its cached controlword.
COMMAND_OPS: dict[Command, Op] = {
    Command.SHUTDOWN: Op(_QS | _EV, _FR | _SO),
    Command.SWITCH_ON: Op(_QS | _EV | _SO, _FR | _EO),
    Command.DISABLE_OPERATION: Op(_QS | _EV | _SO, _FR | _EO),
    Command.ENABLE_OPERATION: Op(_QS | _EV | _SO | _EO, _FR),
    Command.DISABLE_VOLTAGE: Op(0, _FR | _EV),
    Command.QUICK_STOP: Op(_EV, _FR | _QS),
    Command.FAULT_RESET: Op(_FR, 0),
}

# Typical controlword values (bits 0-3 and 7 only).
COMMAND_WORDS: dict[Command, int] = {
    Command.SHUTDOWN: 0x0006,
    Command.SWITCH_ON: 0x0007,
    Command.DISABLE_OPERATION: 0x0007,
    Command.ENABLE_OPERATION: 0x000F,
    Command.DISABLE_VOLTAGE: 0x0000,
    Command.QUICK_STOP: 0x0002,
    Command.FAULT_RESET: 0x0080,
}

# Drive-side decode of bits 0-3 (bit 7 is handled as an edge): (mask, value, command), first match wins,
# in the priority order of the CiA 402 command table.
CONTROLWORD_DECODE: tuple[tuple[int, int, Command], ...] = (
    (CW_ENABLE_VOLTAGE, 0x0000, Command.DISABLE_VOLTAGE),  # x x 0 x
    (CW_QUICK_STOP | CW_ENABLE_VOLTAGE, CW_ENABLE_VOLTAGE, Command.QUICK_STOP),  # x 0 1 x
    (0x07, 0x06, Command.SHUTDOWN),  # x 1 1 0
    (0x0F, 0x07, Command.SWITCH_ON),  # 0 1 1 1 (= disable operation in OPERATION ENABLED)
    (0x0F, 0x0F, Command.ENABLE_OPERATION),  # 1 1 1 1
)


def decode_command(controlword: int) -> Command:
    """The command bits 0-3 of a controlword encode (the fault-reset edge is not a level command)."""
    cw = int(controlword) & 0xFFFF
    for mask, value, command in CONTROLWORD_DECODE:
        if cw & mask == value:
            return command
    return Command.NONE


def fault_reset_edge(previous_controlword: int, controlword: int) -> bool:
    """True on a 0 -> 1 edge of bit 7."""
    return not (previous_controlword & CW_FAULT_RESET) and bool(controlword & CW_FAULT_RESET)


# --- Transitions ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Transition:
    number: int
    source: State
    target: State
    # "" unconditional; "qs_stays": only when 0x605A is 5..8 (16); "auto": internal event, not a command.
    condition: str = ""


_S = State
# Commanded transitions: (state, command) -> Transition. Decoded SWITCH_ON in OPERATION ENABLED is 5.
TRANSITIONS: dict[tuple[State, Command], Transition] = {
    (_S.SWITCH_ON_DISABLED, Command.SHUTDOWN): Transition(2, _S.SWITCH_ON_DISABLED, _S.READY_TO_SWITCH_ON),
    (_S.READY_TO_SWITCH_ON, Command.SWITCH_ON): Transition(3, _S.READY_TO_SWITCH_ON, _S.SWITCHED_ON),
    # 0x0F from READY TO SWITCH ON is "switch on + enable operation": 3, then 4 in the same cycle.
    (_S.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): Transition(3, _S.READY_TO_SWITCH_ON, _S.SWITCHED_ON),
    (_S.SWITCHED_ON, Command.ENABLE_OPERATION): Transition(4, _S.SWITCHED_ON, _S.OPERATION_ENABLED),
    (_S.OPERATION_ENABLED, Command.SWITCH_ON): Transition(5, _S.OPERATION_ENABLED, _S.SWITCHED_ON),
    (_S.OPERATION_ENABLED, Command.DISABLE_OPERATION): Transition(5, _S.OPERATION_ENABLED, _S.SWITCHED_ON),
    (_S.SWITCHED_ON, Command.SHUTDOWN): Transition(6, _S.SWITCHED_ON, _S.READY_TO_SWITCH_ON),
    (_S.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): Transition(7, _S.READY_TO_SWITCH_ON, _S.SWITCH_ON_DISABLED),
    (_S.READY_TO_SWITCH_ON, Command.QUICK_STOP): Transition(7, _S.READY_TO_SWITCH_ON, _S.SWITCH_ON_DISABLED),
    (_S.OPERATION_ENABLED, Command.SHUTDOWN): Transition(8, _S.OPERATION_ENABLED, _S.READY_TO_SWITCH_ON),
    (_S.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): Transition(9, _S.OPERATION_ENABLED, _S.SWITCH_ON_DISABLED),
    (_S.SWITCHED_ON, Command.DISABLE_VOLTAGE): Transition(10, _S.SWITCHED_ON, _S.SWITCH_ON_DISABLED),
    (_S.SWITCHED_ON, Command.QUICK_STOP): Transition(10, _S.SWITCHED_ON, _S.SWITCH_ON_DISABLED),
    (_S.OPERATION_ENABLED, Command.QUICK_STOP): Transition(11, _S.OPERATION_ENABLED, _S.QUICK_STOP_ACTIVE),
    (_S.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): Transition(12, _S.QUICK_STOP_ACTIVE, _S.SWITCH_ON_DISABLED),
    (_S.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): Transition(
        16, _S.QUICK_STOP_ACTIVE, _S.OPERATION_ENABLED, "qs_stays"
    ),
    (_S.FAULT, Command.FAULT_RESET): Transition(15, _S.FAULT, _S.SWITCH_ON_DISABLED),
}

# Internal (automatic) transitions, by number.
T0_START = Transition(0, _S.START, _S.NOT_READY_TO_SWITCH_ON, "auto")
T1_SELF_TEST_DONE = Transition(1, _S.NOT_READY_TO_SWITCH_ON, _S.SWITCH_ON_DISABLED, "auto")
T12_QUICK_STOP_DONE = Transition(12, _S.QUICK_STOP_ACTIVE, _S.SWITCH_ON_DISABLED, "auto")
T14_FAULT_REACTION_DONE = Transition(14, _S.FAULT_REACTION_ACTIVE, _S.FAULT, "auto")
# 13 leaves every state except FAULT REACTION ACTIVE and FAULT (and START).
FAULT_TRANSITION_SOURCES = frozenset(
    {
        _S.NOT_READY_TO_SWITCH_ON,
        _S.SWITCH_ON_DISABLED,
        _S.READY_TO_SWITCH_ON,
        _S.SWITCHED_ON,
        _S.OPERATION_ENABLED,
        _S.QUICK_STOP_ACTIVE,
    }
)


def t13_fault(source: State) -> Transition:
    """Transition 13 (fault detected) from ``source``."""
    return Transition(13, source, _S.FAULT_REACTION_ACTIVE, "auto")


def quick_stop_stays(quick_stop_option: int) -> bool:
    """True when 0x605A keeps the drive in QUICK STOP ACTIVE after the ramp (5..8), enabling transition 16."""
    return 5 <= int(quick_stop_option) <= 8


# States in which the power stage is on and the motor is controlled (the brake is open).
POWERED_STATES = frozenset({_S.OPERATION_ENABLED, _S.QUICK_STOP_ACTIVE, _S.FAULT_REACTION_ACTIVE})
# States in which a mode change (0x6060) is accepted (rauc-lab/being; can-protocol.md 1.6).
MODE_CHANGE_STATES = frozenset(
    {_S.NOT_READY_TO_SWITCH_ON, _S.SWITCH_ON_DISABLED, _S.READY_TO_SWITCH_ON, _S.SWITCHED_ON, _S.FAULT}
)

# --- Master side: the next command on the way from a state to a target state -------------------------
# Targets a master asks for: SWITCH_ON_DISABLED, READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED,
# QUICK_STOP_ACTIVE. Command.NONE = already there, or wait (an automatic transition is running).
_TARGETS = (
    _S.SWITCH_ON_DISABLED,
    _S.READY_TO_SWITCH_ON,
    _S.SWITCHED_ON,
    _S.OPERATION_ENABLED,
    _S.QUICK_STOP_ACTIVE,
)
_NEXT: dict[State, dict[State, Command]] = {
    _S.SWITCH_ON_DISABLED: {
        _S.SWITCH_ON_DISABLED: Command.NONE,
        _S.READY_TO_SWITCH_ON: Command.SHUTDOWN,
        _S.SWITCHED_ON: Command.SHUTDOWN,
        _S.OPERATION_ENABLED: Command.SHUTDOWN,
        _S.QUICK_STOP_ACTIVE: Command.NONE,
    },
    _S.READY_TO_SWITCH_ON: {
        _S.SWITCH_ON_DISABLED: Command.DISABLE_VOLTAGE,
        _S.READY_TO_SWITCH_ON: Command.NONE,
        _S.SWITCHED_ON: Command.SWITCH_ON,
        _S.OPERATION_ENABLED: Command.SWITCH_ON,
        _S.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
    },
    _S.SWITCHED_ON: {
        _S.SWITCH_ON_DISABLED: Command.DISABLE_VOLTAGE,
        _S.READY_TO_SWITCH_ON: Command.SHUTDOWN,
        _S.SWITCHED_ON: Command.NONE,
        _S.OPERATION_ENABLED: Command.ENABLE_OPERATION,
        _S.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
    },
    _S.OPERATION_ENABLED: {
        _S.SWITCH_ON_DISABLED: Command.DISABLE_VOLTAGE,
        _S.READY_TO_SWITCH_ON: Command.SHUTDOWN,
        _S.SWITCHED_ON: Command.DISABLE_OPERATION,
        _S.OPERATION_ENABLED: Command.NONE,
        _S.QUICK_STOP_ACTIVE: Command.QUICK_STOP,
    },
    _S.QUICK_STOP_ACTIVE: {
        _S.SWITCH_ON_DISABLED: Command.DISABLE_VOLTAGE,
        _S.READY_TO_SWITCH_ON: Command.DISABLE_VOLTAGE,
        _S.SWITCHED_ON: Command.DISABLE_VOLTAGE,
        # Valid only with 0x605A in 5..8; otherwise the drive leaves QSA by itself (transition 12).
        _S.OPERATION_ENABLED: Command.ENABLE_OPERATION,
        _S.QUICK_STOP_ACTIVE: Command.NONE,
    },
    _S.FAULT: {t: Command.FAULT_RESET for t in _TARGETS},
    _S.FAULT_REACTION_ACTIVE: {t: Command.NONE for t in _TARGETS},
    _S.NOT_READY_TO_SWITCH_ON: {t: Command.NONE for t in _TARGETS},
}
NEXT_COMMAND: dict[tuple[State, State], Command] = {
    (src, dst): cmd for src, row in _NEXT.items() for dst, cmd in row.items()
}


def next_command(current: State, target: State) -> Command:
    """The one command a master sends this cycle to move from ``current`` towards ``target``.

    FAULT -> FAULT_RESET: the master must send it with bit 7 cleared first (one cycle) and set the
    next cycle, so the drive sees a rising edge (ros2_canopen Motor402::handleWrite).
    """
    return NEXT_COMMAND.get((current, target), Command.NONE)
