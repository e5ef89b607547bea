"""The shape of one sagging cable between two known ends: for drawing it, never for the loop.

The loop solves catenaries for forces and lengths; a viewer needs the curve itself. Given the two
ends (the end-effector at ``p`` and the tower top at ``a``, frame {A}, m) and the cable's unstretched
length ``L`` (m), the elastic catenary through both ends is fixed: its horizontal tension ``H`` and
the vertical force ``V`` at the end-effector end (N) solve the span equations of
:mod:`controller.mechanics.catenary` (mechanics.md, "Consistent catenary model"):

    s(H, V, L) = |a_xy - p_xy|,    h(H, V, L) = a_z - p_z.

:func:`through_length` solves them (a safeguarded Newton step in H on the length of the cable through
(s, h), :func:`~controller.mechanics.catenary.solve_given_H`); :func:`through_tower_tension` does the
same for a known tension at the tower instead of the length (what a live viewer has when it knows the
load cells but not the lengths). :func:`polyline` samples the curve: the point at unstretched arc
length sigma from the end-effector lies at the span (s, h) of the cable's first sigma metres with the
same end forces, which is :func:`~controller.mechanics.catenary.span` of (H, V, sigma).

Plain Python on floats, allocation only for the returned points; called off the cycle path (the
recorder's drainer, the report, the viewer gateway).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.mechanics.kernels import solve_given_H, span, tension_tower


@dataclass(frozen=True)
class CableShape:
    """One solved cable: end forces and length, and whether the solve converged.

    ``H`` horizontal tension, N; ``V`` vertical force at the end-effector end (positive pulls the
    end-effector up), N; ``L`` unstretched length, m; ``tower_tension_N`` the tension at the tower
    top; ``iterations`` of the outer solve; ``residual_m`` the length (or, for the tension solve,
    tension in N) left over; ``ok`` False when the solve did not converge (e.g. an inextensible cable
    shorter than its chord).
    """

    H: float
    V: float
    L: float
    tower_tension_N: float
    iterations: int
    residual: float
    ok: bool


def _span_height(p, a) -> tuple[float, float]:
    dx, dy = float(a[0]) - float(p[0]), float(a[1]) - float(p[1])
    return math.sqrt(dx * dx + dy * dy), float(a[2]) - float(p[2])


def _solve_H(s: float, h: float, w: float, inv_EA: float, target: float, value, H0: float,
             tol: float, max_iter: int) -> CableShape:
    """Find H where ``value(H, V, L, dV_dH, dL_dH)`` = ``target``, value decreasing (sign = -1) or
    increasing (sign = +1) in H; returns the (f, df/dH) by a safeguarded Newton in H on a bracket."""
    lo, hi = 0.0, math.inf
    H = H0 if (H0 > 0.0 and math.isfinite(H0)) else max(w * math.hypot(s, h), 1.0)
    V0 = L0 = math.nan
    best = None
    for it in range(1, max_iter + 1):
        V, L, dV_dH, dL_dH, *_rest, res = solve_given_H(H, s, h, w, inv_EA, V0, L0, 1e-13, 30)
        if not (math.isfinite(V) and math.isfinite(L)):
            # no cable through (s, h) at this H: treat as "too slack" and tighten
            lo = H
            H = H * 4.0 if hi == math.inf else math.sqrt(lo * hi) if lo > 0 else 0.5 * hi
            V0 = L0 = math.nan
            continue
        V0, L0 = V, L
        f, df, increasing = value(H, V, L, dV_dH, dL_dH)
        f -= target
        best = CableShape(H, V, L, tension_tower(H, V, L, w), it, abs(f), False)
        if abs(f) <= tol * max(abs(target), 1.0):
            return CableShape(H, V, L, best.tower_tension_N, it, abs(f), True)
        # f > 0 with an increasing value means H is too large
        if (f > 0.0) == increasing:
            hi = H
        else:
            lo = H
        Hn = H - f / df if df != 0.0 else math.nan
        if not (math.isfinite(Hn) and lo < Hn < hi):
            Hn = math.sqrt(lo * hi) if (lo > 0.0 and hi < math.inf) else (H * 4.0 if hi == math.inf else 0.5 * (lo + hi))
        H = Hn
    return best if best is not None else CableShape(math.nan, math.nan, math.nan, math.nan, max_iter, math.inf, False)


def through_length(p, a, L: float, w: float, inv_EA: float, H0: float = math.nan, tol: float = 1e-11,
                   max_iter: int = 80) -> CableShape:
    """The elastic catenary of unstretched length ``L`` (m) from the end-effector ``p`` to the tower
    top ``a`` ({A}, m); ``w`` N/m, ``inv_EA`` 1/N (0: inextensible). ``H0`` warm-starts the solve
    (e.g. the previous sample's H). ``tol`` relative on the length."""
    s, h = _span_height(p, a)
    if not (math.isfinite(s) and math.isfinite(h) and math.isfinite(L) and L > 0.0 and s > 0.0):
        return CableShape(math.nan, math.nan, L, math.nan, 0, math.inf, False)
    # L(H) of the cable through (s, h) decreases as H grows (a tighter cable is shorter)
    return _solve_H(s, h, w, inv_EA, L, lambda H, V, Lh, dV, dL: (Lh, dL, False), H0, tol, max_iter)


def through_tower_tension(p, a, T: float, w: float, inv_EA: float, H0: float = math.nan, tol: float = 1e-11,
                          max_iter: int = 80) -> CableShape:
    """The elastic catenary from ``p`` to ``a`` whose tension at the tower top is ``T`` (N)."""
    s, h = _span_height(p, a)
    if not (math.isfinite(s) and math.isfinite(h) and math.isfinite(T) and T > 0.0 and s > 0.0):
        return CableShape(math.nan, math.nan, math.nan, T, 0, math.inf, False)

    def tower(H, V, L, dV, dL):
        vt = V + w * L
        t = math.sqrt(H * H + vt * vt)
        return t, (H + vt * (dV + w * dL)) / t, True

    return _solve_H(s, h, w, inv_EA, T, tower, H0, tol, max_iter)


def polyline(p, a, shape: CableShape, w: float, inv_EA: float, n: int = 25) -> np.ndarray:
    """``n`` points ({A}, m) along the cable from the end-effector ``p`` (first) to the tower top
    (last), equally spaced in unstretched arc length. The last point is the tower top within the
    solve's residual (the curve is computed from the end-effector end)."""
    px, py, pz = (float(v) for v in p)
    dx, dy = float(a[0]) - px, float(a[1]) - py
    s = math.sqrt(dx * dx + dy * dy)
    ux, uy = dx / s, dy / s
    out = np.empty((n, 3))
    for i in range(n):
        sigma = shape.L * i / (n - 1)
        if i == 0:
            x = z = 0.0
        else:
            x, z = span(shape.H, shape.V, sigma, w, inv_EA)
        out[i, 0] = px + ux * x
        out[i, 1] = py + uy * x
        out[i, 2] = pz + z
    return out
