"""Tension allocators: the thesis' LP/PI values, central LP at ties, QP = exact, statuses."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from controller.mechanics.allocation import ExactAllocator, LPAllocator, PIAllocator, QPAllocator
from controller.mechanics.allocation.solution import INFEASIBLE, SOLVED, SOLVED_IGNORING_BOUNDS, UNSUPPORTED
from controller.mechanics.model import RobotModel
from controller.mechanics.straight import wrench_matrix
from protocol.robot import load_robot
from reference import SNAPSHOT_FILE

SNAP = json.loads(SNAPSHOT_FILE.read_text()) if SNAPSHOT_FILE.exists() else None
MODEL = RobotModel.from_description(load_robot())
B = np.array(MODEL.wrench_target)
LB = np.full(4, MODEL.Tmin)
UB = np.full(4, MODEL.Tmax)


def snapshots():
    if SNAP is None:
        pytest.skip("thesis_snapshot.json not available")
    return SNAP["snapshots"]


def test_lp_and_pi_reproduce_the_thesis_tensions():
    for s in snapshots():
        A = wrench_matrix(MODEL, s["pose_m"])
        lp = LPAllocator().solve(A, B, LB, UB)
        pi = PIAllocator().solve(A, B, LB, UB)
        assert lp.ok and pi.ok
        assert np.abs(lp.x - s["recomputed"]["T_lp_N"]).max() < 0.5
        assert np.abs(pi.x - s["recomputed"]["T_pi_N"]).max() < 0.5


def test_lp_breaks_ties_toward_the_central_solution():
    for pose, t in [((0, 0, 0), 4714.6), ((0, 0, 2), 6371.9)]:
        sol = LPAllocator().solve(wrench_matrix(MODEL, pose), B, LB, UB)
        assert np.abs(sol.x - t).max() < 0.1  # a simplex vertex would give 6892.4 / 2536.9
        assert "tie" in sol.status


def test_qp_equals_exact_on_random_problems():
    rng = np.random.default_rng(1)
    qp, ex = QPAllocator(4, 3), ExactAllocator()
    for _ in range(30):
        p = rng.uniform([-38, -23, 0], [38, 23, 5])
        A = wrench_matrix(MODEL, p)
        ref = rng.uniform(2000, 8000, 4) if rng.random() < 0.5 else None
        a, b = qp.solve(A, B, LB, UB, ref), ex.solve(A, B, LB, UB, ref)
        # Near the pond's edges the straight-line problem with Tmin = m g can be infeasible:
        # both must then say so.
        assert a.code == b.code and a.code in (SOLVED, INFEASIBLE)
        if a.code != SOLVED:
            continue
        assert a.iterations > 0 and b.iterations == 0
        assert np.abs(a.x - b.x).max() < 1e-3  # piqp eps 1e-9 on ~1e4 N
        assert a.eq_residual < 1e-6 and b.eq_residual < 1e-8


def test_infeasible_bounds_are_reported():
    A = wrench_matrix(MODEL, (0, 0, 0))
    ub = np.full(4, 3000.0)  # each cable would need 4714 N
    for al in (ExactAllocator(), QPAllocator(4, 3), LPAllocator()):
        sol = al.solve(A, B, LB, ub)
        assert sol.code == INFEASIBLE and not sol.ok


def test_pi_ignores_bounds_but_reports_the_violation():
    A = wrench_matrix(MODEL, (0, 0, 0))
    sol = PIAllocator().solve(A, B, np.full(4, 5000.0), UB)
    assert sol.code == SOLVED_IGNORING_BOUNDS and not sol.ok
    assert sol.bound_violation == pytest.approx(5000.0 - 4714.6, abs=0.1)


def test_qp_iteration_cap_reported_and_exact_has_no_cap():
    A = wrench_matrix(MODEL, (-33, -18.8, 2))
    sol = QPAllocator(4, 3, max_iter=1).solve(A, B, LB, UB)
    assert sol.code != SOLVED and sol.iterations <= 1
    assert ExactAllocator().solve(A, B, LB, UB).ok


def test_exact_says_when_redundancy_is_more_than_one():
    A = np.hstack([wrench_matrix(MODEL, (1, 2, 1)), wrench_matrix(MODEL, (1, 2, 1))[:, :1]])
    sol = ExactAllocator().solve(A, B, np.full(5, 100.0), np.full(5, math.inf))
    assert sol.code == UNSUPPORTED and "redundancy" in sol.status


def test_exact_math_path_equals_the_general_path():
    """The 3 x 4 pure-`math` path against the numpy path on random problems: references, finite
    and infinite upper bounds, infeasible intervals (same statuses, same x to rounding)."""
    rng = np.random.default_rng(7)
    ex = ExactAllocator(4, 3)
    codes = set()
    for _ in range(300):
        A = wrench_matrix(MODEL, rng.uniform([-40, -25, -2], [40, 25, 6]))
        A = A * rng.uniform(0.5, 2.0, 4)  # column scaling, as the consistent IPK hands it over
        lb = rng.uniform(0, 7000, 4)
        ub = np.where(rng.random(4) < 0.5, np.inf, lb + rng.uniform(0, 15000, 4))
        ref = rng.uniform(0, 9000, 4) if rng.random() < 0.5 else None
        a, g = ex.solve(A, B, lb, ub, ref), ex.solve_general(A, B, lb, ub, ref)
        assert a.code == g.code and a.iterations == 0
        codes.add(a.code)
        assert np.abs(a.x - g.x).max() <= 1e-9 * (1 + np.abs(g.x).max())
        assert a.eq_residual == pytest.approx(g.eq_residual, abs=1e-8)
        assert a.bound_violation == pytest.approx(g.bound_violation, abs=1e-8)
    assert codes == {SOLVED, INFEASIBLE}
    # Plain lists work too, and a rank-deficient A is reported, not raised.
    sol = ex.solve(wrench_matrix(MODEL, (0, 0, 0)).tolist(), list(B), list(LB), list(UB))
    assert sol.ok and np.abs(sol.x - 4714.6).max() < 0.1
    flat = np.zeros((3, 4))
    flat[0] = 1.0
    assert ex.solve(flat, B, LB, UB).code == UNSUPPORTED


def test_residuals_and_ok_on_floats_match_numpy_including_nan_and_inf():
    """The float-path residuals/abs_max (the loop's) give numpy's values: NaN propagates as numpy's
    max does, an infinite bound is no violation, and a Solution with NaN in x is not ok."""
    from controller.mechanics.allocation.solution import Solution, abs_max, residuals

    rng = np.random.default_rng(7)
    for t in range(300):
        A = rng.normal(size=(3, 4)) * 50.0
        x = rng.normal(size=4) * 1e3
        b = rng.normal(size=3) * 1e3
        lb = rng.normal(size=4) * 1e3 - 500.0
        ub = lb + rng.uniform(0.0, 2e3, size=4)
        if t % 5 == 0:
            x[t % 4] = (math.nan, math.inf, -math.inf, math.nan)[t % 4]
        if t % 7 == 0:
            ub[(t + 1) % 4] = math.inf
            lb[(t + 2) % 4] = -math.inf
        with np.errstate(invalid="ignore"):
            eq_np = float(np.linalg.norm(A @ x - b))
            viol_np = float(max(0.0, np.max(lb - x, initial=0.0), np.max(x - ub, initial=0.0)))
        eq, viol = residuals(A, x, b, lb, ub)
        assert (viol == viol_np) or (math.isnan(viol) and math.isnan(viol_np))
        assert eq == pytest.approx(eq_np, rel=1e-12, abs=1e-9) or (math.isnan(eq) and math.isnan(eq_np))
        am = float(np.max(np.abs(x), initial=0.0))
        assert abs_max(x) == am or (math.isnan(abs_max(x)) and math.isnan(am))
    bad = Solution(np.array([1.0, math.nan, 2.0, 3.0]), SOLVED, 0, 0.0, 0.0)
    assert not bad.ok
    assert Solution(np.array([1.0, 2.0, 3.0, 4.0]), SOLVED, 0, 1e-7, 0.0).ok
    assert not Solution(np.array([1.0, 2.0, 3.0, 4.0]), SOLVED, 0, 1e-5, 0.0).ok
