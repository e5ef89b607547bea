"""IPK: the thesis reproduced, the consistent model at the nominal pose, iterations, warm starts."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from controller.catenary import inextensible_given_H
from controller.ipk import make_ipk
from controller.model import RobotModel
from protocol.robot import load_robot

SNAP_PATH = Path("/work/shared/data/thesis_snapshot.json")
MODEL = RobotModel.from_description(load_robot())
INEXT = MODEL.replace(EA=math.inf)


@pytest.fixture(scope="module")
def snap():
    if not SNAP_PATH.exists():
        pytest.skip("thesis_snapshot.json not available")
    return json.loads(SNAP_PATH.read_text())


def test_thesis_lp_reproduces_the_snapshots(snap):
    ipk = make_ipk(MODEL, "thesis", "lp")
    for s in snap["snapshots"]:
        r = ipk.solve(s["pose_m"])
        assert r.converged
        assert np.abs(r.lengths_m - s["recomputed"]["L_m"]).max() < 5e-4
        assert np.abs(r.tensions_N - s["recomputed"]["T_lp_N"]).max() < 0.5
        assert np.abs(r.straight_lengths_m - s["recomputed"]["Le_m"]).max() < 1e-4
        assert r.iterations.max() <= 8  # the thesis' fsolve needed 14-40


def test_thesis_pi_tensions(snap):
    ipk = make_ipk(MODEL, "thesis", "pi")
    for s in snap["snapshots"]:
        assert np.abs(ipk.solve(s["pose_m"]).tensions_N - s["recomputed"]["T_pi_N"]).max() < 0.5


def test_thesis_method_is_not_in_equilibrium():
    r = make_ipk(MODEL, "thesis", "lp").solve((0, 0, 0))
    assert np.allclose(r.V_N, -67.2, atol=0.5)  # pulls the end-effector down
    assert r.equilibrium_residual_N > 1000.0


def test_consistent_nominal_inextensible(snap):
    ref = snap["consistent_nominal"]
    r = make_ipk(INEXT).solve((0, 0, 0))
    assert r.converged and r.equilibrium_residual_N < 1e-6
    assert np.abs(r.lengths_m - 56.5418).max() < 5e-4
    assert np.abs(r.lengths_m - ref["L_m"]).max() < 1e-5
    assert np.abs(r.H_N - ref["H_N"]).max() < 0.1 and np.abs(r.V_N - ref["V_N"]).max() < 0.1
    assert np.abs(r.tensions_effector_N - ref["tension_effector_N"]).max() < 0.1
    assert np.abs(r.tensions_tower_N - ref["tension_tower_N"]).max() < 0.1
    assert np.allclose(r.tensions_N, r.tensions_tower_N)  # the largest tension is at the tower


def test_elastic_is_shorter_by_the_stretch():
    a = make_ipk(INEXT).solve((0, 0, 0))
    b = make_ipk(MODEL).solve((0, 0, 0))
    stretch = a.lengths_m - b.lengths_m
    assert np.allclose(stretch, 9800 * 56.5 / MODEL.EA, rtol=0.05)
    assert b.equilibrium_residual_N < 1e-6


@pytest.mark.parametrize("model", [MODEL, INEXT], ids=["elastic", "inextensible"])
def test_iterations_cold_and_warm_at_snapshot_poses(snap, model):
    ipk = make_ipk(model)
    for s in snap["snapshots"]:
        cold = ipk.solve(s["pose_m"])
        assert cold.converged and cold.equilibrium_residual_N < 1e-6
        assert cold.iterations.max() <= 8
        for d in ([1e-3, 0, 0], [0, 1e-3, 0], [0, 0, 1e-3]):
            warm = ipk.solve(np.add(s["pose_m"], d), warm=cold)
            assert warm.converged and warm.iterations.max() <= 3
            # Same pose, cold or warm: the same lengths (to the redundant direction's convergence, ~1 um).
            assert np.abs(warm.lengths_m - ipk.solve(np.add(s["pose_m"], d)).lengths_m).max() < 2e-6


def test_one_step_per_cycle_along_a_1khz_trajectory(snap):
    """allocate + finish once per cycle, warm from the last: residual stays small; warm solve()
    uses at most 3 (mean <= 2) iterations per cable."""
    pts = np.array(snap["trajectory_poses_m"], dtype=float)
    speed, dt = 0.5, 1e-3  # m/s, s
    poses = []
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(1, int(np.linalg.norm(b - a) / (speed * dt)))
        poses.extend(a + (b - a) * k / n for k in range(n))
    # Two stretches of consecutive 1 kHz cycles (a start-up and the top corner) keep the test fast.
    mid = len(poses) // 2
    worst, its = 0.0, []
    for stretch in (poses[:200], poses[mid - 100:mid + 100]):
        ipk, full = make_ipk(MODEL), make_ipk(MODEL)
        prev = prevf = ipk.solve(stretch[0])
        for q in stretch[1:]:
            sol = ipk.allocate(q, prev)
            prev = ipk.finish(q, sol)
            worst = max(worst, prev.equilibrium_residual_N)
            prevf = full.solve(q, warm=prevf)
            assert prevf.converged
            its.append(prevf.iterations)
    its = np.array(its)
    assert worst < 1e-4  # N: second order in the 0.5 mm step
    assert its.max() <= 3 and its.mean() <= 2.0


def test_consistent_is_the_optimum_of_the_team_objective():
    """Cross-check with SciPy SLSQP on the same problem (inextensible, in the H variables)."""
    p = np.array([-29.4, 10.2, 1.5])
    d = INEXT.anchors - p
    s = np.hypot(d[:, 0], d[:, 1])
    h = d[:, 2]
    u = d[:, :2] / s[:, None]

    def VL(H):
        return np.array([inextensible_given_H(H[i], s[i], h[i], INEXT.w) for i in range(4)])

    r = make_ipk(INEXT).solve(p)
    cons = [{"type": "eq", "fun": lambda H: u.T @ H},
            {"type": "eq", "fun": lambda H: np.sum(VL(H)[:, 0]) - INEXT.weight},
            {"type": "ineq", "fun": lambda H: np.hypot(H, VL(H)[:, 0] + INEXT.w * VL(H)[:, 1]) - INEXT.Tmin}]
    def obj(H):
        return np.sum(H**2 + VL(H)[:, 0] ** 2)

    ref = minimize(lambda H: obj(H) / 1e8, r.H_N * 0.95, constraints=cons,
                   method="SLSQP", options={"ftol": 1e-16, "maxiter": 500})
    assert ref.success
    # SLSQP stops loosely along the flat redundant direction: ours must be at least as good.
    assert np.abs(ref.x - r.H_N).max() < 0.5
    assert obj(r.H_N) <= obj(ref.x) * (1 + 1e-12)


def test_straight_method_and_unknown_method():
    r = make_ipk(MODEL, "straight").solve((0, 0, 0))
    assert np.allclose(r.lengths_m, r.straight_lengths_m) and np.allclose(r.tensions_N, 4714.6, atol=0.1)
    from protocol.errors import InputError

    with pytest.raises(InputError):
        make_ipk(MODEL, "bogus")
