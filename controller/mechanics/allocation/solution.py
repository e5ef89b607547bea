"""The result every tension allocator returns (qpsolvers-style: a Solution that knows its residuals)."""

from __future__ import annotations

import math
from operator import mul as _mul, sub as _sub
from dataclasses import dataclass

import numpy as np

# Status codes. The negative ones follow piqp's (PIQP_MAX_ITER_REACHED = -1, ...).
SOLVED = 1
SOLVED_IGNORING_BOUNDS = 2  # PI: the bounds were not part of the problem
MAX_ITER_REACHED = -1
INFEASIBLE = -2
DUAL_INFEASIBLE = -3
NUMERICS = -8
UNSUPPORTED = -10  # e.g. the exact allocator asked for more than one degree of redundancy
STATUS_NAMES = {
    SOLVED: "solved",
    SOLVED_IGNORING_BOUNDS: "solved (bounds ignored)",
    MAX_ITER_REACHED: "max iterations reached",
    INFEASIBLE: "infeasible",
    DUAL_INFEASIBLE: "dual infeasible",
    NUMERICS: "numerical trouble",
    UNSUPPORTED: "unsupported problem",
}


@dataclass
class Solution:
    """A tension distribution x (N) for A x = b, lb <= x <= ub, and how good it is.

    eq_residual: |A x - b| (2-norm, N). bound_violation: largest amount by which x leaves
    [lb, ub] (N, 0 inside). iterations: of the solver (0 for closed forms).
    """

    x: np.ndarray
    code: int
    iterations: int
    eq_residual: float
    bound_violation: float
    solver: str = ""
    objective: float = math.nan
    detail: str = ""
    tol_eq: float = 1e-6
    tol_bounds: float = 1e-6

    @property
    def status(self) -> str:
        s = STATUS_NAMES.get(self.code, f"code {self.code}")
        return f"{s}: {self.detail}" if self.detail else s

    @property
    def ok(self) -> bool:
        """Usable: equalities hold and the bounds are respected, within the tolerances.

        Evaluated on each access (x and the residuals may be replaced, e.g. by the IPK's unscaling)
        with `math` on the few tensions: the cycle asks two or three times per step."""
        code = self.code
        if code != SOLVED and code != SOLVED_IGNORING_BOUNDS:
            return False
        scale = 1.0 + abs_max(self.x)
        return self.eq_residual <= self.tol_eq * scale and self.bound_violation <= self.tol_bounds * scale

    @property
    def is_optimal(self) -> bool:
        """Optimal for the solver's own problem (PI: optimal only when it happens to meet the bounds)."""
        return self.ok


def _floats(v):
    """A list of the values of an ndarray or sequence (a scalar stays a scalar)."""
    if hasattr(v, "tolist"):
        return v.tolist()
    return list(v) if isinstance(v, (list, tuple)) else v


def abs_max(x) -> float:
    """max |x_i| (0 for an empty x), NaN if any x_i is NaN: numpy's ``max(abs(x), initial=0)``
    written for a handful of floats (numpy's per-call overhead is most of the cost there)."""
    if getattr(x, "ndim", 1) != 1:
        return float(np.max(np.abs(x), initial=0.0))
    m = 0.0
    for v in _floats(x):
        a = abs(v)
        if a > m:
            m = a
        elif a != a:
            return a
    return m


def residuals(A: np.ndarray, x: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> tuple[float, float]:
    """(|A x - b|, max bound violation) of a candidate x."""
    xl = _floats(x)
    lbl, ubl = _floats(lb), _floats(ub)
    if getattr(A, "size", 0) > 64 or not (isinstance(lbl, list) and isinstance(ubl, list)
                                          and len(xl) == len(lbl) == len(ubl)):
        eq = float(np.linalg.norm(A @ x - b))
        viol = float(max(0.0, np.max(lb - x, initial=0.0), np.max(x - ub, initial=0.0)))
        return eq, viol
    return residuals_floats(_floats(A), xl, _floats(b), lbl, ubl)


def residuals_floats(A: list, x: list, b: list, lb: list, ub: list) -> tuple[float, float]:
    """:func:`residuals` of a small problem given as Python lists (A: list of rows): plain floats,
    no temporary arrays (for 4 tensions numpy's per-call overhead is most of the cost)."""
    sq = 0.0
    for row, bi in zip(A, b):
        e = sum(map(_mul, row, x)) - bi
        sq += e * e
    below = list(map(_sub, lb, x))
    above = list(map(_sub, x, ub))
    t = sum(below) + sum(above)
    if t == t:  # no NaN anywhere (the common case): plain maxima
        viol = max(0.0, *below, *above)
    else:
        # max(0, max(lb - x), max(x - ub)) with numpy's NaN propagation inside each max.
        m1 = m2 = 0.0
        for v in below:
            if v > m1 or v != v:
                m1 = v if m1 == m1 else m1
        for v in above:
            if v > m2 or v != v:
                m2 = v if m2 == m2 else m2
        viol = max(0.0, m1, m2)
    return math.sqrt(sq), viol
