"""IPK: the thesis reproduced, the consistent model at the nominal pose, iterations, warm starts."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from controller.mechanics.catenary import inextensible_given_H
from controller.mechanics.ipk import make_ipk
from controller.mechanics.model import RobotModel
from protocol.robot import load_robot
from reference import SNAPSHOT_FILE

SNAP_PATH = SNAPSHOT_FILE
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
            assert warm.equilibrium_residual_N < 1e-6
            # Same pose, cold or warm: the same lengths (Newton has converged, not merely slowed).
            assert np.abs(warm.lengths_m - ipk.solve(np.add(s["pose_m"], d)).lengths_m).max() < 1e-9


@pytest.mark.parametrize("kind", ["elastic", "inextensible"])
def test_agrees_with_the_plants_independent_solver(snap, kind):
    """winch_emulator's Plant.rest_lengths solves the same problem its own way (SLSQP + a Newton
    polish of the KKT conditions): the lengths agree to 1e-8 m at the five snapshot poses."""
    from winch_emulator.plant import Plant

    robot = load_robot(overrides=["cable.axial_stiffness_N=inf"] if kind == "inextensible" else [])
    model = RobotModel.from_description(robot)
    plant, ipk = Plant(robot), make_ipk(model)
    for s in snap["snapshots"]:
        r, ref = ipk.solve(s["pose_m"]), plant.rest_solution(s["pose_m"])
        assert r.converged
        assert np.abs(r.lengths_m - ref.lengths_m).max() < 1e-8
        assert np.abs(r.H_N - ref.H_N).max() < 1e-3
        assert np.abs(r.tensions_tower_N - ref.tensions_tower_N).max() < 1e-3


def _newton_steps(ipk, pose, n_max=8):
    """The largest end-effector tension step of each outer iteration of a cold solve, N."""
    steps = []
    for outer in range(n_max):
        sol = ipk.allocate(pose, None, _keep_state=outer > 0)
        steps.append(float(np.max(np.abs(sol.x - np.array(ipk.Te)))))
        ipk.finish(pose, sol)
    return steps


@pytest.mark.parametrize("pose", [(-38.0, 20.0, 0.5), (39.0, -5.0, 0.0), (36.0, 22.0, 4.5), (-40.45, -25.0, 0.0)])
def test_newton_converges_quadratically_where_long_cables_sag(pose):
    """With the cables' curvature in the QP's Hessian each tension step is of the order of the
    square of the previous one (a Gauss-Newton SQP only shrinks it by a constant factor there)."""
    for model in (MODEL, INEXT):
        steps = _newton_steps(make_ipk(model), pose)
        # The last step above 1 mN (the asymptotic regime; earlier ones may switch active bounds):
        # a Gauss-Newton rate of 0.1-0.9 would leave its successor at 10-90 % of it.
        j = max(k for k, a in enumerate(steps[:-1]) if a > 1e-3)
        assert steps[j] > 0.05, steps  # a step large enough for the comparison to mean something
        assert steps[j + 1] <= 1e-3 * steps[j] ** 2 + 1e-6, steps
        r = make_ipk(model).solve(pose)
        assert r.converged and r.outer_iterations <= 5 and r.equilibrium_residual_N < 1e-6


@pytest.mark.parametrize("pose", [(40.0, 0.0, 0.0), (-40.45, 0.0, 0.0), (40.45, -25.0, 0.0), (-40.45, 25.0, 5.0),
                                  (0.0, 25.0, 0.0), (-20.23, -25.0, 1.67)])
def test_edge_poses_are_feasible_and_found(pose):
    """Poses the first straight-line linearisation used to call infeasible: the plant's
    independent solver finds them feasible, and so must the IPK, cold, within 8 iterations."""
    from winch_emulator.plant import Plant

    ref = Plant(load_robot()).rest_solution(pose)
    r = make_ipk(MODEL).solve(pose)
    assert r.converged, r.status
    assert r.iterations.max() <= 8 and r.equilibrium_residual_N < 1e-6
    assert np.abs(r.lengths_m - ref.lengths_m).max() < 1e-8
    assert r.tensions_N.min() >= MODEL.Tmin - 1e-6


def test_phase1_steps_recover_from_a_poor_cold_guess():
    """Without the cables' weight in the straight-line guess the long cables start tens of metres
    slack and the first linearised bounds are infeasible: phase-1 steps (bounds relaxed just
    enough) and the step safeguard still lead to the same solution."""
    for pose in [(40.45, 0.0, 0.0), (-40.45, -8.33, 1.67), (-24.27, -25.0, 0.0)]:
        poor = make_ipk(MODEL, max_iter=12)
        poor.guess_weight_share = 0.0
        r = poor.solve(pose)
        assert r.extra["phase1_steps"] >= 1
        assert r.converged and r.allocation.ok and r.equilibrium_residual_N < 1e-6
        assert np.abs(r.lengths_m - make_ipk(MODEL).solve(pose).lengths_m).max() < 1e-9


def test_truly_infeasible_pose_is_reported():
    """A tension ceiling below what the pose needs: no step can meet it, and the result says so."""
    low = MODEL.replace(Tmax=5000.0)  # the nominal pose needs ~9900 N at the towers
    r = make_ipk(low).solve((0.0, 0.0, 0.0))
    assert not r.converged and "infeasible" in r.status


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

    # ftol 1e-12 on the scaled objective (~3.8): SLSQP converges there in ~85 iterations. 1e-16 is
    # below the objective's rounding: on some machines (SciPy 1.16 and 1.17 alike) it ran into the
    # iteration limit at the same point, 0.13 N from ours, and failed the test for nothing.
    ref = minimize(lambda H: obj(H) / 1e8, r.H_N * 0.95, constraints=cons,
                   method="SLSQP", options={"ftol": 1e-12, "maxiter": 500})
    assert ref.success, ref.message
    # SLSQP stops loosely along the flat redundant direction (0.13 N here, a few N elsewhere):
    # ours must be at least as good. The tight cross-check is
    # test_agrees_with_the_plants_independent_solver.
    assert np.abs(ref.x - r.H_N).max() < 10.0
    assert obj(r.H_N) <= obj(ref.x) * (1 + 1e-12)


def test_straight_method_and_unknown_method():
    r = make_ipk(MODEL, "straight").solve((0, 0, 0))
    assert np.allclose(r.lengths_m, r.straight_lengths_m) and np.allclose(r.tensions_N, 4714.6, atol=0.1)
    from protocol.errors import InputError

    with pytest.raises(InputError):
        make_ipk(MODEL, "bogus")
