"""CiA 402 tables of protocol/cia402.py: statusword decode, controlword commands, transitions, master path."""

import pytest
from canopen.profiles.p402 import State402

from protocol import cia402
from protocol.cia402 import Command, State


@pytest.mark.parametrize(
    "sw, state",
    [
        (0x0000, State.NOT_READY_TO_SWITCH_ON),
        (0x0250, State.SWITCH_ON_DISABLED),
        (0x0670, State.SWITCH_ON_DISABLED),
        (0x0231, State.READY_TO_SWITCH_ON),
        (0x0233, State.SWITCHED_ON),
        (0x0237, State.OPERATION_ENABLED),
        (0x0637, State.OPERATION_ENABLED),
        (0x1237, State.OPERATION_ENABLED),
        (0x0217, State.QUICK_STOP_ACTIVE),
        (0x000F, State.FAULT_REACTION_ACTIVE),
        (0x0238, State.FAULT),
        (0x0638, State.FAULT),
    ],
)
def test_statusword_examples_of_the_spec(sw, state):
    assert cia402.decode_statusword(sw) == state


def test_decode_table_equals_canopen_state402():
    ours = {cia402.STATE_NAMES[s]: (m, v) for m, v, s in cia402.STATUSWORD_DECODE}
    assert ours == State402.SW_MASK


def test_every_reported_state_decodes_to_itself():
    for state, bits in cia402.STATE_STATUSWORD.items():
        if state is State.START:
            continue
        for extra in (0, cia402.SW_VOLTAGE_ENABLED | cia402.SW_REMOTE, 0x3E80 & ~0x6F):
            assert cia402.decode_statusword(bits | extra) == state, (state, hex(bits | extra))


@pytest.mark.parametrize(
    "cw, command",
    [
        (0x0006, Command.SHUTDOWN),
        (0x000E, Command.SHUTDOWN),
        (0x0007, Command.SWITCH_ON),
        (0x000F, Command.ENABLE_OPERATION),
        (0x010F, Command.ENABLE_OPERATION),
        (0x0000, Command.DISABLE_VOLTAGE),
        (0x000D, Command.DISABLE_VOLTAGE),
        (0x0002, Command.QUICK_STOP),
        (0x000B, Command.QUICK_STOP),
        (0x0004, Command.DISABLE_VOLTAGE),
    ],
)
def test_controlword_decode(cw, command):
    assert cia402.decode_command(cw) == command


def test_ops_on_a_cleared_controlword_give_the_typical_words():
    for command, op in cia402.COMMAND_OPS.items():
        assert op.apply(0) == cia402.COMMAND_WORDS[command], command
        # and the drive decodes what the master encodes (fault reset is an edge, not a level)
        if command is not Command.FAULT_RESET:
            decoded = cia402.decode_command(op.apply(0xFFFF & ~0x80))
            same = {Command.SWITCH_ON, Command.DISABLE_OPERATION}
            assert decoded == command or {decoded, command} <= same


def test_ops_keep_unrelated_bits():
    assert cia402.COMMAND_OPS[Command.ENABLE_OPERATION].apply(cia402.CW_HALT) == 0x010F
    assert cia402.COMMAND_OPS[Command.FAULT_RESET].apply(0x000F) == 0x008F


def test_fault_reset_is_an_edge():
    assert cia402.fault_reset_edge(0x0000, 0x0080)
    assert not cia402.fault_reset_edge(0x0080, 0x0080)
    assert not cia402.fault_reset_edge(0x0080, 0x0000)


def test_all_transitions_are_tabled():
    numbers = {t.number for t in cia402.TRANSITIONS.values()}
    numbers |= {cia402.T0_START.number, cia402.T1_SELF_TEST_DONE.number, cia402.T12_QUICK_STOP_DONE.number,
                cia402.T14_FAULT_REACTION_DONE.number, cia402.t13_fault(State.SWITCHED_ON).number}
    assert numbers == set(range(17))
    for (src, _), t in cia402.TRANSITIONS.items():
        assert t.source == src
    assert cia402.TRANSITIONS[(State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION)].condition == "qs_stays"
    assert cia402.quick_stop_stays(6) and not cia402.quick_stop_stays(2)


def _drive_step(state: State, cw: int) -> State:
    """A minimal drive using only the tables (repeats for 3+4 within one cycle)."""
    for _ in range(2):
        t = cia402.TRANSITIONS.get((state, cia402.decode_command(cw)))
        if t is None:
            break
        state = t.target
    return state


@pytest.mark.parametrize("start", [State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON])
@pytest.mark.parametrize("target", [State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
                                    State.OPERATION_ENABLED])
def test_master_path_reaches_every_target(start, target):
    state, cw = start, 0
    for _ in range(5):
        cmd = cia402.next_command(state, target)
        if cmd is Command.NONE:
            break
        cw = cia402.COMMAND_OPS[cmd].apply(cw)
        state = _drive_step(state, cw)
    assert state == target


def test_enable_sequence_words_follow_the_transitions():
    state = State.SWITCH_ON_DISABLED
    seen = []
    for cw in (0x06, 0x07, 0x0F):
        state = _drive_step(state, cw)
        seen.append(state)
    assert seen == [State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED]
    assert _drive_step(State.READY_TO_SWITCH_ON, 0x0F) == State.OPERATION_ENABLED  # 3 + 4
