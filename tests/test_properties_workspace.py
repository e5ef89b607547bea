"""Property tests over the feasible workspace (hypothesis).

Every pose of the workspace box is solved cold, with the default budget of 8 Newton (SQP)
iterations. A pose the IPK declares infeasible (or does not converge at) is checked with the
plant's independent solver (winch_emulator.plant, SLSQP + KKT polish): if that one finds it
feasible, the test fails; only truly infeasible poses are skipped.
"""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from controller.mechanics.fpk import make_fpk
from controller.mechanics.ipk import make_ipk
from controller.mechanics.model import RobotModel
from controller.mechanics.results import FPKResult
from protocol.robot import load_robot
from winch_emulator.plant import Plant

ROBOT = load_robot()
MODEL = RobotModel.from_description(ROBOT)
INEXT = MODEL.replace(EA=math.inf)
(X0, X1), (Y0, Y1), (Z0, Z1) = MODEL.workspace
poses = st.tuples(st.floats(X0, X1), st.floats(Y0, Y1), st.floats(Z0, Z1))
IPK = {"e": make_ipk(MODEL), "i": make_ipk(INEXT)}
FPK = {"e": make_fpk(MODEL), "i": make_fpk(INEXT)}
PLANT = {"e": Plant(ROBOT), "i": Plant(load_robot(overrides=["cable.axial_stiffness_N=inf"]))}


def solved(res, kind, pose):
    """Assert the IPK solved the pose, unless the independent solver finds no solution either."""
    if not res.converged:
        try:
            PLANT[kind].rest_solution(pose)
        except RuntimeError:
            assume(False)  # truly infeasible: not a counterexample
        raise AssertionError(f"IPK says {res.status!r} at {pose}, the plant's solver finds a solution")
    assert res.iterations.max() <= 8
    assert res.equilibrium_residual_N < 1e-6


def _near_start(kind, p, offset=(0.4, -0.3, 0.2)):
    """An FPK warm start 0.5 m away from p: the IPK's pose and forces there."""
    q = np.clip(np.add(p, offset), [X0, Y0, Z0], [X1, Y1, Z1])
    r = IPK[kind].solve(q)
    return FPKResult(q, r.H_N, r.V_N, 0, 0.0, "start", True)


@settings(max_examples=40, deadline=None)
@given(poses, st.sampled_from(["e", "i"]))
def test_circular_check(p, kind):
    """FPK(IPK(p)) = p over the whole box (the FPK started 0.5 m away from p)."""
    r = IPK[kind].solve(p)
    solved(r, kind, p)
    f = FPK[kind].solve(r.lengths_m, warm=_near_start(kind, p))
    assert f.converged and np.abs(f.pose_m - p).max() < 1e-6


# The FPK's cold start (chord fit of the sagging lengths, then the IPK there) is reliable for
# |x| <= 36 m; at the pond's x ends with the end-effector low it can fail (a known FPK weakness
# that the IPK exposed once it solved those poses; see test_circular_check_cold_fpk_at_the_x_ends).
inner = st.tuples(st.floats(-36.0, 36.0), st.floats(Y0, Y1), st.floats(Z0, Z1))


@settings(max_examples=30, deadline=None)
@given(inner, st.sampled_from(["e", "i"]))
def test_circular_check_cold_fpk(p, kind):
    r = IPK[kind].solve(p)
    solved(r, kind, p)
    f = FPK[kind].solve(r.lengths_m)
    assert f.converged and np.abs(f.pose_m - p).max() < 1e-6


def test_circular_check_cold_fpk_at_the_x_ends():
    rng = np.random.default_rng(3)
    for _ in range(40):
        p = (float(rng.choice([X0, X1])), float(rng.uniform(Y0, Y1)), float(rng.uniform(0.0, 1.5)))
        r = IPK["e"].solve(p)
        solved(r, "e", p)
        f = FPK["e"].solve(r.lengths_m)
        assert f.converged and np.abs(f.pose_m - p).max() < 1e-6


@settings(max_examples=25, deadline=None)
@given(poses)
def test_weightless_cable_gives_the_straight_line(p):
    light = INEXT.replace(w=INEXT.w * 1e-6)
    r = make_ipk(light).solve(p)
    s = make_ipk(light, "straight").solve(p)
    if not s.allocation.ok:
        assume(False)  # the straight-line problem itself has no solution with Tmin = m g here
    assert r.converged, r.status
    assert np.abs(r.lengths_m - s.lengths_m).max() < 1e-6
    assert np.abs(r.tensions_effector_N - s.tensions_N).max() < 1e-3 * (1 + s.tensions_N.max()) * 1e-2


@settings(max_examples=25, deadline=None)
@given(poses)
def test_stiff_cable_gives_the_inextensible_result(p):
    r_inf = IPK["i"].solve(p)
    solved(r_inf, "i", p)
    r = make_ipk(MODEL.replace(EA=1e13)).solve(p)
    assert r.converged
    assert np.abs(r.lengths_m - r_inf.lengths_m).max() < 1e-6
