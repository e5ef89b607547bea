"""The loop's arithmetic, written once: one cable's catenary, the consistent IPK's per-cycle steps and
the consistent FPK's residual and Jacobian (``fpk_eval``, the estimator's warm Gauss-Newton step).

Every function here is plain Python on floats (``math``, scalars, preallocated rows), and the same
function objects run in two executions:

- as plain Python: the offline and cold paths always (controller/mechanics/catenary.py re-exports
  the scalar catenary functions, controller/mechanics/fpk.py and ipk.py call them), and the loop's
  per-cycle steps when the JIT is off;
- compiled by numba for the loop: :func:`compiled` applies ``numba.njit(cache=True,
  fastmath=False, nogil=True)`` to the entry points (``ENTRY_POINTS``) and registers the scalar
  functions they call (``HELPERS``) with ``numba.extending.register_jitable``, which compiles them
  into their callers and leaves the Python functions as they are for Python callers.

The JIT is off, and numba is not even imported, with CABLEBOT_NO_JIT=1, with numba's own switch
NUMBA_DISABLE_JIT=1, or where numba cannot be imported. Everything that is compiled lives in this
one file, so that numba's cache (keyed on this file's time stamp) is invalidated by any change to it.

What is promised: every function here gives the same bits in its two executions, on any x86-64
that numba compiles for (its host CPU or ``NUMBA_CPU_NAME=generic``). That holds because
``fastmath=False`` (no reassociation, no FMA contraction: every product and sum is rounded where the
text puts it, in the text's order), because the loops are written out (no numpy reduction, no BLAS,
whose kernels depend on the CPU), and because the only library calls are ``sqrt`` (correctly rounded
by IEEE 754) and ``asinh`` (the C library's, called by CPython and by numba alike). ``math.hypot`` is
not used: CPython's own algorithm and the C library's differ by an ulp in about 1 case in 200
(:func:`_hypot` writes it out). tests/test_kernels.py compares the two executions bit for bit, and
CI runs it with NUMBA_CPU_NAME=generic as well. What is *not* bit-identical is a caller that takes
another route in Python: ConsistentFPK.track's warm step with tensions calls :func:`fpk_track_step`
when compiled and numpy's J'J with LAPACK's dposv otherwise (equal within 1e-12 relative, see
fpk.py); and the allocation's residuals, which numpy computes outside the kernels (to 1e-9 N).

The workspace ``W``: one row per per-cable quantity (row indices ``R_*`` below), one column per cable.
The compiled execution gets a float64 ndarray (NROWS, n); the Python execution a list of NROWS
lists of floats (indexing a list is what Python does fastest: numpy's per-element overhead would
dominate 4-cable arithmetic). The code binds rows (``S = W[R_S]``) and indexes them, so that the
same text serves both. Allocated once by ConsistentIPK (:func:`workspace`); piqp's DenseSolver call
stays in Python.

Catenary notation (mechanics.md, "Consistent catenary model"): the span runs from the end-effector
(sigma = 0) to the tower top (sigma = L, the unstretched length). s > 0 is the horizontal distance and
h the height of the tower top above the end-effector, m. H > 0 is the horizontal tension, V the
vertical component at the end-effector end (positive = pulls the end-effector up), N. w is the weight
per metre, N/m; ``inv_EA`` = 1/EA, 1/N (0 = inextensible).
"""

from __future__ import annotations

import math
import os
from types import SimpleNamespace

import numpy as np

_asinh = math.asinh
_sqrt = math.sqrt

SPAN_RTOL = 1e-7  # solve_given_H's default relative Newton step tolerance


def _hypot(a: float, b: float) -> float:
    """sqrt(a^2 + b^2), written out: the same bits in both executions on every x86-64.

    Not ``math.hypot``: CPython computes it with its own correctly rounded algorithm and numba with the
    C library's, and the two differ by an ulp in about 1 case in 200. Two products, a sum and a
    correctly rounded square root are IEEE 754 operations that both executions perform in this order
    (no FMA contraction: fastmath is off). The arguments here are metres and newtons (|a|, |b| far
    below 1e150), where the squares can neither overflow nor underflow to a loss."""
    return _sqrt(a * a + b * b)

# Rows of the workspace W.
R_S, R_HH, R_UX, R_UY, R_LE = 0, 1, 2, 3, 4  # span s, height h (m), horizontal unit vector, chord (m)
R_H, R_V, R_L, R_K, R_ML = 5, 6, 7, 8, 9  # H, V (N), L (m), k = dV/dH, mL = dL/dH (m/N)
R_I11, R_I12, R_I21, R_I22 = 10, 11, 12, 13  # (dV, dL) = [[i11, i12], [i21, i22]] (ds, dh) at fixed H
R_TE, R_G, R_D2V, R_D2L, R_HXX, R_P = 14, 15, 16, 17, 18, 19  # T_e, dH/dx, curvatures, Hessian diagonal
R_A0, R_A1, R_A2, R_LB, R_UB = 20, 21, 22, 23, 24  # linearised equilibrium columns and bounds, in x
R_SQ, R_REF = 25, 26  # sqrt(p) (the scaling y = sqrt(p) x), reference tensions
R_TEN, R_TT, R_TLG = 27, 28, 29  # tensions at the end-effector, at the tower, the largest, N
R_AX, R_AY, R_AZ = 30, 31, 32  # the anchors (tower tops) in frame {A}, m
NROWS = 33
# The rows a warm state needs (the IPKResult's extra["state"] is a copy of the whole workspace).
STATE_ROWS = (R_S, R_HH, R_H, R_V, R_L, R_K, R_ML, R_I11, R_I12, R_I21, R_I22)


# -- one cable -------------------------------------------------------------------------------------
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
    # _asinh_diff(a, b, ra, rb, w L/H), inline (the FPK evaluates this per cable per residual in Python)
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
    with the analytic Jacobian, started from (V0, L0) when given (warm start; NaN: none) or else
    from the inextensible closed form shortened by the stretch. Newton converges quadratically, so
    a step below ``rtol`` (relative) leaves an error of the order of its square: stop there, or after
    ``max_iter`` steps (0: only evaluate; 1: the loop's one step per cable per cycle). The span
    residual returned is evaluated at the final point. (Compiled callers pass every argument.)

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
            ss, hh, _, sv, sl, _, hv, hl = span_jac(H, V, L, w, inv_EA)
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
    return V, L, dV_dH, dL_dH, i11, i12, i21, i22, it, _hypot(ss - s, hh - h)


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
    return _hypot(H, V)


def tension_tower(H: float, V: float, L: float, w: float) -> float:
    """Tension at the tower end (what the winch's load cell sees), N."""
    return _hypot(H, V + w * L)


def tension_largest(H: float, V: float, L: float, w: float) -> float:
    """Largest tension along the cable (at one of its ends, since V(sigma) = V + w sigma), N."""
    vt = V + w * L
    return _hypot(H, vt if abs(vt) >= abs(V) else V)


def solve_sym3(a00, a01, a02, a11, a12, a22, b0, b1, b2):
    """Solve the symmetric 3 x 3 system by cofactors: (ok, x0, x1, x2), ok False (and zeros) where
    it is (nearly) singular. (allocation.exact.solve_sym3 returns None there.)"""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    tr = abs(a00) + abs(a11) + abs(a22)
    if not abs(det) > 1e-13 * tr * tr * tr:  # (products, not **: no OverflowError)
        return False, 0.0, 0.0, 0.0
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    return (True, (c00 * b0 + c01 * b1 + c02 * b2) / det,
            (c01 * b0 + c11 * b1 + c12 * b2) / det,
            (c02 * b0 + c12 * b1 + c22 * b2) / det)


# -- the consistent IPK's per-cycle steps (controller/mechanics/ipk.py, ConsistentIPK) ------------------
def geometry(W, px: float, py: float, pz: float) -> None:
    """Spans s, heights h, horizontal unit vectors and chords of every cable at the pose (px, py, pz), m."""
    AX, AY, AZ = W[R_AX], W[R_AY], W[R_AZ]
    S, HH, UX, UY, LE = W[R_S], W[R_HH], W[R_UX], W[R_UY], W[R_LE]
    for i in range(len(S)):
        dx, dy = AX[i] - px, AY[i] - py
        s = _hypot(dx, dy)
        az = AZ[i]
        S[i], HH[i] = s, az - pz
        UX[i], UY[i] = dx / s, dy / s
        LE[i] = _hypot(s, az - pz)


def warm_state(W, ST, rad: float) -> bool:
    """Predict each cable's (V, L) at the new geometry from the warm state ST (a workspace of the
    previous cycle) to first order at fixed H, and take its H and sensitivities.

    False when a span or height moved more than ``rad`` m (W's V and L partly written then: the
    caller's cold state overwrites them); the first-order prediction is only good nearby, and
    from farther away the cold start (3-4 Newton steps anywhere in the workspace) is as fast.
    """
    S, HH, H, V, L, K, ML = W[R_S], W[R_HH], W[R_H], W[R_V], W[R_L], W[R_K], W[R_ML]
    I11, I12, I21, I22 = W[R_I11], W[R_I12], W[R_I21], W[R_I22]
    S0, H0, Hs, Vs, Ls, Ks, MLs = ST[R_S], ST[R_HH], ST[R_H], ST[R_V], ST[R_L], ST[R_K], ST[R_ML]
    J11, J12, J21, J22 = ST[R_I11], ST[R_I12], ST[R_I21], ST[R_I22]
    n = len(S)
    for i in range(n):
        ds, dh = S[i] - S0[i], HH[i] - H0[i]
        if abs(ds) > rad or abs(dh) > rad:
            return False
        V[i] = Vs[i] + J11[i] * ds + J12[i] * dh
        L[i] = Ls[i] + J21[i] * ds + J22[i] * dh
    for i in range(n):
        H[i], K[i], ML[i] = Hs[i], Ks[i], MLs[i]
        I11[i], I12[i], I21[i], I22[i] = J11[i], J12[i], J21[i], J22[i]
    return True


def linearise(W, As, b, lbs, ubs, refs, lam, w: float, inv_EA: float, bx: float, by: float, bz: float,
              tmin: float, tmax: float, hmin_H: float, curv: bool, has_ref: bool, pmin: float, pmax: float) -> int:
    """The allocation of one Newton (SQP) step: each cable linearised in x = T_e, the Hessian's
    diagonal (``curv``: the curvature term, for the |x - ref| allocators) and the scaled problem.

    For the current H each cable's H(x), V(x) give columns (a0, a1, a2) = g (ux, uy, k) of the
    equilibrium A x = b and the bounds on the largest tension linearised (exact slope: Newton on the
    bound too). The Newton QP  min 1/2 (x - x_k)' P (x - x_k) + (x_k - ref)' (x - x_k), P = diag(p),
    is  min 1/2 (x - q)' P (x - q)  with q = x_k + (ref - x_k)/p; in y = sqrt(p) x it is the
    allocators' own  min 1/2 |y - sqrt(p) q|^2  s.t. (A / sqrt(p)) y = b, sqrt(p) lb <= y <= sqrt(p) ub:
    written to As (3, n), b (3), lbs, ubs, refs (n). Returns -1, or the index of the first cable
    whose state is not finite (a diverged iterate, at poses outside the workspace; nothing after
    it is written then).
    """
    H, V, L, K, ML = W[R_H], W[R_V], W[R_L], W[R_K], W[R_ML]
    I11, I12, I21, I22 = W[R_I11], W[R_I12], W[R_I21], W[R_I22]
    TE, G, UX, UY = W[R_TE], W[R_G], W[R_UX], W[R_UY]
    D2V, D2L, HXX = W[R_D2V], W[R_D2L], W[R_HXX]
    A0, A1, A2, LB, UB = W[R_A0], W[R_A1], W[R_A2], W[R_LB], W[R_UB]
    n = len(H)
    for i in range(n):
        Hc, Vc, Lc, k, mL = H[i], V[i], L[i], K[i], ML[i]
        te = _hypot(Hc, Vc)
        if not (0.0 < te < 1e300 and abs(Vc * k) < 1e300 and abs(Lc) < 1e300):
            return i
        dte = (Hc + Vc * k) / te  # dT_e/dH along the cable through the fixed (s, h)
        if dte < 1e-6:
            dte = 1e-6  # T_e must grow with H on the branch we use; guard the division
        g = 1.0 / dte  # dH/dx
        TE[i], G[i] = te, g
        c0 = Hc - te * g  # H = c0 + g x
        cz = Vc - k * te * g  # V = cz + k g x
        ux, uy = UX[i], UY[i]
        A0[i], A1[i], A2[i] = g * ux, g * uy, g * k
        bx -= c0 * ux
        by -= c0 * uy
        bz -= cz
        if curv:
            # Second derivatives of H(x) and V(x): the curvature of cable i's contribution
            # c_i(x_i) = (H u, V) to the equilibrium (the problem is separable per cable).
            d2V, d2L = curvature_given_H(Hc, Vc, Lc, k, mL, I11[i], I12[i], I21[i], I22[i], w, inv_EA)
            x2 = (1.0 + k * k + Vc * d2V - dte * dte) / te  # d2T_e/dH2
            D2V[i], D2L[i], HXX[i] = d2V, d2L, -x2 * g * g * g
        else:
            D2V[i] = 0.0
            D2L[i] = 0.0
            HXX[i] = 0.0
        vt = Vc + w * Lc
        if abs(vt) >= abs(Vc):
            tl = _hypot(Hc, vt)
            slope = (Hc + vt * (k + w * mL)) / tl * g
        else:
            tl, slope = te, 1.0
        if not slope > 1e-3:
            slope = 1.0
        lo = te + (tmin - tl) / slope
        hmin = te - (Hc - hmin_H) / g  # keep H > 0
        LB[i] = lo if lo > hmin else hmin
        UB[i] = te + (tmax - tl) / slope
    b[0], b[1], b[2] = bx, by, bz
    SQ, REF = W[R_SQ], W[R_REF]
    if curv:
        _hessian(W, lam, has_ref, pmin, pmax)
        P = W[R_P]
        for i in range(n):
            p = P[i]
            si = _sqrt(p)
            SQ[i] = si
            te = TE[i]
            r = REF[i] if has_ref else 0.0
            refs[i] = si * (te + (r - te) / p)
            As[0, i] = A0[i] / si
            As[1, i] = A1[i] / si
            As[2, i] = A2[i] / si
            lbs[i] = LB[i] * si
            ubs[i] = UB[i] * si
    else:
        for i in range(n):
            SQ[i] = 1.0
            refs[i] = REF[i] if has_ref else 0.0
            As[0, i] = A0[i]
            As[1, i] = A1[i]
            As[2, i] = A2[i]
            lbs[i] = LB[i]
            ubs[i] = UB[i]
    return -1


def _hessian(W, lam, has_ref: bool, pmin: float, pmax: float) -> None:
    """The Lagrangian Hessian's diagonal p (in x, row P) from least-squares multipliers lam at x_k.

    Stationarity (x - ref) + A' lam = 0 on the cables not at a bound gives lam; then
    p_i = 1 + lam . c_i''(x_i) with c_i'' = (u_i H'', V'') (H'' = d2H/dx2, V'' = d2V/dx2), kept in
    [pmin, pmax]. At a solution with one bound active its cable's p does not matter (the step there
    is fixed by the constraints), so a cable at a bound only leaves the estimate.
    """
    TE, REF, LB, UB = W[R_TE], W[R_REF], W[R_LB], W[R_UB]
    A0, A1, A2 = W[R_A0], W[R_A1], W[R_A2]
    n = len(TE)
    m00 = m01 = m02 = m11 = m12 = m22 = r0 = r1 = r2 = 0.0
    free = 0
    for sweep in range(2):
        for i in range(n):
            te = TE[i]
            tol = 1e-7 * (1.0 + te)
            if sweep == 0 and not (LB[i] + tol < te < UB[i] - tol):
                continue
            a0, a1, a2 = A0[i], A1[i], A2[i]
            gi = te - (REF[i] if has_ref else 0.0)
            m00 += a0 * a0
            m01 += a0 * a1
            m02 += a0 * a2
            m11 += a1 * a1
            m12 += a1 * a2
            m22 += a2 * a2
            r0 -= a0 * gi
            r1 -= a1 * gi
            r2 -= a2 * gi
            free += 1
        if free >= 3:
            break
        # Fewer than 3 cables off their bounds (a far-off iterate): use them all.
        m00 = m01 = m02 = m11 = m12 = m22 = r0 = r1 = r2 = 0.0
        free = 0
    ok, lx, ly, lz = solve_sym3(m00, m01, m02, m11, m12, m22, r0, r1, r2)
    if not ok:
        lx, ly, lz = 0.0, 0.0, 0.0
    lam[0], lam[1], lam[2] = lx, ly, lz
    G, K, HXX, D2V, UX, UY, P = W[R_G], W[R_K], W[R_HXX], W[R_D2V], W[R_UX], W[R_UY], W[R_P]
    for i in range(n):
        g, k, hxx = G[i], K[i], HXX[i]
        vxx = D2V[i] * g * g + k * hxx
        p = 1.0 + (lx * UX[i] + ly * UY[i]) * hxx + lz * vxx
        P[i] = pmin if not p > pmin else (pmax if p > pmax else p)


def unscale(W, y, x, has_ref: bool):
    """Back from y = sqrt(p) x to x (written to x): returns (the largest bound violation in x, N,
    the objective |x - ref|^2 or |x|^2, N^2)."""
    SQ, LB, UB, REF = W[R_SQ], W[R_LB], W[R_UB], W[R_REF]
    n = len(SQ)
    for i in range(n):
        x[i] = y[i] / SQ[i]
    viol = 0.0
    for i in range(n):
        v = LB[i] - x[i]
        v2 = x[i] - UB[i]
        if v2 > v:  # (max(v, v2) exactly)
            v = v2
        if v > viol:
            viol = v
    obj = 0.0
    for i in range(n):
        d = x[i] - REF[i] if has_ref else x[i]
        obj += d * d
    return viol, obj


def finish(W, ITERS, x, w: float, inv_EA: float, hmin_H: float, inner: int, rtol: float):
    """H from the allocation x (end-effector tensions, N), then each cable's catenary (V, L) by
    ``inner`` Newton steps from the second-order prediction, its sensitivities, and its tensions at
    both ends and the largest (rows TEN, TT, TLG); ITERS[i] += the cable's Newton iterations.

    Returns (step scale alpha, largest span residual m, net cable force on the end-effector
    fx, fy, fz N).
    """
    S, HH, UX, UY = W[R_S], W[R_HH], W[R_UX], W[R_UY]
    H, V, L, K, ML = W[R_H], W[R_V], W[R_L], W[R_K], W[R_ML]
    I11, I12, I21, I22 = W[R_I11], W[R_I12], W[R_I21], W[R_I22]
    TE, G, HXX, D2V, D2L = W[R_TE], W[R_G], W[R_HXX], W[R_D2V], W[R_D2L]
    TEN, TT, TLG = W[R_TEN], W[R_TT], W[R_TLG]
    n = len(H)
    # Safeguard for far-off iterates (cold starts at the workspace's edges, where the straight-line
    # guess leaves long cables slack): scale the whole step so that no H more than doubles or
    # falls below half. Near the solution the factor is 1 and the Newton step is taken whole.
    alpha = 1.0
    for i in range(n):
        dH = (x[i] - TE[i]) * G[i]
        cap = H[i] if dH > 0.0 else 0.5 * H[i]
        if abs(dH) * alpha > cap:
            alpha = cap / abs(dH)
    fx = fy = fz = 0.0
    span_res = 0.0
    for i in range(n):
        dx = (x[i] - TE[i]) * alpha
        # H(x) to second order (the first-order map alone would leave an O(dx^2) error), the
        # second-order term only where it is a correction (it is not, far from the solution).
        dH = dx * G[i]
        d2 = 0.5 * HXX[i] * dx * dx
        if abs(d2) <= 0.25 * abs(dH):
            dH += d2
        H0 = H[i]
        Hc = H0 + dH
        if Hc < hmin_H:
            Hc = hmin_H
            dH = Hc - H0
        V0 = V[i] + (K[i] + 0.5 * D2V[i] * dH) * dH
        L0 = L[i] + (ML[i] + 0.5 * D2L[i] * dH) * dH
        # One Newton step per cable per outer iteration in the loop: the outer loop is itself a
        # Newton on the whole system, and the span residual is part of its convergence test.
        Vc, Lc, k, mL, i11, i12, i21, i22, it, sr = solve_given_H(Hc, S[i], HH[i], w, inv_EA, V0, L0, rtol, inner)
        H[i], V[i], L[i], K[i], ML[i] = Hc, Vc, Lc, k, mL
        I11[i], I12[i], I21[i], I22[i] = i11, i12, i21, i22
        ITERS[i] += it
        if sr > span_res:  # (max(span_res, sr), NaN included)
            span_res = sr
        fx += Hc * UX[i]
        fy += Hc * UY[i]
        fz += Vc
        TEN[i] = tension_effector(Hc, Vc)
        TT[i] = tension_tower(Hc, Vc, Lc, w)
        TLG[i] = tension_largest(Hc, Vc, Lc, w)
    return alpha, span_res, fx, fy, fz


# -- the loop's fused step (ConsistentIPK.step_allocate / step_finish) ------------------------------------
# PAR, the step's scalar parameters (float64, one array so that a call passes few arguments: numba's
# dispatch costs ~60 ns per argument, as much as a cable's linearisation):
P_PX, P_PY, P_PZ, P_RAD, P_W, P_IEA = 0, 1, 2, 3, 4, 5  # pose (m), warm radius (m), w (N/m), 1/EA (1/N)
P_BX, P_BY, P_BZ, P_TMIN, P_TMAX, P_HMIN = 6, 7, 8, 9, 10, 11  # wrench b (N), tension bounds (N), H floor (N)
P_PMIN, P_PMAX, P_CURV, P_HASREF, P_BIG = 12, 13, 14, 15, 16  # Hessian clamp, flags (0/1), piqp's "no bound"
P_TOLCAP, P_INNER, P_RTOL, P_POLISH = 17, 18, 19, 20  # capped-QP acceptance (N; 0: none), Newton steps, tol
NPAR = 21
# Q, the allocation's data in one buffer (its slices are the arrays ConsistentIPK and piqp's
# DenseSolver.update use): piqp's c (n), A (3 x n, column-major), b (3), x_l (n), x_u (n); then the
# IPK's scaled problem As (3 x n, column-major), b (3), lbs, ubs, refs (n each) and the multipliers
# lam (3). B, a result buffer (NROWS + 3, n): the workspace's copy (rows 0..NROWS-1, the warm
# state), the allocation's x (row NROWS), the pose (row NROWS + 1, first 3) and lam (row NROWS + 2).


def q_size(n: int) -> int:
    """Length of the Q buffer for n cables."""
    return 12 * n + 9


def q_views(Q, n: int):
    """The arrays in Q: (c, A, b, x_l, x_u) of piqp, then (As, b, lbs, ubs, refs, lam) of the IPK."""
    o = 6 * n + 3
    return (Q[0:n], Q[n:4 * n].reshape((n, 3)).T, Q[4 * n:4 * n + 3], Q[4 * n + 3:5 * n + 3],
            Q[5 * n + 3:6 * n + 3], Q[o:o + 3 * n].reshape((n, 3)).T, Q[o + 3 * n:o + 3 * n + 3],
            Q[o + 3 * n + 3:o + 4 * n + 3], Q[o + 4 * n + 3:o + 5 * n + 3], Q[o + 5 * n + 3:o + 6 * n + 3],
            Q[o + 6 * n + 3:o + 6 * n + 6])


def loop_allocate(W, ST, ITERS, PAR, Q) -> int:
    """The allocate stage of the loop's step in one call: :func:`geometry` at the pose, the warm
    prediction from the previous cycle's state ST (:func:`warm_state`), :func:`linearise` (into the
    IPK's arrays in Q, as ConsistentIPK.allocate) and piqp's data in Q (c = -refs, the bounds
    clipped to +-PAR[P_BIG] as QPAllocator does; NaN kept). ITERS is zeroed.

    Returns -1 (Q ready for piqp), -2 (the warm state is too far: the caller starts cold) or the
    index of the first cable whose state is not finite (nothing written to piqp's data then)."""
    n = len(ITERS)
    c, A, qb, xl, xu, As, b, lbs, ubs, refs, lam = q_views(Q, n)
    for i in range(n):
        ITERS[i] = 0
    geometry(W, PAR[P_PX], PAR[P_PY], PAR[P_PZ])
    if not warm_state(W, ST, PAR[P_RAD]):
        return -2
    bad = linearise(W, As, b, lbs, ubs, refs, lam, PAR[P_W], PAR[P_IEA], PAR[P_BX], PAR[P_BY], PAR[P_BZ],
                    PAR[P_TMIN], PAR[P_TMAX], PAR[P_HMIN], PAR[P_CURV] != 0.0, PAR[P_HASREF] != 0.0,
                    PAR[P_PMIN], PAR[P_PMAX])
    if bad >= 0:
        return bad
    big = PAR[P_BIG]
    for i in range(n):
        c[i] = -refs[i]
        A[0, i], A[1, i], A[2, i] = As[0, i], As[1, i], As[2, i]
        lo, hi = lbs[i], ubs[i]
        xl[i] = big if lo > big else (-big if lo < -big else lo)
        xu[i] = big if hi > big else (-big if hi < -big else hi)
    qb[0], qb[1], qb[2] = b[0], b[1], b[2]
    return -1


def loop_finish(W, ITERS, y, code: int, PAR, Q, B, BITERS):
    """The IPK stage of the loop's step in one call, on piqp's solution y (scaled, status ``code``
    in the Solution's codes): the residuals of the scaled QP (|As y - b|, 2-norm; the largest bound
    violation), the capped QP's acceptance (a MAX_ITER_REACHED result whose residuals are below
    PAR[P_TOLCAP] N counts as solved), then, when the result is usable as it is (solved, residuals
    within 1e-6 relative as Solution.ok, finite, and no bound within the polishing distance, where
    ConsistentIPK polishes with the exact allocator): :func:`unscale` into B's x, :func:`finish`,
    and the result's copies into B (the workspace, the pose, lam) and BITERS (ITERS).

    Returns (flag, code, eq, viol, obj, alpha, span_res, fx, fy, fz, ok_x): flag 0 = finished (W, B
    written; viol and obj in x; ok_x: Solution.ok of the unscaled x); 1 = the general path must take
    the solution y (nothing written; eq and viol of y)."""
    n = len(ITERS)
    _, _, _, _, _, As, b, lbs, ubs, _, lam = q_views(Q, n)
    sq = 0.0
    for r in range(3):
        e = -b[r]
        for i in range(n):
            e += As[r, i] * y[i]
        sq += e * e
    eq = _sqrt(sq)
    viol = 0.0
    ymax = 0.0
    near = False
    finite = True
    ptol = PAR[P_POLISH]
    for i in range(n):
        yi = y[i]
        if not (abs(yi) < math.inf):
            finite = False
        lo, hi = lbs[i], ubs[i]
        v = lo - yi
        v2 = yi - hi
        if v2 > v:
            v = v2
        if v > viol:
            viol = v
        if abs(yi) > ymax:
            ymax = abs(yi)
        tol = ptol * (1.0 + abs(yi))
        if yi - lo <= tol or hi - yi <= tol:
            near = True
    tcap = PAR[P_TOLCAP]
    tol_eq = 1e-6
    if code == -1 and tcap > 0.0 and eq <= tcap and viol <= tcap and finite:
        code = 1  # MAX_ITER_REACHED accepted: the residuals pass (QPAllocator's accept_capped_tol)
        if tcap > tol_eq:
            tol_eq = tcap
    scale = 1.0 + ymax
    if not (code == 1 and finite and not near and eq <= tol_eq * scale and viol <= 1e-6 * scale):
        return 1, code, eq, viol, math.nan, 1.0, 0.0, 0.0, 0.0, 0.0, False
    nr = len(W)
    x = B[nr]
    viol, obj = unscale(W, y, x, PAR[P_HASREF] != 0.0)
    xmax = 0.0
    for i in range(n):
        if abs(x[i]) > xmax:
            xmax = abs(x[i])
    ok_x = eq <= tol_eq * (1.0 + xmax) and viol <= 1e-6 * (1.0 + xmax)  # Solution.ok in x
    alpha, span_res, fx, fy, fz = finish(W, ITERS, x, PAR[P_W], PAR[P_IEA], PAR[P_HMIN], int(PAR[P_INNER]),
                                         PAR[P_RTOL])
    for r in range(nr):
        Wr, Br = W[r], B[r]
        for i in range(n):
            Br[i] = Wr[i]
    for i in range(n):
        BITERS[i] = ITERS[i]
    Bp, Bl = B[nr + 1], B[nr + 2]
    Bp[0], Bp[1], Bp[2] = PAR[P_PX], PAR[P_PY], PAR[P_PZ]
    Bl[0], Bl[1], Bl[2] = lam[0], lam[1], lam[2]
    return 0, code, eq, viol, obj, alpha, span_res, fx, fy, fz, ok_x


def chords(W, px: float, py: float, pz: float, out) -> None:
    """The straight-line IPK: each cable's chord |P_i - p| (m) into out (anchors: W's rows AX, AY, AZ)."""
    AX, AY, AZ = W[R_AX], W[R_AY], W[R_AZ]
    for i in range(len(out)):
        dx, dy, dz = AX[i] - px, AY[i] - py, AZ[i] - pz
        out[i] = _sqrt(dx * dx + dy * dy + dz * dz)


# -- the two executions ----------------------------------------------------------------------------
# -- the consistent FPK's residual and Jacobian -----------------------------------------------------
def norm2(r) -> float:
    """The 2-norm of the sequence r, scaled by its largest magnitude (no overflow or underflow;
    inf if any entry is infinite, else nan if any is nan), as math.hypot(*r) does."""
    m = 0.0
    bad = False
    for v in r:
        a = abs(v)
        if a > m:
            m = a
        elif not a == a:
            bad = True
    if m == math.inf:
        return math.inf
    if bad:
        return math.nan
    if m == 0.0:
        return 0.0
    acc = 0.0
    for v in r:
        q = v / m
        acc += q * q
    return m * _sqrt(acc)


def fpk_eval(z, L, Tm, with_t: bool, jac: bool, AX, AY, AZ, w: float, inv_EA: float, wl: float, wf: float,
             wt: float, bx: float, by: float, bz: float, rl, Jl) -> float:
    """:func:`fpk_residual` (the entry point)."""
    return fpk_residual(z, L, Tm, with_t, jac, AX, AY, AZ, w, inv_EA, wl, wf, wt, bx, by, bz, rl, Jl)


def fpk_track_step(z, zt, L, Tm, AX, AY, AZ, w: float, inv_EA: float, wl: float, wf: float, wt: float,
                   bx: float, by: float, bz: float, rl, Jl, N, g, big: float):
    """The consistent FPK's warm Gauss-Newton step with tensions (ConsistentFPK.track), in one call:
    the weighted residual and Jacobian at z (:func:`fpk_residual`), the normal equations J'J d = J'r
    (N: nu*nu scratch, row-major; g: nu) solved by Cholesky, zt := z - d, and the residual at zt
    (no Jacobian; rl then holds it). Returns (code, norm0, norm1): code 0 = a step within ``big``
    (m, per pose axis) keeping every H > 0, norm1 its residual; 1 = the residual at z is not finite;
    2 = J'J is not positive definite or the step is not finite; 3 = the step is too large or
    leaves some H <= 0. The caller decides acceptance (the residual must not grow)."""
    nu = len(z)
    n = len(L)
    rows = len(rl)
    norm0 = fpk_residual(z, L, Tm, True, True, AX, AY, AZ, w, inv_EA, wl, wf, wt, bx, by, bz, rl, Jl)
    if not math.isfinite(norm0):
        return 1, norm0, math.nan
    for a in range(nu):
        acc = 0.0
        for r in range(rows):
            acc += Jl[r * nu + a] * rl[r]
        g[a] = acc
        for b in range(a, nu):
            acc = 0.0
            for r in range(rows):
                acc += Jl[r * nu + a] * Jl[r * nu + b]
            N[a * nu + b] = acc
            N[b * nu + a] = acc
    # Cholesky N = C C' in place (lower triangle), then C y = g, C' d = y (d in g).
    for j in range(nu):
        d = N[j * nu + j]
        for k in range(j):
            d -= N[j * nu + k] * N[j * nu + k]
        if not d > 0.0:
            return 2, norm0, math.nan
        cj = _sqrt(d)
        N[j * nu + j] = cj
        for i in range(j + 1, nu):
            acc = N[i * nu + j]
            for k in range(j):
                acc -= N[i * nu + k] * N[j * nu + k]
            N[i * nu + j] = acc / cj
    for i in range(nu):
        acc = g[i]
        for k in range(i):
            acc -= N[i * nu + k] * g[k]
        g[i] = acc / N[i * nu + i]
    for i in range(nu - 1, -1, -1):
        acc = g[i]
        for k in range(i + 1, nu):
            acc -= N[k * nu + i] * g[k]
        g[i] = acc / N[i * nu + i]
    tot = 0.0
    for i in range(nu):
        tot += g[i]
    if not math.isfinite(tot):
        return 2, norm0, math.nan
    # d solves J'J d = J'r (the sign folded in): the Gauss-Newton step is -d.
    ok = abs(g[0]) <= big and abs(g[1]) <= big and abs(g[2]) <= big
    for j in range(nu):
        zt[j] = z[j] - g[j]
    for i in range(n):
        if not zt[3 + i] > 0.0:
            ok = False
    if not ok:
        return 3, norm0, math.nan
    norm1 = fpk_residual(zt, L, Tm, True, False, AX, AY, AZ, w, inv_EA, wl, wf, wt, bx, by, bz, rl, Jl)
    return 0, norm0, norm1


def fpk_residual(z, L, Tm, with_t: bool, jac: bool, AX, AY, AZ, w: float, inv_EA: float, wl: float, wf: float,
                 wt: float, bx: float, by: float, bz: float, rl, Jl) -> float:
    """The consistent FPK's weighted residual at z = [p (m), H_i, V_i (N)] into rl (rows: 2n spans
    (s, h) per cable, 3 equilibrium (sum of the cables' forces minus (bx, by, bz)), with ``with_t``
    n tower tensions minus Tm), and with ``jac`` its Jacobian into Jl (row-major, 3 + 2n columns;
    the sparsity pattern is fixed, so entries never written keep their zeros). Returns the weighted
    residual's 2-norm. Weights: wl spans (1/m), wf forces (1/N), wt tensions (1/N). L: unstretched
    lengths (m); AX, AY, AZ: the anchors, frame {A}; Tm is not read without ``with_t``."""
    n = len(L)
    nu = 3 + 2 * n
    px = z[0]
    py = z[1]
    pz = z[2]
    e = 2 * n
    fx = 0.0
    fy = 0.0
    fz = 0.0
    exx = 0.0
    exy = 0.0
    eyy = 0.0
    be0 = e * nu
    be1 = (e + 1) * nu
    be2 = (e + 2) * nu
    for i in range(n):
        H = z[3 + i]
        V = z[3 + n + i]
        Li = L[i]
        dx = AX[i] - px
        dy = AY[i] - py
        s = _hypot(dx, dy)
        ux = dx / s
        uy = dy / s
        if jac:
            ss, hh, sH, sV, _sL, hH, hV, _hL = span_jac(H, V, Li, w, inv_EA)
            b = 2 * i * nu
            Jl[b] = ux * wl
            Jl[b + 1] = uy * wl
            Jl[b + 3 + i] = sH * wl
            Jl[b + 3 + n + i] = sV * wl
            b += nu
            Jl[b + 2] = wl
            Jl[b + 3 + i] = hH * wl
            Jl[b + 3 + n + i] = hV * wl
            Jl[be0 + 3 + i] = ux * wf
            Jl[be1 + 3 + i] = uy * wf
            Jl[be2 + 3 + n + i] = wf
            # d u / d p (horizontal): du_x/dpx = -uy^2/s, du_x/dpy = ux uy/s, du_y/dpy = -ux^2/s.
            q = H / s
            exx -= q * uy * uy
            exy += q * ux * uy
            eyy -= q * ux * ux
        else:
            ss, hh = span(H, V, Li, w, inv_EA)
        rl[2 * i] = (ss - s) * wl
        rl[2 * i + 1] = (hh - (AZ[i] - pz)) * wl
        fx += H * ux
        fy += H * uy
        fz += V
        if with_t:
            vt = V + w * Li
            tt = _hypot(H, vt)
            k = e + 3 + i
            rl[k] = (tt - Tm[i]) * wt
            if jac:
                Jl[k * nu + 3 + i] = H / tt * wt
                Jl[k * nu + 3 + n + i] = vt / tt * wt
    rl[e] = (fx - bx) * wf
    rl[e + 1] = (fy - by) * wf
    rl[e + 2] = (fz - bz) * wf
    if jac:
        Jl[be0] = exx * wf
        Jl[be0 + 1] = exy * wf
        Jl[be1] = exy * wf
        Jl[be1 + 1] = eyy * wf
    return norm2(rl)


# -- the payload estimator's arithmetic ------------------------------------------------------------
def tension_consistency(H, V, L, T, AX, AY, px: float, py: float, w: float, inv_EA: float):
    """The tower tensions' disagreement among themselves (4 cables): (ok, value) with value =
    n'(T - T(p, L)) / |n| (N), n the left null vector of G = dT/dp (4 x 3), n_i = (-1)^i det(G
    without row i); ok False when G has no null vector (|n| = 0). H, V: the FPK's end forces (N),
    L: unstretched lengths (m), T: the measured tower tensions (N), AX, AY: the anchors (m, {A}),
    (px, py) the pose's horizontal position (m). Per cable, dT/dp = (dT/dH, dT/dV) (-J_HV^-1 J_p)
    of its span equations (controller/loop/estimator.py, PayloadEstimator._consistency)."""
    g00 = g01 = g02 = g10 = g11 = g12 = g20 = g21 = g22 = g30 = g31 = g32 = 0.0
    r0 = r1 = r2 = r3 = 0.0
    for i in range(4):
        Li = L[i]
        _s, _h, sH, sV, _sL, hH, hV, _hL = span_jac(H[i], V[i], Li, w, inv_EA)
        dx = AX[i] - px
        dy = AY[i] - py
        s = _hypot(dx, dy)
        ux = dx / s
        uy = dy / s
        # span residuals (s(H,V) - s_geo(p), h(H,V) - h_geo(p)): d s_geo/dp = (-ux, -uy, 0), d h_geo/dp = (0, 0, -1)
        det = sH * hV - sV * hH
        vt = V[i] + w * Li
        tt = _hypot(H[i], vt)
        tH = H[i] / tt
        tV = vt / tt
        # (dH, dV) = J_HV^-1 (ds_geo, dh_geo): d(H,V)/dp_x = inv @ (-ux, 0), /dp_y = inv @ (-uy, 0), /dp_z = inv @ (0, -1)
        i11 = hV / det
        i12 = -sV / det
        i21 = -hH / det
        i22 = sH / det
        a = tH * (i11 * -ux) + tV * (i21 * -ux)
        b = tH * (i11 * -uy) + tV * (i21 * -uy)
        c = tH * (i12 * -1.0) + tV * (i22 * -1.0)
        r = T[i] - tt
        if i == 0:
            g00, g01, g02, r0 = a, b, c, r
        elif i == 1:
            g10, g11, g12, r1 = a, b, c, r
        elif i == 2:
            g20, g21, g22, r2 = a, b, c, r
        else:
            g30, g31, g32, r3 = a, b, c, r
    n0 = _det3(g10, g11, g12, g20, g21, g22, g30, g31, g32)
    n1 = -_det3(g00, g01, g02, g20, g21, g22, g30, g31, g32)
    n2 = _det3(g00, g01, g02, g10, g11, g12, g30, g31, g32)
    n3 = -_det3(g00, g01, g02, g10, g11, g12, g20, g21, g22)
    nn = _sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
    if not nn > 0.0:
        return False, 0.0
    return True, (n0 * r0 + n1 * r1 + n2 * r2 + n3 * r3) / nn


def _det3(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float, c0: float, c1: float,
          c2: float) -> float:
    """det of the 3 x 3 matrix with rows a, b, c (first-row cofactors)."""
    return a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)


def inv3(S, out) -> bool:
    """:func:`adjugate_inverse3` (the entry point: filterpy's ``inv`` hook calls it)."""
    return adjugate_inverse3(S, out)


def adjugate_inverse3(S, out) -> bool:
    """out := S^-1 for a 3 x 3 matrix S (the Kalman filter's innovation covariance) by its adjugate;
    False (out untouched) when det S is 0 or not finite."""
    a, b, c = S[0, 0], S[0, 1], S[0, 2]
    d, e, f = S[1, 0], S[1, 1], S[1, 2]
    g, h, k = S[2, 0], S[2, 1], S[2, 2]
    c00 = e * k - f * h
    c01 = f * g - d * k
    c02 = d * h - e * g
    det = a * c00 + b * c01 + c * c02
    if det == 0.0 or not math.isfinite(det):
        return False
    r = 1.0 / det
    out[0, 0] = c00 * r
    out[1, 0] = c01 * r
    out[2, 0] = c02 * r
    out[0, 1] = (c * h - b * k) * r
    out[1, 1] = (a * k - c * g) * r
    out[2, 1] = (b * g - a * h) * r
    out[0, 2] = (b * f - c * e) * r
    out[1, 2] = (c * d - a * f) * r
    out[2, 2] = (a * e - b * d) * r
    return True


def kf_predict(F, B, u, Q, x, P, T, xn) -> None:
    """A Kalman filter's prediction in filterpy's arithmetic (KalmanFilter.predict, fading memory 1):
    x := F x + B u, P := F P F' + Q, in place (x (n, 1), P (n, n)); B (n, k), u (k, 1) (B = 0 for no
    control input); T (n, n) and xn (n) scratch."""
    n = P.shape[0]
    for i in range(n):
        acc = 0.0
        for k in range(n):
            acc += F[i, k] * x[k, 0]
        bu = 0.0
        for j in range(B.shape[1]):
            bu += B[i, j] * u[j, 0]
        xn[i] = acc + bu
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += F[i, k] * P[k, j]
            T[i, j] = acc
    for i in range(n):
        x[i, 0] = xn[i]
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += T[i, k] * F[j, k]
            P[i, j] = acc + Q[i, j]


def position_nis(x, P, z, R, S, SI) -> float:
    """The normalised innovation squared y' S^-1 y of a position measurement z (3, 1) of the state's
    first 3 components (H = [I 0]) against the prior x (n, 1), P (n, n), with noise R (3, 3), without
    updating anything (a validation gate); S, SI (3, 3) scratch. nan when S is singular."""
    for i in range(3):
        for j in range(3):
            S[i, j] = P[i, j] + R[i, j]
    if not adjugate_inverse3(S, SI):
        return math.nan
    y0 = z[0, 0] - x[0, 0]
    y1 = z[1, 0] - x[1, 0]
    y2 = z[2, 0] - x[2, 0]
    return (y0 * (SI[0, 0] * y0 + SI[0, 1] * y1 + SI[0, 2] * y2) + y1 * (SI[1, 0] * y0 + SI[1, 1] * y1 + SI[1, 2] * y2)
            + y2 * (SI[2, 0] * y0 + SI[2, 1] * y1 + SI[2, 2] * y2))


def kf_update_position(x, P, z, R, y, S, SI, K, T) -> float:
    """A Kalman filter's measurement update for a measurement of the state's first 3 components
    (H = [I 0]) in filterpy's arithmetic (KalmanFilter.update, Joseph form), then P symmetrised:
    y = z - H x, S = H P H' + R, SI = S^-1, K = P H' SI, x += K y, P = (I - K H) P (I - K H)' + K R K',
    P := (P + P')/2. x (n, 1) and P (n, n) are updated in place; y (3, 1), S, SI (3, 3), K (n, 3)
    receive what filterpy keeps; T (n, n) is scratch. Returns the NIS y' SI y, or nan with nothing
    changed when S is singular or not finite."""
    n = P.shape[0]
    for i in range(3):
        y[i, 0] = z[i, 0] - x[i, 0]
        for j in range(3):
            S[i, j] = P[i, j] + R[i, j]
    if not adjugate_inverse3(S, SI):
        return math.nan
    for i in range(n):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += P[i, k] * SI[k, j]
            K[i, j] = acc
    for i in range(n):
        acc = 0.0
        for k in range(3):
            acc += K[i, k] * y[k, 0]
        x[i, 0] = x[i, 0] + acc
    # T := (I - K H) P, then P := T (I - K H)' + K R K' (rows of I - K H: e_i' - K_i, in the first 3 columns).
    for i in range(n):
        for j in range(n):
            acc = P[i, j]
            for k in range(3):
                acc -= K[i, k] * P[k, j]
            T[i, j] = acc
    for i in range(n):
        for j in range(i, n):
            acc = T[i, j]
            for k in range(3):
                acc -= T[i, k] * K[j, k]
            kr = 0.0
            for a in range(3):
                ka = 0.0
                for b in range(3):
                    ka += K[i, b] * R[b, a]
                kr += ka * K[j, a]
            if j == i:
                P[i, i] = acc + kr
            else:
                # (the mirror entry in the same order: T (I-KH)' and K R K' transposed)
                acc2 = T[j, i]
                for k in range(3):
                    acc2 -= T[j, k] * K[i, k]
                kr2 = 0.0
                for a in range(3):
                    ka = 0.0
                    for b in range(3):
                        ka += K[j, b] * R[b, a]
                    kr2 += ka * K[i, a]
                v = 0.5 * ((acc + kr) + (acc2 + kr2))
                P[i, j] = v
                P[j, i] = v
    nis = 0.0
    for j in range(3):
        t = 0.0
        for i in range(3):
            t += y[i, 0] * SI[i, j]
        nis += t * y[j, 0]
    return nis


ENTRY_POINTS = (geometry, warm_state, linearise, unscale, finish, fpk_eval, tension_consistency, inv3,
                kf_update_position, position_nis, fpk_track_step, kf_predict, loop_allocate, loop_finish, chords)
HELPERS = (_hypot, _asinh_diff, span, span_jac, inextensible_given_H, solve_sym3, solve_given_H, curvature_given_H,
           tension_effector, tension_tower, tension_largest, _hessian, norm2, _det3, adjugate_inverse3, fpk_residual,
           # (entry points that the fused step calls: compiled into it as well)
           geometry, warm_state, linearise, unscale, finish, q_views)

# The entry points as plain Python (the same function objects).
PYTHON = SimpleNamespace(**{f.__name__: f for f in ENTRY_POINTS})

_COMPILED: list = []  # [namespace] once compiled in this process


def jit_off_reason() -> str | None:
    """Why the compiled execution is off ("CABLEBOT_NO_JIT=1", "NUMBA_DISABLE_JIT", "numba not
    importable"), or None when it is available. Read at each call (tests switch it)."""
    if os.environ.get("CABLEBOT_NO_JIT", "") == "1":
        return "CABLEBOT_NO_JIT=1"
    if os.environ.get("NUMBA_DISABLE_JIT", "0").strip() not in ("", "0"):
        return "NUMBA_DISABLE_JIT"
    if _COMPILED:
        return None
    try:
        import numba  # noqa: F401
    except ImportError:
        return "numba not importable"
    return None


def compiled() -> SimpleNamespace | None:
    """The entry points compiled by numba (compiled, or loaded from numba's cache beside this file,
    and called once with the IPK's argument types so that no cycle ever pays for compilation), or
    None when the JIT is off (:func:`jit_off_reason`). Call it at construction, never on a cycle."""
    if jit_off_reason() is not None:
        return None
    if not _COMPILED:
        import numba
        from numba.extending import register_jitable

        for f in HELPERS:
            register_jitable(f)  # (returns f itself: Python callers keep the plain function)
        jit = numba.njit(cache=True, fastmath=False, nogil=True)
        ns = SimpleNamespace(**{f.__name__: jit(f) for f in ENTRY_POINTS})
        _warm_up(ns)
        _COMPILED.append(ns)
    return _COMPILED[0]


def workspace(n: int, compiled_: bool):
    """A zeroed workspace for n cables (sqrt(p) and p rows at 1): an ndarray (NROWS, n) for the
    compiled execution, a list of NROWS lists of floats for the Python one."""
    if compiled_:
        W = np.zeros((NROWS, n))
    else:
        W = [[0.0] * n for _ in range(NROWS)]
    W[R_P][:] = [1.0] * n
    W[R_SQ][:] = [1.0] * n
    return W


def _warm_up(k: SimpleNamespace, n: int = 4) -> None:
    """Call every compiled entry point once with the types ConsistentIPK passes (float64 C arrays,
    As Fortran-ordered, ITERS int64, Python floats, bools and ints)."""
    W = workspace(n, True)
    W[R_UX] = 0.6
    W[R_UY] = 0.8
    W[R_AX] = np.arange(n) + 10.0
    W[R_AY] = np.arange(n) + 20.0
    W[R_AZ] = 5.0
    As = np.zeros((3, n), order="F")
    vec = [np.zeros(n) for _ in range(3)]
    k.geometry(W, 0.0, 0.0, 0.0)
    W[R_H] = 100.0
    W[R_V] = 10.0
    W[R_L] = 10.0
    W[R_I11] = W[R_I22] = 1.0
    k.warm_state(W, W.copy(), 0.5)
    k.linearise(W, As, np.zeros(3), vec[0], vec[1], vec[2], np.zeros(3), 1.0, 1e-6, 0.0, 0.0, 0.0,
                1.0, 1000.0, 1e-6, True, False, 0.05, 20.0)
    k.unscale(W, np.ones(n), np.empty(n), False)
    k.finish(W, np.zeros(n, dtype=np.int64), np.ones(n), 1.0, 1e-6, 1e-6, 1, 1e-7)
    # The fused step's (piqp's solution x is a read-only view: numba types it apart).
    par = np.zeros(NPAR)
    par[P_RAD], par[P_W], par[P_IEA], par[P_TMAX], par[P_BIG], par[P_INNER] = 0.5, 1.0, 1e-6, 1000.0, 1e30, 1.0
    its = np.zeros(n, dtype=np.int64)
    Q = np.zeros(q_size(n))
    k.loop_allocate(W, W.copy(), its, par, Q)
    y = np.ones(n)
    y.flags.writeable = False
    k.loop_finish(W, its, y, 1, par, Q, np.zeros((NROWS + 3, n)), its.copy())
    k.chords(W, 0.0, 0.0, 0.0, np.empty(n))
    # ConsistentFPK's: float64 C arrays, Python bools and floats (both row counts).
    z = np.concatenate([np.zeros(3), np.full(n, 100.0), np.full(n, 10.0)])
    Lv = np.full(n, 10.0)
    for with_t in (False, True):
        rows = 3 + (3 if with_t else 2) * n
        for jac in (True, False):
            k.fpk_eval(z, Lv, Lv, with_t, jac, W[R_AX], W[R_AY], W[R_AZ], 1.0, 1e-6, 1.0, 1.0, 1.0,
                       0.0, 0.0, 0.0, np.zeros(rows), np.zeros(rows * (3 + 2 * n)))
    nz = 3 + 2 * n
    k.fpk_track_step(z, z.copy(), Lv, Lv, W[R_AX], W[R_AY], W[R_AZ], 1.0, 1e-6, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0,
                     np.zeros(3 + 3 * n), np.zeros((3 + 3 * n) * nz), np.zeros(nz * nz), np.zeros(nz), 0.01)
    # PayloadEstimator's: float64 C arrays of 4 and Python floats; a C 3 x 3 array (filterpy's S).
    v4 = np.full(4, 10.0)
    k.tension_consistency(v4 * 10.0, v4, v4, v4, np.arange(4.0), np.arange(4.0) + 1.0, 0.5, 0.5, 1.0, 1e-6)
    k.inv3(np.eye(3) * 2.0, np.empty((3, 3)))
    for nx in (6, 7):  # PoseEstimator's and PayloadEstimator's filters
        k.kf_predict(np.eye(nx), np.zeros((nx, 1)), np.ones((1, 1)), np.eye(nx), np.zeros((nx, 1)), np.eye(nx),
                     np.zeros((nx, nx)), np.zeros(nx))
        k.kf_update_position(np.zeros((nx, 1)), np.eye(nx), np.zeros((3, 1)), np.eye(3), np.zeros((3, 1)),
                             np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((nx, 3)), np.zeros((nx, nx)))
        k.position_nis(np.zeros((nx, 1)), np.eye(nx), np.zeros((3, 1)), np.eye(3), np.zeros((3, 3)), np.zeros((3, 3)))
