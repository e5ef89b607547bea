"""The result every tension allocator returns (qpsolvers-style: a Solution that knows its residuals)."""

from __future__ import annotations

import math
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
        """Usable: equalities hold and the bounds are respected, within the tolerances."""
        return (self.code in (SOLVED, SOLVED_IGNORING_BOUNDS)
                and self.eq_residual <= self.tol_eq * (1.0 + float(np.max(np.abs(self.x), initial=0.0)))
                and self.bound_violation <= self.tol_bounds * (1.0 + float(np.max(np.abs(self.x), initial=0.0))))

    @property
    def is_optimal(self) -> bool:
        """Optimal for the solver's own problem (PI: optimal only when it happens to meet the bounds)."""
        return self.ok


def residuals(A: np.ndarray, x: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> tuple[float, float]:
    """(|A x - b|, max bound violation) of a candidate x."""
    eq = float(np.linalg.norm(A @ x - b))
    viol = float(max(0.0, np.max(lb - x, initial=0.0), np.max(x - ub, initial=0.0)))
    return eq, viol
