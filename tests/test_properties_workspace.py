"""Property tests over the feasible workspace (hypothesis)."""

import math

import numpy as np
from hypothesis import assume, given, settings, strategies as st

from controller.fpk import make_fpk
from controller.ipk import make_ipk
from controller.model import RobotModel
from protocol.robot import load_robot

MODEL = RobotModel.from_description(load_robot())
INEXT = MODEL.replace(EA=math.inf)
(X0, X1), (Y0, Y1), (Z0, Z1) = MODEL.workspace
poses = st.tuples(st.floats(X0, X1), st.floats(Y0, Y1), st.floats(Z0, Z1))
# Cold solves anywhere in the workspace: the SQP's redundant direction converges linearly where
# long cables sag a lot (about 0.1 per iteration near the x edges), so allow more than the 8
# outer iterations the snapshot poses need.
IPK = {"e": make_ipk(MODEL, max_iter=25), "i": make_ipk(INEXT, max_iter=25)}
FPK = {"e": make_fpk(MODEL), "i": make_fpk(INEXT)}


def feasible(res):
    assume(res.allocation is not None and res.allocation.ok)
    assert res.converged, res.status


@settings(max_examples=40, deadline=None)
@given(poses, st.sampled_from(["e", "i"]))
def test_circular_check(p, kind):
    r = IPK[kind].solve(p)
    feasible(r)
    assert r.equilibrium_residual_N < 1e-6
    f = FPK[kind].solve(r.lengths_m)
    assert f.converged and np.abs(f.pose_m - p).max() < 1e-6


@settings(max_examples=25, deadline=None)
@given(poses)
def test_weightless_cable_gives_the_straight_line(p):
    light = INEXT.replace(w=INEXT.w * 1e-6)
    r = make_ipk(light, max_iter=25).solve(p)
    feasible(r)
    s = make_ipk(light, "straight").solve(p)
    assert np.abs(r.lengths_m - s.lengths_m).max() < 1e-6
    assert np.abs(r.tensions_effector_N - s.tensions_N).max() < 1e-3 * (1 + s.tensions_N.max()) * 1e-2


@settings(max_examples=25, deadline=None)
@given(poses)
def test_stiff_cable_gives_the_inextensible_result(p):
    r_inf = IPK["i"].solve(p)
    feasible(r_inf)
    r = make_ipk(MODEL.replace(EA=1e13), max_iter=25).solve(p)
    assert r.converged
    assert np.abs(r.lengths_m - r_inf.lengths_m).max() < 1e-6
