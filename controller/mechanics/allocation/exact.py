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

from controller.mechanics.kernels import solve_sym3 as _solve_sym3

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


def solve_sym3(a00, a01, a02, a11, a12, a22, b0, b1, b2):
    """Solve the symmetric 3 x 3 system by cofactors; None if it is (nearly) singular.
    (The arithmetic is kernels.solve_sym3's, which the compiled IPK Hessian calls too.)"""
    ok, x0, x1, x2 = _solve_sym3(a00, a01, a02, a11, a12, a22, b0, b1, b2)
    return (x0, x1, x2) if ok else None


def _floats(v) -> list[float]:
    return v.tolist() if hasattr(v, "tolist") else [float(e) for e in v]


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
        amax = max(1.0, float(np.abs(A).max()))
        nv = nv / scale if scale > 1e-12 * amax * amax * amax else np.full(n, math.nan)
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
        """min |x - ref| (ref None: |x|) s.t. A x = b, lb <= x <= ub. 3 x 4: pure `math` path."""
        if len(A) == 3 and len(A[0]) == 4:
            return self._solve_3x4(A, b, lb, ub, ref)
        return self.solve_general(A, b, lb, ub, ref)

    def solve_general(self, A, b, lb, ub, ref=None) -> Solution:
        """The same on numpy, for any size (one degree of redundancy solved; more reported)."""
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

    def _solve_3x4(self, A, b, lb, ub, ref) -> Solution:
        """The 4-cable, 3-DOF case on Python floats: a fixed number of operations, no numpy calls
        but the final array of x (same results as the general path to rounding)."""
        rows = A.tolist() if hasattr(A, "tolist") else [[float(e) for e in row] for row in A]
        (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23) = rows
        b0, b1, b2 = _floats(b)
        lbl, ubl = _floats(lb), _floats(ub)
        # Null vector by cofactors (null_vector_3x4 and _det3, unrolled: the same operations in the
        # same order, without four calls).
        n0 = a01 * (a12 * a23 - a13 * a22) - a02 * (a11 * a23 - a13 * a21) + a03 * (a11 * a22 - a12 * a21)
        n1 = -(a00 * (a12 * a23 - a13 * a22) - a02 * (a10 * a23 - a13 * a20) + a03 * (a10 * a22 - a12 * a20))
        n2 = a00 * (a11 * a23 - a13 * a21) - a01 * (a10 * a23 - a13 * a20) + a03 * (a10 * a21 - a11 * a20)
        n3 = -(a00 * (a11 * a22 - a12 * a21) - a01 * (a10 * a22 - a12 * a20) + a02 * (a10 * a21 - a11 * a20))
        scale = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
        amax = max(1.0, abs(a00), abs(a01), abs(a02), abs(a03), abs(a10), abs(a11), abs(a12), abs(a13),
                   abs(a20), abs(a21), abs(a22), abs(a23))
        # Minimum-norm particular solution x_p = A' (A A')^-1 b.
        y = None
        if scale > 1e-12 * amax * amax * amax:
            y = solve_sym3(a00 * a00 + a01 * a01 + a02 * a02 + a03 * a03,
                            a00 * a10 + a01 * a11 + a02 * a12 + a03 * a13,
                            a00 * a20 + a01 * a21 + a02 * a22 + a03 * a23,
                            a10 * a10 + a11 * a11 + a12 * a12 + a13 * a13,
                            a10 * a20 + a11 * a21 + a12 * a22 + a13 * a23,
                            a20 * a20 + a21 * a21 + a22 * a22 + a23 * a23, b0, b1, b2)
        if y is None or not (math.isfinite(y[0]) and math.isfinite(y[1]) and math.isfinite(y[2])):
            return Solution(np.full(4, math.nan), UNSUPPORTED, 0, math.inf, math.inf, solver=self.name,
                            detail="A is rank deficient (cables in one plane through the end-effector?)")
        y0, y1, y2 = y
        xp = (a00 * y0 + a10 * y1 + a20 * y2, a01 * y0 + a11 * y1 + a21 * y2,
              a02 * y0 + a12 * y1 + a22 * y2, a03 * y0 + a13 * y1 + a23 * y2)
        nv = (n0 / scale, n1 / scale, n2 / scale, n3 / scale)
        if ref is None:
            lam = 0.0
            r = (0.0, 0.0, 0.0, 0.0)
        else:
            r = _floats(ref)
            lam = nv[0] * (r[0] - xp[0]) + nv[1] * (r[1] - xp[1]) + nv[2] * (r[2] - xp[2]) + nv[3] * (r[3] - xp[3])
        # The feasible interval of lambda (:meth:`interval`, inline).
        lo, hi = -math.inf, math.inf
        for xi, ni, l, u in zip(xp, nv, lbl, ubl):
            if abs(ni) < 1e-14:
                if xi < l or xi > u:
                    lo, hi = math.inf, -math.inf
                    break
                continue
            a, c = (l - xi) / ni, (u - xi) / ni
            if ni < 0:
                a, c = c, a
            if a > lo:  # (max(lo, a), min(hi, c) exactly, NaN included)
                lo = a
            if c < hi:
                hi = c
        code, detail = SOLVED, ""
        if lo > hi:
            code, detail = INFEASIBLE, "the tension bounds leave no point on the null-space line"
            lam = 0.5 * (lo + hi) if math.isfinite(lo + hi) else lam
        else:
            lam = lo if lam < lo else (hi if lam > hi else lam)
        x0, x1, x2, x3 = xp[0] + lam * nv[0], xp[1] + lam * nv[1], xp[2] + lam * nv[2], xp[3] + lam * nv[3]
        e0 = a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3 - b0
        e1 = a10 * x0 + a11 * x1 + a12 * x2 + a13 * x3 - b1
        e2 = a20 * x0 + a21 * x1 + a22 * x2 + a23 * x3 - b2
        viol = max(0.0, lbl[0] - x0, lbl[1] - x1, lbl[2] - x2, lbl[3] - x3,
                   x0 - ubl[0], x1 - ubl[1], x2 - ubl[2], x3 - ubl[3])
        d0, d1, d2, d3 = x0 - r[0], x1 - r[1], x2 - r[2], x3 - r[3]
        return Solution(np.array((x0, x1, x2, x3)), code, 0, math.sqrt(e0 * e0 + e1 * e1 + e2 * e2), viol,
                        solver=self.name, objective=d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3, detail=detail)
