"""Bounded QP allocation on piqp's dense interior-point solver, set up once and updated each cycle.

    minimise 1/2 |x - ref|^2  subject to  A x = b,  lb <= x <= ub      (ref = 0: minimum 2-norm)

piqp minimises 1/2 x'Px + c'x, so P = I and c = -ref. The solver and its KKT factorisation buffers
are created in __init__ for the problem size; solve() only calls update() and solve(). With a low
max_iter piqp returns an x inside the bounds whose equalities hold only approximately, so the
Solution carries |A x - b| and callers must check ``ok`` (and fall back to ExactAllocator).
"""

from __future__ import annotations

import math

import numpy as np
import piqp

from .solution import (DUAL_INFEASIBLE, INFEASIBLE, MAX_ITER_REACHED, NUMERICS, SOLVED, Solution,
                       residuals)

_CODES = {
    piqp.PIQP_SOLVED: SOLVED,
    piqp.PIQP_MAX_ITER_REACHED: MAX_ITER_REACHED,
    piqp.PIQP_PRIMAL_INFEASIBLE: INFEASIBLE,
    piqp.PIQP_DUAL_INFEASIBLE: DUAL_INFEASIBLE,
    piqp.PIQP_NUMERICS: NUMERICS,
}
# piqp treats bounds beyond this magnitude as absent; inf is mapped onto it.
_BIG = 1e30


class QPAllocator:
    """min |x - ref| with bounds on piqp.DenseSolver, for n tensions and m equalities."""

    name = "qp"

    def __init__(self, n: int = 4, m: int = 3, max_iter: int = 30, eps_abs: float = 1e-9,
                 eps_rel: float = 1e-10):
        self.n, self.m = n, m
        self._P = np.asfortranarray(np.eye(n))
        self._c = np.zeros(n)
        self._A = np.zeros((m, n), order="F")
        self._b = np.zeros(m)
        self._lb = np.zeros(n)
        self._ub = np.zeros(n)
        self.solver = piqp.DenseSolver()
        s = self.solver.settings
        s.max_iter = int(max_iter)
        s.eps_abs = eps_abs
        s.eps_rel = eps_rel
        s.verbose = False
        # A well-posed placeholder problem of the right size; every solve() overwrites all data.
        self._A[:, :m] = np.eye(m)
        self._lb[:] = -_BIG
        self._ub[:] = _BIG
        self.solver.setup(self._P, self._c, self._A, self._b, None, None, None, self._lb, self._ub)

    def solve(self, A, b, lb, ub, ref=None) -> Solution:
        self._A[:, :] = A
        self._b[:] = b
        np.clip(lb, -_BIG, _BIG, out=self._lb)
        np.clip(ub, -_BIG, _BIG, out=self._ub)
        if ref is None:
            self._c[:] = 0.0
        else:
            np.negative(ref, out=self._c)
        self.solver.update(c=self._c, A=self._A, b=self._b, x_l=self._lb, x_u=self._ub)
        code = _CODES.get(int(self.solver.solve()), NUMERICS)
        res = self.solver.result
        x = np.array(res.x)
        eq, viol = residuals(self._A, x, self._b, self._lb, self._ub)
        r = 0.0 if ref is None else np.asarray(ref, dtype=float)
        obj = float(np.dot(x - r, x - r)) if np.all(np.isfinite(x)) else math.nan
        return Solution(x, code, int(res.info.iter), eq, viol, solver=self.name, objective=obj,
                        detail="" if code == SOLVED else f"piqp status {res.info.status}")
