"""Pseudo-inverse allocation: the minimum 2-norm (or nearest to ref) solution of A x = b, bounds ignored."""

from __future__ import annotations

import numpy as np

from .solution import SOLVED, SOLVED_IGNORING_BOUNDS, Solution, residuals


class PIAllocator:
    """x = ref + pinv(A) (b - A ref); ref = 0 gives the thesis' PI tensions. Bounds only reported."""

    name = "pi"

    def __init__(self, n: int | None = None, m: int = 3):
        self.n = n
        self.m = m

    def solve(self, A, b, lb, ub, ref=None) -> Solution:
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        r = np.zeros(A.shape[1]) if ref is None else np.asarray(ref, dtype=float)
        # pinv(A) = A^T (A A^T)^-1 for a full-row-rank A: one 3 x 3 solve.
        x = r + A.T @ np.linalg.solve(A @ A.T, b - A @ r)
        eq, viol = residuals(A, x, b, np.asarray(lb, float), np.asarray(ub, float))
        code = SOLVED if viol == 0.0 else SOLVED_IGNORING_BOUNDS
        return Solution(x, code, 0, eq, viol, solver=self.name, objective=float(np.dot(x - r, x - r)))
