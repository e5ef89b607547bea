"""Online motion (controller/service/motion.py): from any state, jerk-limited, continuous."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.service.motion import JOG_HOLD_S, OnlineMotion, check_path, plan_legs

DT = 0.01
V, A, J = 0.2, 0.5, 1.0


def _run(m: OnlineMotion, t0: float, t1: float, events=None):
    """Sample the motion every DT from t0 to t1 calling update; returns (times, poses, velocities, outcomes)."""
    ts, ps, vs, out = [], [], [], []
    t = t0
    while t < t1 - 1e-12:
        if events and events[0][0] <= t + 1e-12:
            events.pop(0)[1](t)
        r = m.update(t)
        if r:
            out.append((round(t, 3), r))
        ts.append(t)
        ps.append(m.pose_at(t))
        vs.append(m.velocity_at(t))
        t += DT
    return np.array(ts), np.array(ps), np.array(vs), out


def _continuous(ps, vs):
    # position steps bounded by the speed limit, velocity steps by the acceleration limit
    dp = np.linalg.norm(np.diff(ps, axis=0), axis=1)
    dv = np.linalg.norm(np.diff(vs, axis=0), axis=1)
    assert dp.max() <= V * DT * 1.01 + 1e-12
    assert dv.max() <= A * DT * 1.01 + 1e-12


def test_goto_arrives_at_rest_at_the_target_within_the_limits():
    m = OnlineMotion([0, 0, 1], V, A, J)
    m.goto_path(0.0, plan_legs([0, 0, 1], [[1, 0.5, 1]], V, A).legs)
    ts, ps, vs, out = _run(m, 0.0, 20.0)
    assert [o for _t, o in out] == ["arrived"]
    np.testing.assert_allclose(ps[-1], [1, 0.5, 1], atol=1e-9)
    assert np.linalg.norm(vs, axis=1).max() <= V + 1e-9
    _continuous(ps, vs)
    # a straight line: every pose on the segment
    u = np.array([1, 0.5, 0]) / np.linalg.norm([1, 0.5, 0])
    off = ps - np.array([0, 0, 1])
    assert np.abs(off - np.outer(off @ u, u)).max() < 1e-9


def test_pause_comes_to_rest_on_the_path_and_resume_arrives():
    m = OnlineMotion([0, 0, 1], V, A, J)
    m.goto_path(0.0, plan_legs([0, 0, 1], [[2, 0, 1]], V, A).legs)
    ts, ps, vs, out = _run(m, 0.0, 30.0, events=[(4.0, m.pause), (10.0, m.resume)])
    assert [o for _t, o in out] == ["paused", "arrived"]
    t_paused = out[0][0]
    assert 4.0 < t_paused < 4.0 + 2.0 * math.sqrt(V / J) + 0.05  # jerk-limited stop from v <= V
    held = ps[(ts > t_paused) & (ts < 10.0)]
    assert np.ptp(held, axis=0).max() < 1e-12 and 0.1 < held[0, 0] < 2.0
    np.testing.assert_allclose(ps[-1], [2, 0, 1], atol=1e-9)
    _continuous(ps, vs)


def test_stop_ends_the_path_where_it_comes_to_rest():
    m = OnlineMotion([0, 0, 1], V, A, J)
    m.goto_path(0.0, plan_legs([0, 0, 1], [[1, 0, 1], [1, 1, 1]], V, A).legs)
    ts, ps, vs, out = _run(m, 0.0, 15.0, events=[(3.0, m.stop)])
    assert [o for _t, o in out] == ["stopped"]
    assert m.mode == "hold" and 0.0 < m.hold_pose[0] < 1.0
    _continuous(ps, vs)


def test_a_path_rests_at_each_corner_and_reports_progress():
    m = OnlineMotion([0, 0, 1], V, A, J)
    m.goto_path(0.0, plan_legs([0, 0, 1], [[1, 0, 1], [1, 1, 1]], V, A).legs)
    assert m.progress(0.0) == 0.0
    ts, ps, vs, out = _run(m, 0.0, 30.0)
    corner = np.argmin(np.linalg.norm(ps - [1, 0, 1], axis=1))
    assert np.linalg.norm(vs[corner]) < 1e-6
    assert m.progress(ts[-1]) == 1.0


def test_a_jog_holds_for_0_3_s_then_comes_to_rest_unless_renewed():
    m = OnlineMotion([0, 0, 1], V, A, J)
    m.jog(0.0, [0.1, 0, 0])
    ts, ps, vs, out = _run(m, 0.0, 5.0)
    assert [o for _t, o in out][-1] == "stopped"
    assert out[-1][0] < JOG_HOLD_S + 2.0
    assert np.abs(vs[:, 0]).max() < 0.1  # it never reached 0.1 m/s in 0.3 s at this jerk
    moved_short = ps[-1, 0]
    # renewed every 0.1 s for 3 s: it reaches the speed and goes further
    m2 = OnlineMotion([0, 0, 1], V, A, J)
    ev = [(0.1 * k, (lambda t: m2.jog(t, [0.1, 0, 0]))) for k in range(30)]
    ts2, ps2, vs2, out2 = _run(m2, 0.0, 8.0, events=ev)
    assert abs(vs2[:, 0].max() - 0.1) < 1e-6 and ps2[-1, 0] > 2.0 * moved_short
    assert out2[-1][1] == "stopped" and out2[-1][0] > 3.0
    _continuous(ps2, vs2)


def test_a_jog_towards_the_workspace_edge_stops_inside():
    box = [(-1.0, 1.0), (-1.0, 1.0), (0.0, 2.0)]
    m = OnlineMotion([0.5, 0, 1], V, A, J, workspace=box)
    ev = [(0.1 * k, (lambda t: m.jog(t, [0.2, 0, 0]))) for k in range(200)]
    ts, ps, vs, out = _run(m, 0.0, 20.0, events=ev)
    assert 0.75 < ps[:, 0].max() <= 1.0  # it went towards the edge, and stopped before it


def test_a_path_through_an_infeasible_pose_is_named():
    calls = []

    def check(p):
        calls.append(p)
        return "z too low" if p[2] < 0.5 else None

    assert check_path(plan_legs([0, 0, 1], [[0, 0, 2]], V, A), check) is None
    why = check_path(plan_legs([0, 0, 1], [[0, 0, 0]], V, A), check)
    assert why and "waypoint 1" in why and "z too low" in why


def test_goto_needs_rest_and_a_jog_is_refused_on_a_path():
    from controller.service.motion import MotionError

    m = OnlineMotion([0, 0, 1], V, A, J)
    m.goto_path(0.0, plan_legs([0, 0, 1], [[1, 0, 1]], V, A).legs)
    with pytest.raises(MotionError):
        m.jog(0.5, [0.1, 0, 0])
    with pytest.raises(MotionError):
        m.goto_path(0.5, plan_legs([0, 0, 1], [[1, 0, 1]], V, A).legs)

