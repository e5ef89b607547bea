"""Bounded QP allocation on piqp's dense interior-point solver, set up once and updated each cycle.

    minimise 1/2 |x - ref|^2  subject to  A x = b,  lb <= x <= ub      (ref = 0: minimum 2-norm)

piqp minimises 1/2 x'Px + c'x, so P = I and c = -ref. The solver and its KKT factorisation buffers
are created in __init__ for the problem size; solve() only calls update() and solve(). With a low
max_iter piqp returns an x inside the bounds whose equalities hold only approximately, so the
Solution carries |A x - b| and callers must check ``ok`` (and fall back to ExactAllocator), unless
``accept_capped_tol`` is set: then a result stopped by the cap whose residuals |A x - b| and bound
violation are both below it (N) is accepted as solved (the loop's capped QP: the cap bounds the
time, the residuals say whether the answer is good enough). ``last_code`` / ``last_iterations``
keep piqp's own status of the last call for the records, ``accepted_capped`` counts acceptances.
"""

from __future__ import annotations

import math
from operator import add as _add, mul as _mul

import numpy as np
import piqp

from .solution import (DUAL_INFEASIBLE, INFEASIBLE, MAX_ITER_REACHED, NUMERICS, SOLVED, Solution,
                       residuals_floats)

_CODES = {
    piqp.PIQP_SOLVED: SOLVED,
    piqp.PIQP_MAX_ITER_REACHED: MAX_ITER_REACHED,
    piqp.PIQP_PRIMAL_INFEASIBLE: INFEASIBLE,
    piqp.PIQP_DUAL_INFEASIBLE: DUAL_INFEASIBLE,
    piqp.PIQP_NUMERICS: NUMERICS,
}
# piqp treats bounds beyond this magnitude as absent; inf is mapped onto it.
_BIG = 1e30


def _clip_list(v: list) -> bool:
    """Clip the floats of v to [-_BIG, _BIG] in place (NaN kept); True if any changed."""
    changed = False
    for i, e in enumerate(v):
        if e > _BIG:
            v[i] = _BIG
            changed = True
        elif e < -_BIG:
            v[i] = -_BIG
            changed = True
    return changed


class QPAllocator:
    """min |x - ref| with bounds on piqp.DenseSolver, for n tensions and m equalities."""

    name = "qp"

    def __init__(self, n: int = 4, m: int = 3, max_iter: int = 30, eps_abs: float = 1e-9,
                 eps_rel: float = 1e-12, accept_capped_tol: float = 0.0, preconditioner_iter: int | None = None):
        # eps_rel scales with the problem's norms (tensions of 1e4 N): at 1e-10 piqp stops with
        # |A x - b| up to ~1e-7 N once an upper bound is finite (tension.max_N), just above the
        # consistent IPK's 1e-7 N, which then never converges there (e.g. (4, 2, 4) at 55.8 kN).
        self.n, self.m = n, m
        self.max_iter = int(max_iter)
        self.accept_capped_tol = float(accept_capped_tol)
        self.last_code = 0
        self.last_iterations = 0
        self.accepted_capped = 0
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
        if preconditioner_iter is not None:
            # piqp's Ruiz equilibration on every update (10 sweeps by default): ~1.2 us of a 4-tension
            # QP whose rows are unit-scale already (the loop turns it off; offline keeps piqp's default)
            s.preconditioner_iter = int(preconditioner_iter)
        # A well-posed placeholder problem of the right size; every solve() overwrites all data.
        self._A[:, :m] = np.eye(m)
        self._lb[:] = -_BIG
        self._ub[:] = _BIG
        self.solver.setup(self._P, self._c, self._A, self._b, None, None, None, self._lb, self._ub)
        # piqp's result, its x and its info, taken once: pybind11 returns them as views of the solver's
        # own members (reference_internal), which stay where they are until the next setup(), so
        # they read each solve()'s values (tests/test_ipk_step.py checks it against fresh ones).
        res = self.solver.result
        self.result_x = res.x
        self.result_info = res.info

    def solve(self, A, b, lb, ub, ref=None) -> Solution:
        # The problem's data go into the buffers piqp was set up with (no new arrays), and the
        # Solution's residuals are computed on Python floats: for 4 tensions numpy's per-call
        # overhead was twice piqp's own update + solve.
        Ab, bb, lbv, ubv, c = self._A, self._b, self._lb, self._ub, self._c
        Ab[:, :] = A
        bb[:] = b
        lbv[:] = lb
        ubv[:] = ub
        lbl, ubl = lbv.tolist(), ubv.tolist()
        # Clip to [-_BIG, _BIG] as np.clip would (NaN passes through; piqp then reports it). An
        # infinite Tmax makes every upper bound inf: fixed here on floats, no numpy call.
        if _clip_list(lbl):
            lbv[:] = lbl
        if _clip_list(ubl):
            ubv[:] = ubl
        if ref is None:
            c[:] = 0.0
        else:
            np.negative(ref, out=c)
        solver = self.solver
        # update(P, c, A, b, G, h_l, h_u, x_l, x_u), positional (keywords cost ~1 us in pybind11).
        solver.update(None, c, Ab, bb, None, None, None, lbv, ubv)
        code = _CODES.get(solver.solve().value, NUMERICS)  # (.value: cheaper than int() on a pybind11 enum)
        x = np.array(self.result_x)  # (a copy: result_x views piqp's own buffer)
        xl = x.tolist()
        eq, viol = residuals_floats(Ab.tolist(), xl, bb.tolist(), lbl, ubl)
        if all(map(math.isfinite, xl)):
            if ref is None:
                obj = sum(map(_mul, xl, xl))
            else:
                d = list(map(_add, xl, c.tolist()))  # x + (-ref): exactly x - ref
                obj = sum(map(_mul, d, d))
        else:
            obj = math.nan
        info = self.result_info
        iters = int(info.iter)
        self.last_code, self.last_iterations = code, iters
        tcap = self.accept_capped_tol
        if code == MAX_ITER_REACHED and tcap > 0.0 and eq <= tcap and viol <= tcap and obj == obj:
            self.accepted_capped += 1
            return Solution(x, SOLVED, iters, eq, viol, solver=self.name, objective=obj,
                            detail="iteration cap reached; residuals pass", tol_eq=max(1e-6, tcap))
        return Solution(x, code, iters, eq, viol, solver=self.name, objective=obj,
                        detail="" if code == SOLVED else f"piqp status {info.status}")
