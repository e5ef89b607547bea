"""Minimum-sum (LP) allocation with SciPy's HiGHS, ties broken toward the central solution.

    minimise sum(x)  subject to  A x = b,  lb <= x <= ub

At symmetric poses the LP has a whole face of optima; a simplex returns a vertex of it, the thesis
(an interior-point linprog) its centre. To be deterministic we return, among the LP optima, the one
nearest to ref (least 2-norm when ref is None): with one degree of redundancy that face is a
segment of the null-space line and the choice is closed form; otherwise a second, equality-
constrained QP on piqp. An offline/baseline solver (SciPy), not for the real-time cycle.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linprog

from .exact import ExactAllocator
from .solution import INFEASIBLE, MAX_ITER_REACHED, NUMERICS, SOLVED, Solution, residuals


class LPAllocator:
    """min sum(x) with bounds (HiGHS), deterministic central solution at ties."""

    name = "lp"

    def __init__(self, n: int | None = None, m: int = 3, tie_tol: float = 1e-9):
        self.n, self.m = n, m
        self.tie_tol = tie_tol
        self._exact = ExactAllocator()

    def solve(self, A, b, lb, ub, ref=None) -> Solution:
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        lb = np.asarray(lb, dtype=float)
        ub = np.asarray(ub, dtype=float)
        m, n = A.shape
        bounds = [(None if not math.isfinite(l) else l, None if not math.isfinite(u) else u) for l, u in zip(lb, ub)]
        res = linprog(np.ones(n), A_eq=A, b_eq=b, bounds=bounds, method="highs")
        iters = int(getattr(res, "nit", 0) or 0)
        if res.status != 0 or res.x is None:
            code = {1: MAX_ITER_REACHED, 2: INFEASIBLE}.get(int(res.status), NUMERICS)
            x = np.full(n, math.nan) if res.x is None else np.asarray(res.x)
            return Solution(x, code, iters, math.inf, math.inf, solver=self.name, detail=str(res.message))
        x = np.asarray(res.x, dtype=float)
        detail = ""
        if n - m == 1:
            xp, nv = self._exact.line(A, b)
            if np.all(np.isfinite(nv)) and abs(float(np.sum(nv))) <= self.tie_tol * math.sqrt(n):
                # The objective does not change along the null line: every feasible point is optimal.
                lo, hi = self._exact.interval(xp, nv, lb, ub)
                lam = 0.0 if ref is None else float(np.dot(nv, np.asarray(ref, float) - xp))
                x = xp + min(max(lam, lo), hi) * nv
                detail = "tie broken toward the central solution"
        else:
            x = self._central_on_face(A, b, lb, ub, x, ref)
        eq, viol = residuals(A, x, b, lb, ub)
        return Solution(x, SOLVED, iters, eq, viol, solver=self.name, objective=float(np.sum(x)), detail=detail)

    def _central_on_face(self, A, b, lb, ub, x_lp, ref):
        """Least-norm point of the optimal face {A x = b, sum x = sum x_lp, bounds} (piqp)."""
        from .qp import QPAllocator

        m, n = A.shape
        qp = QPAllocator(n, m + 1, max_iter=100)
        Aa = np.vstack([A, np.ones(n)])
        ba = np.append(b, float(np.sum(x_lp)))
        sol = qp.solve(Aa, ba, lb, ub, ref)
        return sol.x if sol.code == SOLVED and sol.eq_residual <= 1e-6 * (1 + np.abs(ba).max()) else x_lp
