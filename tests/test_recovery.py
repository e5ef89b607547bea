"""The cable-break recovery mode's parts (controller/loop/recovery.py, supervision.py's RECOVERY phase).

The CiA 402 master: only the broken cable's drive is quick-stopped, the others stay enabled and
supervised; a second fault quick-stops every drive; the end of the recovery stops them without a new
fault. The recovery: its target search spends at most ``holds_per_cycle`` holds a cycle and ends at a
pose the remaining cables hold, above the height floor; an overloaded remaining cable falls back.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.loop.recovery import MOVING, RECOVERED, SEARCH, SETTLING, CableBreakRecovery, RecoveryParams
from controller.loop.supervision import DONE, QUICK_STOP, RECOVERY, RUNNING
from controller.mechanics.model import RobotModel
from protocol.cia402 import CW_QUICK_STOP, STATE_STATUSWORD, SW_TARGET_REACHED, State
from protocol.errors import InputError
from protocol.robot import load_robot

from tests.test_supervision import drive_like_a_drive, enabled_group

ROBOT = load_robot()
MODEL = RobotModel.from_description(ROBOT)
DT = 0.01


# ---- the master ------------------------------------------------------------------------------------

def _recovering():
    """An enabled group in which cable 2 broke in cycle k (RECOVERY): (io, group, k)."""
    io, g, k = enabled_group()
    k += 1
    io.at(k)
    g.step(k, io)
    g.recover(k, "drive 2: cable break", 2)
    return io, g, k


def test_the_broken_cables_drive_alone_is_quick_stopped():
    io, g, k = _recovering()
    g.refresh_controlwords(k)
    assert g.phase == RECOVERY and g.recovering == 1 and g.stop_reason == "fault"
    assert not g.controlword[1] & CW_QUICK_STOP          # quick stop: bit 2 low
    assert all(g.controlword[i] & 0x0F == 0x0F for i in (0, 2, 3))  # the others: enable operation
    assert [f.kind for f in g.faults] == ["cable-break"] and g.faults[0].node == 2
    # the broken drive's own state (QUICK STOP ACTIVE) is no fault; the others are still supervised
    io.statusword[1] = STATE_STATUSWORD[State.QUICK_STOP_ACTIVE]
    for j in range(k + 1, k + 5):
        io.at(j)
        g.step(j, io)
    assert g.phase == RECOVERY and len(g.faults) == 1


def test_a_second_fault_during_the_recovery_quick_stops_every_drive():
    io, g, k = _recovering()
    io.statusword[1] = STATE_STATUSWORD[State.QUICK_STOP_ACTIVE]
    io.statusword[3] = STATE_STATUSWORD[State.FAULT]     # drive 4 faults
    io.at(k + 1)
    g.step(k + 1, io)
    assert g.phase == QUICK_STOP and [f.node for f in g.faults] == [2, 4]
    assert all(not cw & CW_QUICK_STOP for cw in g.controlword)


def test_the_end_of_the_recovery_stops_every_drive_without_a_new_fault():
    io, g, k = _recovering()
    io.statusword[1] = STATE_STATUSWORD[State.QUICK_STOP_ACTIVE] | SW_TARGET_REACHED
    g.end_recovery(k + 1, "recovered")
    for j in range(k + 1, k + 4):
        io.at(j)
        g.step(j, io)
        for i in range(4):
            io.statusword[i] = STATE_STATUSWORD[State.QUICK_STOP_ACTIVE] | SW_TARGET_REACHED
    assert g.phase == DONE and len(g.faults) == 1 and g.stop_reason == "fault"


def test_recover_outside_the_motion_does_nothing():
    io, g, k = enabled_group()
    g.quick_stop_all(k, "something else")
    g.recover(k, "drive 2: cable break", 2)
    assert g.phase == QUICK_STOP and g.recovering == -1


# ---- the recovery ----------------------------------------------------------------------------------

def _recovery(**kw):
    d = ROBOT.section("drive")
    return CableBreakRecovery(MODEL, DT, float(d["max_speed_m_s"]), float(d["max_accel_m_s2"]),
                              float(ROBOT.section("tension")["max_N"]), 5, RecoveryParams(**kw))


def _hold_lengths(pose):
    from controller.mechanics.ipk import ConsistentIPK

    return np.array(ConsistentIPK(MODEL, "exact").solve(pose).lengths_m, dtype=float)


@pytest.mark.parametrize("cable", [1, 2, 3, 4])
def test_the_search_is_spread_over_cycles_and_ends_at_a_holdable_pose(cable):
    rc = _recovery(holds_per_cycle=3)
    pose = (-3.0, -4.0, 1.0)
    L = _hold_lengths(pose)
    rc.begin(0, 0.0, cable - 1, pose, L, [0.0] * 4, MODEL.mass)
    T = [10e3] * 4
    cycles = 0
    # the most holds the search may take: per height level and way in (across the nearest hull edge,
    # toward the centroid) the start, the way's end, the bisection, the inset
    bound = math.ceil(2 * len(rc.p.lift_levels_m) * (rc.p.bisect_steps + 3) / 3) + 1
    while rc.phase == SEARCH:
        before = rc.holds
        assert rc.step(cycles, cycles * DT, L, T) is None
        assert rc.holds - before <= 3
        cycles += 1
        assert cycles <= bound
    tgt = rc.target
    rem = [i for i in range(4) if i != cable - 1]
    if rc.target_detail.startswith("holding"):   # every target pays out: the lengths are held (at rest
        assert np.allclose(rc.target_lengths[rem], L[rem]) and np.all(np.isnan(tgt))   # already: settling)
        assert rc.phase == SETTLING
        return
    assert rc.phase == MOVING
    # no remaining cable is paid out toward it (beyond payout_m)
    assert max(rc.target_lengths[rem] - L[rem]) <= rc.p.payout_m + 1e-9
    assert tgt[2] >= rc.p.h_min_m - 1e-9
    h = rc.ws[cable - 1].hold(tuple(tgt))
    assert h.holdable
    # the drives' targets: the remaining cables' hold lengths at the target, reached within the limits
    rem = [i for i in range(4) if i != cable - 1]
    assert np.allclose(rc.target_lengths[rem], h.lengths_m[rem], atol=1e-6)
    steps = []
    prev = rc.lengths_cmd[rem].copy()
    for j in range(cycles, cycles + int(rc.out_traj.duration / DT) + 3):
        rc.step(j, j * DT, L, T)
        steps.append(np.abs(rc.lengths_cmd[rem] - prev).max() / DT)
        prev = rc.lengths_cmd[rem].copy()
    assert max(steps) <= rc.p.v_share * 1.0 + 1e-6
    assert np.allclose(rc.lengths_cmd[rem], h.lengths_m[rem], atol=1e-6)


def test_where_every_target_pays_out_the_lengths_are_held():
    # (0, 0, 1) with cable 3 broken: the pose is on the remaining triangle's edge, and every target
    # inside pays a remaining cable out by metres (what took the platform into the pond on the dynamic
    # plant); the lengths are held instead, while they still brake from their rates at the break
    rc = _recovery()
    pose = (0.0, 0.0, 1.0)
    L = _hold_lengths(pose)
    rates = [0.0, 0.2, 0.0, -0.1]
    rc.begin(0, 0.0, 2, pose, L, rates, MODEL.mass)
    T = [10e3] * 4
    k = 0
    while rc.phase == SEARCH:
        assert rc.step(k, k * DT, L, T) is None
        k += 1
    assert rc.phase == MOVING and rc.target_detail.startswith("holding the lengths: every target pays out")
    assert np.all(np.isnan(rc.target))
    rem = [0, 1, 3]
    # where the brake ends: past L by the rates' stopping distances, in their directions
    stop = rc.target_lengths[rem] - L[rem]
    assert stop[0] == pytest.approx(0.0, abs=1e-9) and 0.0 < stop[1] < 0.2 and -0.1 < stop[2] < 0.0
    for j in range(k, k + 300):
        rc.step(j, j * DT, L, T)
    assert np.allclose(rc.lengths_cmd[rem], rc.target_lengths[rem], atol=1e-9)


def test_a_swing_that_the_estimate_does_not_see_is_not_rest():
    # On three cables the platform's swing (0.2-0.6 Hz on the dynamic plant) hardly moves the
    # quasi-static estimate; the load cells see it, over a window as long as its period. Lengths held,
    # the estimate's speed under 0.05 m/s throughout: a 0.2 Hz, 200 N swing of every load cell is no
    # rest for 20 s (a 1 s window saw 36 N of it and called it rest after 1.5 s); steady, it is
    rc = _recovery()
    pose = (0.0, 0.0, 1.0)
    L = _hold_lengths(pose)
    rc.begin(0, 0.0, 2, pose, L, [0.0] * 4, MODEL.mass)     # (cable 3 here: the lengths held)
    T0 = np.array([10e3] * 4)
    k = 0
    while rc.phase == SEARCH:
        assert rc.step(k, k * DT, L, T0) is None
        k += 1
    assert rc.phase == SETTLING
    for j in range(k, k + 2000):
        t = j * DT
        assert rc.step(j, t, L, T0 + 200.0 * math.sin(2 * math.pi * 0.2 * t)) is None
        assert rc.phase == SETTLING, t
    assert rc.speed < 0.05 and rc.tension_std > rc.p.rest_tension_std_N
    k = j + 1
    for j in range(k, k + 1000):
        assert rc.step(j, j * DT, L, T0) is None
        if rc.phase == RECOVERED:
            break
    assert rc.phase == RECOVERED and (j - k) * DT <= rc.p.rest_tension_window_s + 1.0


def test_a_profile_ruckig_cannot_time_is_a_fallback_not_an_exception():
    # a motion of hours (an estimate gone far away asks for one): ruckig's -101, which its Python
    # binding has no name for (ValueError out of calculate); here a RuntimeError, the step's fallback
    from ruckig import InputParameter, Ruckig, Trajectory

    from controller.loop.ruckig_result import calculate

    inp = InputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [1.0], [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [1.0], [2.0], [20.0]
    inp.minimum_duration = 1e5
    assert calculate(Ruckig(1, DT), inp, Trajectory(1)) == -101
    rc = _recovery()
    pose = (-3.0, -4.0, 1.0)
    L = _hold_lengths(pose)
    rc.begin(0, 0.0, 0, pose, L, [0.0] * 4, MODEL.mass)
    with pytest.raises(RuntimeError, match="ruckig: -101"):
        rc._plan(0.0, [0.0] * 3, [0.0] * 3, [0.0] * 3, [1.0] * 3, 1e5)


def test_an_estimate_outside_the_towers_box_is_no_estimate():
    # a creeping Gauss-Newton on three cables was seen at 1e99 m after a break: such a pose is a
    # failed estimate (the last good one stays; lost after lost_s, the fallback), never the pose
    from controller.mechanics.results import FPKResult

    rc = _recovery()
    pose = (-3.0, -4.0, 1.0)
    L = _hold_lengths(pose)
    rc.begin(0, 0.0, 0, pose, L, [0.0] * 4, MODEL.mass)
    far = FPKResult(np.array([2e99, 4e99, 3e99]), np.zeros(3), np.zeros(3), 6, 1.0, "not converged after 6", False)
    rc.fpk[0].solve = lambda *a, **k: far
    got = [rc.step(k, k * DT, L, [10e3] * 4) for k in range(rc.lost_cycles)]
    assert got[:-1] == [None] * (rc.lost_cycles - 1)
    kind, reason = got[-1]
    assert kind == "estimator" and "lost" in reason
    assert np.allclose(rc.pose, pose)   # never the far one


def test_an_overloaded_remaining_cable_falls_back():
    rc = _recovery()
    pose = (0.0, 0.0, 1.0)
    L = _hold_lengths(pose)
    rc.begin(0, 0.0, 0, pose, L, [0.0] * 4, MODEL.mass)
    T = [0.0, 60e3, 10e3, 10e3]
    got = [rc.step(k, k * DT, L, T) for k in range(6)]
    assert got[:4] == [None] * 4
    kind, reason = got[4]
    assert kind == "overload" and "cable 2 overloaded" in reason and rc.outcome.startswith("fallback")
    assert rc.step(5, 5 * DT, L, T) is None   # over: nothing more


def test_the_response_is_checked_in_the_description():
    with pytest.raises(InputError, match="safety.cable_break_response"):
        ROBOT.with_overrides(["safety.cable_break_response=catch"])
    assert ROBOT.with_overrides(["safety.cable_break_response=recover"]).section("safety")["cable_break_response"] == "recover"
