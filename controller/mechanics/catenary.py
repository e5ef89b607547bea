"""One sagging cable: the elastic (Irvine) and inextensible catenary, written with `math`.

Notation (mechanics.md, "Consistent catenary model"): the span runs from the end-effector
(sigma = 0) to the tower top (sigma = L, the unstretched length). s > 0 is the horizontal distance
and h the height of the tower top above the end-effector, m. H > 0 is the horizontal tension
(constant along the cable), V the vertical component at the end-effector end (positive = pulls the
end-effector up), N. w is the weight per metre, N/m; ``inv_EA`` = 1/EA, 1/N (0 = inextensible).

    s = H L/EA + (H/w) [asinh((V + w L)/H) - asinh(V/H)]
    h = (V L + w L^2/2)/EA + (1/w) [sqrt(H^2 + (V + w L)^2) - sqrt(H^2 + V^2)]

Scalar functions of Python floats: numpy's per-call overhead would dominate 4-cable arithmetic.
Differences of nearly equal terms are rewritten so that w -> 0 stays accurate (straight line).

The functions are defined once, in controller/mechanics/kernels.py, beside the loop's kernels that
numba compiles them into; here they are the same function objects, run as plain Python (the FPK,
the cold starts, the offline tools).
"""

from __future__ import annotations

import math

from controller.mechanics.kernels import (SPAN_RTOL, curvature_given_H, inextensible_given_H, solve_given_H,
                                          span, span_jac, tension_effector, tension_largest, tension_tower)

__all__ = ["SPAN_RTOL", "curvature_given_H", "inextensible_given_H", "inv_stiffness", "solve_given_H", "span",
           "span_jac", "tension_effector", "tension_largest", "tension_tower"]


def inv_stiffness(EA: float) -> float:
    """1/EA, 0 for an inextensible cable (EA = inf)."""
    return 0.0 if math.isinf(EA) else 1.0 / EA
