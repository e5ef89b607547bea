"""The pure CiA 402 drive (winch_emulator/drive.py): transitions 0-16, quick stop options, fault reaction,
CSP servo limits and following error, software limits, error bookkeeping."""

import pytest

from protocol import cia402
from protocol import objects as obj
from protocol.cia402 import State
from winch_emulator.drive import Drive402, DriveParams

T = 0.01


def cycle(d: Drive402, cw: int, target: int | None = None) -> int:
    """One bus cycle: RPDO, SYNC, period. Returns the statusword sampled at SYNC."""
    d.receive_rpdo(cw, d.position if target is None else target)
    d.sync()
    sw = d.statusword
    d.advance(T)
    return sw


def enabled(params: DriveParams | None = None, x: float = 100_000.0) -> Drive402:
    d = Drive402(params or DriveParams(), x)
    assert d.request_mode(obj.MODE_CSP) == 0
    for cw in (0x06, 0x07, 0x0F):
        cycle(d, cw)
    assert d.state == State.OPERATION_ENABLED
    return d


def test_power_up_is_transitions_0_and_1():
    d = Drive402(DriveParams(), 5.0)
    assert d.transitions == [0, 1]
    assert d.state == State.SWITCH_ON_DISABLED
    assert cia402.decode_statusword(d.statusword) == State.SWITCH_ON_DISABLED


def test_enable_sequence_and_mode_echo():
    d = Drive402(DriveParams(), 1000.0)
    assert d.request_mode(obj.MODE_CSP) == 0
    assert d.mode_display == 0  # not before the next SYNC
    states = [cia402.decode_statusword(cycle(d, cw)) for cw in (0x06, 0x07, 0x0F)]
    assert states == [State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED]
    assert d.mode_display == obj.MODE_CSP
    assert d.statusword & cia402.SW_FOLLOWS_COMMAND
    assert d.transitions[-3:] == [2, 3, 4]


def test_unsupported_modes_are_refused_in_every_state():
    d = Drive402(DriveParams(), 0.0)
    assert d.request_mode(obj.MODE_PP) == obj.ABORT_VALUE_RANGE
    d = enabled()
    assert d.request_mode(obj.MODE_PP) == obj.ABORT_VALUE_RANGE
    assert d.mode_requested == obj.MODE_CSP


def test_a_mode_change_while_enabled_is_accepted_and_echoed_at_the_next_sync():
    """CiA 402 lets the master switch 0x6060 in OPERATION ENABLED (canopen's BaseNode402 does)."""
    d = enabled()
    assert d.request_mode(obj.MODE_NONE) == 0
    assert d.mode_display == obj.MODE_CSP          # 0x6061 follows only at the next SYNC
    sw = cycle(d, 0x0F)
    assert d.mode_display == obj.MODE_NONE and d.state == State.OPERATION_ENABLED
    assert not sw & cia402.SW_FOLLOWS_COMMAND       # bit 12: no longer follows the CSP target
    assert d.request_mode(obj.MODE_CSP) == 0
    sw = cycle(d, 0x0F)
    assert d.mode_display == obj.MODE_CSP and sw & cia402.SW_FOLLOWS_COMMAND


def test_leaving_csp_while_moving_ramps_down_and_reentering_follows_from_where_it_stands():
    d = enabled(x=0.0)
    target = 0
    for _ in range(60):  # cruise at 10000 counts/s
        target += 100
        cycle(d, 0x0F, target)
    assert d.state == State.OPERATION_ENABLED and d.v > 9_000
    d.request_mode(obj.MODE_NONE)
    for _ in range(40):
        target += 100  # the master keeps streaming targets: a drive out of CSP ignores them
        cycle(d, 0x0F, target)
    assert d.v == 0.0 and d.state == State.OPERATION_ENABLED
    stood = d.x
    d.request_mode(obj.MODE_CSP)
    cycle(d, 0x0F, int(stood) + 100)  # the first CSP target near where it stands: no jump, no fault
    assert abs(d.x - stood) < 100
    for _ in range(20):
        cycle(d, 0x0F, int(stood) + 200)
    assert d.state == State.OPERATION_ENABLED and not d.fe_flag
    assert abs(d.x - (stood + 200)) < 2


@pytest.mark.parametrize("path", [[], [0x06], [0x06, 0x07], [0x06, 0x07, 0x0F, 0x02]])
def test_a_mode_change_is_accepted_in_the_other_states(path):
    d = Drive402(DriveParams(quick_stop_option=6), 0.0)
    d.request_mode(obj.MODE_CSP)
    for cw in path:
        cycle(d, cw)
    assert d.request_mode(obj.MODE_NONE) == 0
    d.sync()
    assert d.mode_display == obj.MODE_NONE


def test_a_mode_change_is_accepted_in_fault():
    d = enabled()
    d.raise_fault(obj.EMCY_OVERCURRENT)
    for _ in range(5):
        cycle(d, 0x0F)
    assert d.state == State.FAULT
    assert d.request_mode(obj.MODE_NONE) == 0


@pytest.mark.parametrize(
    "path, expect",
    [
        ([0x06, 0x07, 0x0F, 0x07], [2, 3, 4, 5]),
        ([0x06, 0x07, 0x06], [2, 3, 6]),
        ([0x06, 0x00], [2, 7]),
        ([0x06, 0x02], [2, 7]),
        ([0x06, 0x07, 0x0F, 0x06], [2, 3, 4, 8]),
        ([0x06, 0x07, 0x0F, 0x00], [2, 3, 4, 9]),
        ([0x06, 0x07, 0x00], [2, 3, 10]),
        ([0x06, 0x07, 0x02], [2, 3, 10]),
        ([0x06, 0x0F], [2, 3, 4]),
    ],
)
def test_commanded_transitions(path, expect):
    d = Drive402(DriveParams(), 0.0)
    d.request_mode(obj.MODE_CSP)
    for cw in path:
        cycle(d, cw)
    assert d.transitions[2:] == expect


def test_quick_stop_option_6_stays_and_16_reenables():
    d = enabled(DriveParams(quick_stop_option=6))
    cycle(d, 0x02)
    assert d.state == State.QUICK_STOP_ACTIVE
    for _ in range(5):
        cycle(d, 0x02)
    assert d.state == State.QUICK_STOP_ACTIVE  # stays after the ramp
    assert cia402.decode_statusword(d.statusword) == State.QUICK_STOP_ACTIVE
    assert not d.statusword & cia402.SW_QUICK_STOP
    cycle(d, 0x0F)
    assert d.state == State.OPERATION_ENABLED and d.transitions[-1] == 16


def test_quick_stop_option_2_ramps_then_switch_on_disabled():
    d = enabled(DriveParams(quick_stop_option=2, quick_stop_decel=10_000.0))
    d.v = 20_000.0  # moving when the quick stop comes
    cycle(d, 0x02)
    assert d.state == State.QUICK_STOP_ACTIVE  # still ramping
    for _ in range(300):
        if d.state != State.QUICK_STOP_ACTIVE:
            break
        cycle(d, 0x02)
    assert d.state == State.SWITCH_ON_DISABLED and d.transitions[-1] == 12
    cycle(d, 0x0F)
    assert d.state == State.SWITCH_ON_DISABLED  # 16 is not possible from here


def test_quick_stop_option_2_refuses_16():
    d = enabled(DriveParams(quick_stop_option=2, quick_stop_decel=100.0))
    d.v = 5_000.0
    cycle(d, 0x02)
    assert d.state == State.QUICK_STOP_ACTIVE
    cycle(d, 0x0F)
    assert d.state == State.QUICK_STOP_ACTIVE


def test_disable_voltage_from_quick_stop_is_12():
    d = enabled(DriveParams(quick_stop_option=6))
    cycle(d, 0x02)
    cycle(d, 0x00)
    assert d.state == State.SWITCH_ON_DISABLED and d.transitions[-1] == 12


def ramp(d: Drive402, speed: float, accel: float, cycles: int) -> list[int]:
    """Targets of a ramp to ``speed`` counts/s at ``accel`` counts/s^2, one per cycle; returns the
    following errors 0x60F4 sampled at the end of each period (stops at the first fault)."""
    x0, s, v = d.x, 0.0, 0.0
    fe = []
    for _ in range(cycles):
        v = min(speed, v + accel * T)
        s += v * T
        cycle(d, 0x0F, int(round(x0 + s)))
        fe.append(d.following_error)
        if d.state != State.OPERATION_ENABLED:
            break
    return fe


def test_csp_interpolates_with_feedforward_no_lag_at_constant_speed():
    # A slow loop (tau 50 ms): without velocity feedforward it would lag v tau = 1000 counts.
    p = DriveParams(max_speed=100_000.0, max_accel=200_000.0, servo_time_constant_s=0.05,
                    following_error_window=2000)
    d = enabled(p, 0.0)
    fe = ramp(d, 20_000.0, 20_000.0, 200)  # 1 s of acceleration, 1 s at constant speed
    assert d.state == State.OPERATION_ENABLED
    assert max(abs(e) for e in fe[-80:]) <= 1  # constant speed: the following error vanishes
    assert max(abs(e) for e in fe) <= 20       # within the limits it stays tiny throughout
    # the demand is interpolated over the period: half way, 0x6062 is half way between the targets
    x = d.x
    d.receive_rpdo(0x0F, d.target + 200)
    d.sync()
    d.advance(T / 2)
    assert d.position_demand == pytest.approx(d.target - 100, abs=1)
    assert d.x == pytest.approx(x + 100, abs=2)


def test_csp_reaches_each_target_at_the_end_of_its_period():
    d = enabled(DriveParams(max_speed=100_000.0, max_accel=1e9), 0.0)
    ramp(d, 10_000.0, 1e9, 20)
    assert abs(d.x - d.target) <= 1.0


def test_csp_respects_speed_limit():
    p = DriveParams(max_speed=10_000.0, max_accel=1e9, following_error_window=0xFFFFFFFF)
    d2 = enabled(p, 0.0)
    for _ in range(10):
        cycle(d2, 0x0F, 1_000_000)
    # ten periods at most 10000 counts/s: at most 1000 counts moved
    assert 0 < d2.x <= 10_000.0 * 10 * T + 1e-6
    assert max(abs(d2.v), 0) <= 10_000.0 + 1e-6


def test_target_stream_beyond_the_speed_limit_lags_and_trips_the_following_error():
    p = DriveParams(max_speed=10_000.0, max_accel=1e9, following_error_window=1000, following_error_timeout_ms=20)
    ok = enabled(p, 0.0)
    fe = ramp(ok, 9_500.0, 1e9, 300)
    assert ok.state == State.OPERATION_ENABLED and max(abs(e) for e in fe[5:]) <= 1
    d = enabled(p, 0.0)
    d.take_emcy()
    fe = ramp(d, 12_000.0, 1e9, 300)
    # 2000 counts/s too fast: the lag grows by 20 counts per cycle, the 1000-count window trips
    assert d.state in (State.FAULT_REACTION_ACTIVE, State.FAULT)
    assert 40 <= len(fe) <= 60 and fe[-1] > 1000
    assert d.statusword & cia402.SW_FOLLOWING_ERROR
    assert obj.EMCY_FOLLOWING_ERROR in [c for c, _ in d.take_emcy()]


def test_target_stream_beyond_the_acceleration_limit_lags_and_trips():
    p = DriveParams(max_speed=1e9, max_accel=50_000.0, following_error_window=1000)
    ok = enabled(p, 0.0)
    fe = ramp(ok, 40_000.0, 25_000.0, 200)
    assert ok.state == State.OPERATION_ENABLED and max(abs(e) for e in fe) <= 100
    d = enabled(p, 0.0)
    fe = ramp(d, 1e9, 500_000.0, 200)  # ten times the drive's acceleration
    assert d.state in (State.FAULT_REACTION_ACTIVE, State.FAULT) and fe[-1] > 1000


def test_acceleration_limit():
    p = DriveParams(max_speed=1e9, max_accel=50_000.0, following_error_window=0)
    d = enabled(p, 0.0)
    cycle(d, 0x0F, 10_000_000)
    assert d.v <= 50_000.0 * T + 1e-6


def test_following_error_jump_gives_8611_and_fault_then_reset():
    d = enabled(DriveParams(following_error_window=2000, following_error_timeout_ms=20, fault_reaction_cycles=2), 100_000.0)
    d.take_emcy()
    sw = []
    for _ in range(8):
        sw.append(cycle(d, 0x0F, 200_000))
    assert d.state == State.FAULT
    assert (obj.EMCY_FOLLOWING_ERROR, obj.ERR_REG_GENERIC | obj.ERR_REG_PROFILE) in d.take_emcy()
    states = [cia402.decode_statusword(s) for s in sw]
    assert State.FAULT_REACTION_ACTIVE in states
    assert d.statusword & cia402.SW_FOLLOWING_ERROR
    assert d.error_code == obj.EMCY_FOLLOWING_ERROR and d.error_register & obj.ERR_REG_PROFILE
    assert d.history[0] == obj.EMCY_FOLLOWING_ERROR
    cycle(d, 0x0F)
    assert d.state == State.FAULT  # no edge, no reset
    d.take_emcy()
    sw = cycle(d, 0x8F)  # the ros2_canopen trace: bits 0-3 kept, bit 7 rising
    assert cia402.decode_statusword(sw) == State.SWITCH_ON_DISABLED
    assert not sw & cia402.SW_FOLLOWING_ERROR
    assert d.take_emcy() == [(0, 0)]


def test_fault_reset_needs_a_rising_edge():
    d = enabled()
    d.raise_fault(0x2310)
    for _ in range(4):
        cycle(d, 0x0F)
    assert d.state == State.FAULT
    d.take_emcy()
    cycle(d, 0x80)
    assert d.state == State.SWITCH_ON_DISABLED and d.transitions[-1] == 15
    assert d.take_emcy() == [(0, 0)]
    assert d.error_register == 0 and d.error_code == 0
    d.raise_fault(0x2310)
    for _ in range(4):
        cycle(d, 0x80)  # bit 7 already high: no edge
    assert d.state == State.FAULT
    cycle(d, 0x00)
    cycle(d, 0x80)
    assert d.state == State.SWITCH_ON_DISABLED


def test_fault_reaction_lasts_the_configured_cycles():
    for n in (0, 1, 3):
        d = enabled(DriveParams(fault_reaction_cycles=n))
        d.raise_fault(0x7121)
        seen = 0
        while d.state == State.FAULT_REACTION_ACTIVE:
            seen += 1
            cycle(d, 0x0F)
        assert seen == n + 1 and d.state == State.FAULT


def test_target_outside_software_limits_is_ignored_with_8612():
    d = enabled(DriveParams(position_limit_min=0, position_limit_max=500_000), 100_000.0)
    d.take_emcy()
    cycle(d, 0x0F, -5)
    assert d.target == 100_000 and d.counters.reference_limit == 1
    assert d.statusword & cia402.SW_INTERNAL_LIMIT and d.statusword & cia402.SW_WARNING
    assert d.take_emcy()[0][0] == obj.EMCY_REFERENCE_LIMIT
    assert d.state == State.OPERATION_ENABLED
    cycle(d, 0x0F, 100_010)
    assert d.take_emcy() == [(0, 0)] and not d.statusword & cia402.SW_INTERNAL_LIMIT


def test_abort_connection_options():
    for option, state in ((0, State.OPERATION_ENABLED), (1, State.FAULT_REACTION_ACTIVE),
                          (2, State.SWITCH_ON_DISABLED), (3, State.QUICK_STOP_ACTIVE)):
        d = enabled(DriveParams(abort_connection_option=option, quick_stop_option=6))
        d.abort_connection(obj.EMCY_HEARTBEAT)
        assert d.state == state, option
        assert obj.EMCY_HEARTBEAT in d.errors


def test_pdo_length_error_is_a_warning_cleared_by_a_good_pdo():
    d = enabled()
    d.take_emcy()
    d.pdo_length_error()
    assert d.take_emcy() == [(obj.EMCY_PDO_LENGTH, obj.ERR_REG_GENERIC | obj.ERR_REG_COMMUNICATION)]
    assert d.state == State.OPERATION_ENABLED and d.consistent() == ""
    cycle(d, 0x0F)
    assert d.take_emcy() == [(0, 0)]


def test_reset_application_keeps_position():
    d = enabled()
    cycle(d, 0x0F, d.position + 100)
    x = d.x
    d.raise_fault(0x2310)
    d.reset_application()
    assert d.state == State.SWITCH_ON_DISABLED and d.x == x and not d.errors and d.mode_display == 0
