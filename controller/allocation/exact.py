"""Exact allocation for one degree of redundancy (n = m + 1 cables), in a fixed number of operations.

The solutions of A x = b form a line x = x_p + lambda n (n spans the null space of A, x_p is the
minimum-norm particular solution). The bounds cut it to an interval [lambda_lo, lambda_hi]; the
objective |x - ref|^2 is a parabola in lambda, so its constrained minimum is the clipped vertex.
No iteration, no possibility of overrunning: the reference and the real-time fallback.
For the 3 x 4 problem it is written with `math` on Python floats (no numpy overhead).
"""

from __future__ import annotations

import math

import numpy as np

from .solution import INFEASIBLE, SOLVED, UNSUPPORTED, Solution, residuals


def _det3(a, b, c, d, e, f, g, h, i) -> float:
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def null_vector_3x4(A) -> tuple[float, float, float, float]:
    """The null vector of a 3 x 4 matrix by cofactors: n_j = (-1)^j det(A without column j)."""
    c = [[A[r][j] for r in range(3)] for j in range(4)]
    out = []
    for j in range(4):
        cols = [c[k] for k in range(4) if k != j]
        d = _det3(cols[0][0], cols[1][0], cols[2][0], cols[0][1], cols[1][1], cols[2][1],
                  cols[0][2], cols[1][2], cols[2][2])
        out.append(d if j % 2 == 0 else -d)
    return out[0], out[1], out[2], out[3]


class ExactAllocator:
    """min |x - ref| s.t. A x = b, lb <= x <= ub, exactly, for one degree of redundancy."""

    name = "exact"

    def __init__(self, n: int | None = None, m: int = 3):
        self.n = n
        self.m = m

    def line(self, A, b):
        """(x_p, n): the minimum-norm particular solution and the unit null vector, as ndarrays."""
        A = np.asarray(A, dtype=float)
        m, n = A.shape
        if n == 4 and m == 3:
            nv = np.array(null_vector_3x4(A.tolist()))
        else:
            nv = np.linalg.svd(A)[2][-1]
        scale = np.linalg.norm(nv)
        nv = nv / scale if scale > 1e-12 * max(1.0, float(np.abs(A).max())) ** 3 else np.full(n, math.nan)
        xp = A.T @ np.linalg.solve(A @ A.T, np.asarray(b, dtype=float))
        return xp, nv

    def interval(self, xp, nv, lb, ub) -> tuple[float, float]:
        """The feasible interval [lo, hi] of lambda (lo > hi when infeasible)."""
        lo, hi = -math.inf, math.inf
        for xi, ni, l, u in zip(xp, nv, lb, ub):
            if abs(ni) < 1e-14:
                if xi < l or xi > u:
                    return math.inf, -math.inf
                continue
            a, c = (l - xi) / ni, (u - xi) / ni
            if ni < 0:
                a, c = c, a
            lo, hi = max(lo, a), min(hi, c)
        return lo, hi

    def solve(self, A, b, lb, ub, ref=None) -> Solution:
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        lb = np.asarray(lb, dtype=float)
        ub = np.asarray(ub, dtype=float)
        m, n = A.shape
        if n - m != 1:
            x = A.T @ np.linalg.lstsq(A @ A.T, b, rcond=None)[0]
            eq, viol = residuals(A, x, b, lb, ub)
            return Solution(x, UNSUPPORTED, 0, eq, viol, solver=self.name,
                            detail=f"{n - m} degrees of redundancy (only 1 is handled exactly)")
        xp, nv = self.line(A, b)
        if not np.all(np.isfinite(nv)) or not np.all(np.isfinite(xp)):
            return Solution(np.full(n, math.nan), UNSUPPORTED, 0, math.inf, math.inf, solver=self.name,
                            detail="A is rank deficient (cables in one plane through the end-effector?)")
        lam = 0.0 if ref is None else float(np.dot(nv, np.asarray(ref, dtype=float) - xp))
        lo, hi = self.interval(xp, nv, lb, ub)
        code, detail = SOLVED, ""
        if lo > hi:
            # No feasible point: return the one of least worst violation (the interval's "middle").
            code, detail = INFEASIBLE, "the tension bounds leave no point on the null-space line"
            lam = 0.5 * (lo + hi) if math.isfinite(lo + hi) else lam
        else:
            lam = min(max(lam, lo), hi)
        x = xp + lam * nv
        eq, viol = residuals(A, x, b, lb, ub)
        r = np.zeros(n) if ref is None else np.asarray(ref, dtype=float)
        return Solution(x, code, 0, eq, viol, solver=self.name, objective=float(np.dot(x - r, x - r)), detail=detail)
