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
"""

from __future__ import annotations

import math

_asinh = math.asinh
_sqrt = math.sqrt

SPAN_RTOL = 1e-7  # solve_given_H's default relative Newton step tolerance


def inv_stiffness(EA: float) -> float:
    """1/EA, 0 for an inextensible cable (EA = inf)."""
    return 0.0 if math.isinf(EA) else 1.0 / EA


def _asinh_diff(a: float, b: float, ra: float, rb: float, d: float) -> float:
    """asinh(a) - asinh(b) with ra = sqrt(1+a^2), rb = sqrt(1+b^2), d = a - b (computed exactly
    by the caller as w L/H), without cancellation."""
    if a * b > 0.0:
        # asinh a - asinh b = asinh(a rb - b ra) and a rb - b ra = (a^2 - b^2)/(a rb + b ra).
        return _asinh(d * (a + b) / (a * rb + b * ra))
    return _asinh(a) - _asinh(b)


def span(H: float, V: float, L: float, w: float, inv_EA: float) -> tuple[float, float]:
    """(s, h) of a cable of unstretched length L with end-effector end forces (H, V), m."""
    a = (V + w * L) / H
    b = V / H
    ra = _sqrt(1.0 + a * a)
    rb = _sqrt(1.0 + b * b)
    s = H * L * inv_EA + (H / w) * _asinh_diff(a, b, ra, rb, w * L / H)
    te = H * rb
    tt = H * ra
    # (tt - te)/w = L (2V + w L)/(tt + te): no cancellation as w -> 0.
    h = (V * L + 0.5 * w * L * L) * inv_EA + L * (2.0 * V + w * L) / (tt + te)
    return s, h


def span_jac(H: float, V: float, L: float, w: float, inv_EA: float):
    """(s, h) and their partial derivatives with respect to (H, V, L).

    Returns s, h, ds_dH, ds_dV, ds_dL, dh_dH, dh_dV, dh_dL.
    """
    vt = V + w * L
    a = vt / H
    b = V / H
    ra = _sqrt(1.0 + a * a)
    rb = _sqrt(1.0 + b * b)
    te = H * rb  # tension at the end-effector
    tt = H * ra  # tension at the tower
    # _asinh_diff(a, b, ra, rb, w L/H), inline (this function runs twice per cable per cycle)
    if a * b > 0.0:
        ad = _asinh(w * L / H * (a + b) / (a * rb + b * ra))
    else:
        ad = _asinh(a) - _asinh(b)
    s = H * L * inv_EA + (H / w) * ad
    h = (V * L + 0.5 * w * L * L) * inv_EA + L * (2.0 * V + w * L) / (tt + te)
    # These differences lose relative accuracy only as w L/H -> 0, where they vanish themselves.
    ds_dH = L * inv_EA + (ad - (a / ra - b / rb)) / w
    ds_dV = (1.0 / ra - 1.0 / rb) / w
    ds_dL = H * inv_EA + 1.0 / ra
    dh_dH = (H / tt - H / te) / w
    dh_dV = L * inv_EA + (vt / tt - V / te) / w
    dh_dL = vt * inv_EA + vt / tt
    return s, h, ds_dH, ds_dV, ds_dL, dh_dH, dh_dV, dh_dL


def _span_jac_VL(H: float, V: float, L: float, w: float, inv_EA: float):
    """(s, h, ds_dV, ds_dL, dh_dV, dh_dL): :func:`span_jac` without the H derivatives, for the
    Newton steps on (V, L) at fixed H (the same expressions, so the same rounding)."""
    vt = V + w * L
    a = vt / H
    b = V / H
    ra = _sqrt(1.0 + a * a)
    rb = _sqrt(1.0 + b * b)
    te = H * rb
    tt = H * ra
    if a * b > 0.0:
        ad = _asinh(w * L / H * (a + b) / (a * rb + b * ra))
    else:
        ad = _asinh(a) - _asinh(b)
    s = H * L * inv_EA + (H / w) * ad
    h = (V * L + 0.5 * w * L * L) * inv_EA + L * (2.0 * V + w * L) / (tt + te)
    return (s, h, (1.0 / ra - 1.0 / rb) / w, H * inv_EA + 1.0 / ra,
            L * inv_EA + (vt / tt - V / te) / w, vt * inv_EA + vt / tt)


def inextensible_given_H(H: float, s: float, h: float, w: float) -> tuple[float, float]:
    """Closed form of the inextensible catenary through (s, h) with horizontal tension H.

    With a = H/w: L = sqrt(h^2 + (2 a sinh(s/(2a)))^2), V = H sinh((2 a atanh(h/L) - s)/(2a)).
    Returns (V, L): N, m.
    """
    a = H / w
    half = s / (2.0 * a)
    if half > 350.0:
        half = 350.0  # a nearly slack cable (H -> 0): keep sinh finite, the caller sees a huge L
    chord_h = 2.0 * a * math.sinh(half)
    L = _sqrt(h * h + chord_h * chord_h)
    V = H * math.sinh(math.atanh(h / L) - half)
    return V, L


def solve_given_H(H: float, s: float, h: float, w: float, inv_EA: float,
                  V0: float = math.nan, L0: float = math.nan,
                  rtol: float = SPAN_RTOL, max_iter: int = 8):
    """The cable through (s, h) with horizontal tension H: its (V, L) and their sensitivities.

    Inextensible (inv_EA = 0): closed form, counted as one iteration. Elastic: Newton on (V, L)
    with the analytic Jacobian, started from (V0, L0) when given (warm start) or else from the
    inextensible closed form shortened by the stretch. Newton converges quadratically, so a step
    below ``rtol`` (relative) leaves an error of the order of its square: stop there, or after
    ``max_iter`` steps (0: only evaluate). The span residual returned is evaluated at the final point.

    Returns (V, L, dV_dH, dL_dH, i11, i12, i21, i22, iterations, span_residual_m) where
    (dV, dL) = [[i11, i12], [i21, i22]] (ds, dh) at fixed H (the inverse of the span Jacobian).
    """
    if inv_EA == 0.0:
        V, L = inextensible_given_H(H, s, h, w)
        it = 1
    else:
        if V0 == V0 and L0 == L0:
            V, L = V0, L0
        else:
            V, L = inextensible_given_H(H, s, h, w)
            L = L / (1.0 + _sqrt(H * H + V * V) * inv_EA)
        it = 0
        while it < max_iter:
            ss, hh, sv, sl, hv, hl = _span_jac_VL(H, V, L, w, inv_EA)
            rs = ss - s
            rh = hh - h
            det = sv * hl - sl * hv
            dV = -(hl * rs - sl * rh) / det
            dL = -(-hv * rs + sv * rh) / det
            V += dV
            L += dL
            it += 1
            if abs(dL) <= rtol * L and abs(dV) <= rtol * (H + abs(V)):
                break
    ss, hh, sh, sv, sl, hH, hv, hl = span_jac(H, V, L, w, inv_EA)
    det = sv * hl - sl * hv
    i11, i12, i21, i22 = hl / det, -sl / det, -hv / det, sv / det
    # Implicit derivative at fixed (s, h): d(V, L)/dH = -J_(V,L)^-1 (ds/dH, dh/dH).
    dV_dH = -(i11 * sh + i12 * hH)
    dL_dH = -(i21 * sh + i22 * hH)
    return V, L, dV_dH, dL_dH, i11, i12, i21, i22, it, math.hypot(ss - s, hh - h)


def newton_step_given_H(H: float, s: float, h: float, w: float, inv_EA: float, V: float, L: float):
    """:func:`solve_given_H` with ``max_iter=1`` from (V, L) on an elastic cable (inv_EA > 0): one
    Newton step on (V, L), then the sensitivities at the new point; the same values, bit for bit.

    The controller loop's per-cycle call (one step per cable per cycle), written out in one body:
    the two span evaluations of :func:`span_jac` inline, without four calls and tuple round trips.
    Returns what :func:`solve_given_H` returns (iterations: 1).
    """
    # Span and its (V, L) Jacobian at the starting point (as _span_jac_VL).
    vt = V + w * L
    a = vt / H
    b = V / H
    ra = _sqrt(1.0 + a * a)
    rb = _sqrt(1.0 + b * b)
    te = H * rb
    tt = H * ra
    if a * b > 0.0:
        ad = _asinh(w * L / H * (a + b) / (a * rb + b * ra))
    else:
        ad = _asinh(a) - _asinh(b)
    rs = H * L * inv_EA + (H / w) * ad - s
    rh = (V * L + 0.5 * w * L * L) * inv_EA + L * (2.0 * V + w * L) / (tt + te) - h
    sv = (1.0 / ra - 1.0 / rb) / w
    sl = H * inv_EA + 1.0 / ra
    hv = L * inv_EA + (vt / tt - V / te) / w
    hl = vt * inv_EA + vt / tt
    det = sv * hl - sl * hv
    V += -(hl * rs - sl * rh) / det
    L += -(-hv * rs + sv * rh) / det
    # Span and its full Jacobian at the new point (as span_jac).
    vt = V + w * L
    a = vt / H
    b = V / H
    ra = _sqrt(1.0 + a * a)
    rb = _sqrt(1.0 + b * b)
    te = H * rb
    tt = H * ra
    if a * b > 0.0:
        ad = _asinh(w * L / H * (a + b) / (a * rb + b * ra))
    else:
        ad = _asinh(a) - _asinh(b)
    ss = H * L * inv_EA + (H / w) * ad
    hh = (V * L + 0.5 * w * L * L) * inv_EA + L * (2.0 * V + w * L) / (tt + te)
    sh = L * inv_EA + (ad - (a / ra - b / rb)) / w
    sv = (1.0 / ra - 1.0 / rb) / w
    sl = H * inv_EA + 1.0 / ra
    hH = (H / tt - H / te) / w
    hv = L * inv_EA + (vt / tt - V / te) / w
    hl = vt * inv_EA + vt / tt
    det = sv * hl - sl * hv
    i11, i12, i21, i22 = hl / det, -sl / det, -hv / det, sv / det
    return (V, L, -(i11 * sh + i12 * hH), -(i21 * sh + i22 * hH), i11, i12, i21, i22, 1,
            math.hypot(ss - s, hh - h))


def curvature_given_H(H: float, V: float, L: float, k: float, mL: float,
                      i11: float, i12: float, i21: float, i22: float, w: float, inv_EA: float) -> tuple[float, float]:
    """Second derivatives (d2V/dH2, d2L/dH2) of the cable through a fixed (s, h), 1/N and m/N^2.

    (k, mL) = (dV/dH, dL/dH) and [[i11, i12], [i21, i22]] the inverse span Jacobian in (V, L), as
    returned by :func:`solve_given_H`. Differentiating the span equations F(H, V(H), L(H)) = 0
    twice along the direction d = (1, k, mL) gives J_(V,L) (V'', L'') = -(d' F_ss d, d' F_hh d),
    with the Hessians of s and h in (H, V, L) in closed form: writing v for V (end-effector end)
    or V + w L (tower end) and R = sqrt(H^2 + v^2), the catenary parts are differences of
    G = (H/w) asinh(v/H) (for s) and K = R/w (for h), whose second derivatives are
        G_HH = -v^3/(w H R^3), G_Hv = v^2/(w R^3), G_vv = -H v/(w R^3),
        K_HH = v^2/(w R^3),    K_Hv = -H v/(w R^3), K_vv = H^2/(w R^3);
    the elastic parts H L/EA and (V L + w L^2/2)/EA add 1/EA to s_HL, h_VL and w/EA to h_LL.
    Used as the curvature term of the consistent IPK's Lagrangian Hessian.
    """
    vt = V + w * L
    rt2 = H * H + vt * vt
    re2 = H * H + V * V
    rt3 = rt2 * _sqrt(rt2)
    re3 = re2 * _sqrt(re2)
    # Along d = (1, k, mL) the tower end's v = V + w L moves by dvt = k + w mL, the end-effector's
    # by k; each end contributes X_HH + 2 X_Hv dv + X_vv dv^2 (times w, the 1/w applied once).
    dvt = k + w * mL
    # Common subexpressions, each evaluated in the order the formulas below would (same rounding).
    t_vv = vt * vt / rt3
    t_ee = V * V / re3
    t_vd = vt / rt3 * dvt
    t_ek = V / re3 * k
    qs = ((-vt * vt * vt / rt3 + V * V * V / re3) / H
          + 2.0 * (t_vv * dvt - t_ee * k)
          - H * (t_vd * dvt - t_ek * k)) / w + 2.0 * mL * inv_EA
    qh = ((t_vv - t_ee)
          - 2.0 * H * (t_vd - t_ek)
          + H * H * (dvt * dvt / rt3 - k * k / re3)) / w + (2.0 * k * mL + w * mL * mL) * inv_EA
    return -(i11 * qs + i12 * qh), -(i21 * qs + i22 * qh)


def tension_effector(H: float, V: float) -> float:
    """Tension at the end-effector end, N."""
    return math.hypot(H, V)


def tension_tower(H: float, V: float, L: float, w: float) -> float:
    """Tension at the tower end (what the winch's load cell sees), N."""
    return math.hypot(H, V + w * L)


def tension_largest(H: float, V: float, L: float, w: float) -> float:
    """Largest tension along the cable (at one of its ends, since V(sigma) = V + w sigma), N."""
    vt = V + w * L
    return math.hypot(H, vt if abs(vt) >= abs(V) else V)
