"""Compiled (numba) kernels of the consistent IPK's per-cycle per-cable arithmetic.

The same expressions as the pure-Python path (controller/mechanics/ipk.py, controller/mechanics/catenary.py), in the
same order, compiled with ``fastmath=False`` (no reassociation, no FMA contraction), so the results
agree with the Python path to the last bits (libm's hypot may differ from Python's by an ulp).

Pinocchio-style data: the kernels fill a workspace allocated once by ConsistentIPK (``W``, one
float64 row per per-cable quantity, see the row indices below; ``INV`` (n, 4) the inverse span
Jacobians; ``ITERS`` int64 iteration counts). piqp's DenseSolver call stays in Python.

Importing this module imports numba; controller/mechanics/ipk.py imports it only when the JIT is enabled
(numba importable and CABLEBOT_NO_JIT not set to 1). ``cache=True``: the first process compiles
(and writes numba's cache beside this file), later processes load the cache.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = numba.njit(cache=True, fastmath=False, nogil=True)

# Rows of the workspace W (shape (NROWS, n)).
S, HH, UX, UY, LE = 0, 1, 2, 3, 4
H, V, L, K, ML = 5, 6, 7, 8, 9
TE, G, D2V, D2L, HXX, P = 10, 11, 12, 13, 14, 15
A0, A1, A2, LB, UB = 16, 17, 18, 19, 20
SQ, REF, LBS, UBS, REFS = 21, 22, 23, 24, 25
TEN, TT, TLG = 26, 27, 28
NROWS = 29


# -- catenary (controller/mechanics/catenary.py, the same expressions) -------------------------------------
@_jit
def inextensible_given_H(Hc, s, h, w):
    a = Hc / w
    half = s / (2.0 * a)
    if half > 350.0:
        half = 350.0
    chord_h = 2.0 * a * math.sinh(half)
    Lc = math.sqrt(h * h + chord_h * chord_h)
    Vc = Hc * math.sinh(math.atanh(h / Lc) - half)
    return Vc, Lc


@_jit
def _span_jac_VL(Hc, Vc, Lc, w, inv_EA):
    vt = Vc + w * Lc
    a = vt / Hc
    b = Vc / Hc
    ra = math.sqrt(1.0 + a * a)
    rb = math.sqrt(1.0 + b * b)
    te = Hc * rb
    tt = Hc * ra
    if a * b > 0.0:
        ad = math.asinh(w * Lc / Hc * (a + b) / (a * rb + b * ra))
    else:
        ad = math.asinh(a) - math.asinh(b)
    s = Hc * Lc * inv_EA + (Hc / w) * ad
    h = (Vc * Lc + 0.5 * w * Lc * Lc) * inv_EA + Lc * (2.0 * Vc + w * Lc) / (tt + te)
    return (s, h, (1.0 / ra - 1.0 / rb) / w, Hc * inv_EA + 1.0 / ra,
            Lc * inv_EA + (vt / tt - Vc / te) / w, vt * inv_EA + vt / tt)


@_jit
def _span_jac(Hc, Vc, Lc, w, inv_EA):
    vt = Vc + w * Lc
    a = vt / Hc
    b = Vc / Hc
    ra = math.sqrt(1.0 + a * a)
    rb = math.sqrt(1.0 + b * b)
    te = Hc * rb
    tt = Hc * ra
    if a * b > 0.0:
        ad = math.asinh(w * Lc / Hc * (a + b) / (a * rb + b * ra))
    else:
        ad = math.asinh(a) - math.asinh(b)
    s = Hc * Lc * inv_EA + (Hc / w) * ad
    h = (Vc * Lc + 0.5 * w * Lc * Lc) * inv_EA + Lc * (2.0 * Vc + w * Lc) / (tt + te)
    ds_dH = Lc * inv_EA + (ad - (a / ra - b / rb)) / w
    ds_dV = (1.0 / ra - 1.0 / rb) / w
    ds_dL = Hc * inv_EA + 1.0 / ra
    dh_dH = (Hc / tt - Hc / te) / w
    dh_dV = Lc * inv_EA + (vt / tt - Vc / te) / w
    dh_dL = vt * inv_EA + vt / tt
    return s, h, ds_dH, ds_dV, ds_dL, dh_dH, dh_dV, dh_dL


@_jit
def solve_given_H(Hc, s, h, w, inv_EA, V0, L0, rtol, max_iter):
    """catenary.solve_given_H (V0, L0 NaN: no warm start)."""
    if inv_EA == 0.0:
        Vc, Lc = inextensible_given_H(Hc, s, h, w)
        it = 1
    else:
        if V0 == V0 and L0 == L0:
            Vc, Lc = V0, L0
        else:
            Vc, Lc = inextensible_given_H(Hc, s, h, w)
            Lc = Lc / (1.0 + math.sqrt(Hc * Hc + Vc * Vc) * inv_EA)
        it = 0
        while it < max_iter:
            ss, hh, sv, sl, hv, hl = _span_jac_VL(Hc, Vc, Lc, w, inv_EA)
            rs = ss - s
            rh = hh - h
            det = sv * hl - sl * hv
            dV = -(hl * rs - sl * rh) / det
            dL = -(-hv * rs + sv * rh) / det
            Vc += dV
            Lc += dL
            it += 1
            if abs(dL) <= rtol * Lc and abs(dV) <= rtol * (Hc + abs(Vc)):
                break
    ss, hh, sh, sv, sl, hH, hv, hl = _span_jac(Hc, Vc, Lc, w, inv_EA)
    det = sv * hl - sl * hv
    i11, i12, i21, i22 = hl / det, -sl / det, -hv / det, sv / det
    dV_dH = -(i11 * sh + i12 * hH)
    dL_dH = -(i21 * sh + i22 * hH)
    return Vc, Lc, dV_dH, dL_dH, i11, i12, i21, i22, it, math.hypot(ss - s, hh - h)


@_jit
def newton_step_given_H(Hc, s, h, w, inv_EA, Vc, Lc):
    """catenary.newton_step_given_H: one elastic Newton step on (V, L), then the sensitivities."""
    vt = Vc + w * Lc
    a = vt / Hc
    b = Vc / Hc
    ra = math.sqrt(1.0 + a * a)
    rb = math.sqrt(1.0 + b * b)
    te = Hc * rb
    tt = Hc * ra
    if a * b > 0.0:
        ad = math.asinh(w * Lc / Hc * (a + b) / (a * rb + b * ra))
    else:
        ad = math.asinh(a) - math.asinh(b)
    rs = Hc * Lc * inv_EA + (Hc / w) * ad - s
    rh = (Vc * Lc + 0.5 * w * Lc * Lc) * inv_EA + Lc * (2.0 * Vc + w * Lc) / (tt + te) - h
    sv = (1.0 / ra - 1.0 / rb) / w
    sl = Hc * inv_EA + 1.0 / ra
    hv = Lc * inv_EA + (vt / tt - Vc / te) / w
    hl = vt * inv_EA + vt / tt
    det = sv * hl - sl * hv
    Vc += -(hl * rs - sl * rh) / det
    Lc += -(-hv * rs + sv * rh) / det
    vt = Vc + w * Lc
    a = vt / Hc
    b = Vc / Hc
    ra = math.sqrt(1.0 + a * a)
    rb = math.sqrt(1.0 + b * b)
    te = Hc * rb
    tt = Hc * ra
    if a * b > 0.0:
        ad = math.asinh(w * Lc / Hc * (a + b) / (a * rb + b * ra))
    else:
        ad = math.asinh(a) - math.asinh(b)
    ss = Hc * Lc * inv_EA + (Hc / w) * ad
    hh = (Vc * Lc + 0.5 * w * Lc * Lc) * inv_EA + Lc * (2.0 * Vc + w * Lc) / (tt + te)
    sh = Lc * inv_EA + (ad - (a / ra - b / rb)) / w
    sv = (1.0 / ra - 1.0 / rb) / w
    sl = Hc * inv_EA + 1.0 / ra
    hH = (Hc / tt - Hc / te) / w
    hv = Lc * inv_EA + (vt / tt - Vc / te) / w
    hl = vt * inv_EA + vt / tt
    det = sv * hl - sl * hv
    i11, i12, i21, i22 = hl / det, -sl / det, -hv / det, sv / det
    return (Vc, Lc, -(i11 * sh + i12 * hH), -(i21 * sh + i22 * hH), i11, i12, i21, i22, 1,
            math.hypot(ss - s, hh - h))


@_jit
def curvature_given_H(Hc, Vc, Lc, k, mL, i11, i12, i21, i22, w, inv_EA):
    """catenary.curvature_given_H: (d2V/dH2, d2L/dH2) along the cable's family through (s, h)."""
    vt = Vc + w * Lc
    rt2 = Hc * Hc + vt * vt
    re2 = Hc * Hc + Vc * Vc
    rt3 = rt2 * math.sqrt(rt2)
    re3 = re2 * math.sqrt(re2)
    dvt = k + w * mL
    t_vv = vt * vt / rt3
    t_ee = Vc * Vc / re3
    t_vd = vt / rt3 * dvt
    t_ek = Vc / re3 * k
    qs = ((-vt * vt * vt / rt3 + Vc * Vc * Vc / re3) / Hc
          + 2.0 * (t_vv * dvt - t_ee * k)
          - Hc * (t_vd * dvt - t_ek * k)) / w + 2.0 * mL * inv_EA
    qh = ((t_vv - t_ee)
          - 2.0 * Hc * (t_vd - t_ek)
          + Hc * Hc * (dvt * dvt / rt3 - k * k / re3)) / w + (2.0 * k * mL + w * mL * mL) * inv_EA
    return -(i11 * qs + i12 * qh), -(i21 * qs + i22 * qh)


@_jit
def solve_sym3(a00, a01, a02, a11, a12, a22, b0, b1, b2):
    """allocation.exact.solve_sym3; ok False where it returns None."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    tr = abs(a00) + abs(a11) + abs(a22)
    if not abs(det) > 1e-13 * tr * tr * tr:
        return False, 0.0, 0.0, 0.0
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    return (True, (c00 * b0 + c01 * b1 + c02 * b2) / det,
            (c01 * b0 + c11 * b1 + c12 * b2) / det,
            (c02 * b0 + c12 * b1 + c22 * b2) / det)


# -- the IPK's per-cycle steps (controller/mechanics/ipk.py, ConsistentIPK) --------------------------------
@_jit
def geometry(W, anchors, px, py, pz):
    """ConsistentIPK._geometry: spans s, heights h, horizontal unit vectors, chords."""
    for i in range(W.shape[1]):
        dx, dy = anchors[i, 0] - px, anchors[i, 1] - py
        s = math.hypot(dx, dy)
        az = anchors[i, 2]
        W[S, i], W[HH, i] = s, az - pz
        W[UX, i], W[UY, i] = dx / s, dy / s
        W[LE, i] = math.hypot(s, az - pz)


@_jit
def warm_state(W, INV, sH, sV, sL, sk, smL, sinv, s0, h0, rad):
    """ConsistentIPK._warm_state's prediction; False (W partly written) if a span moved > rad."""
    n = W.shape[1]
    for i in range(n):
        ds, dh = W[S, i] - s0[i], W[HH, i] - h0[i]
        if abs(ds) > rad or abs(dh) > rad:
            return False
        W[V, i] = sV[i] + sinv[i, 0] * ds + sinv[i, 1] * dh
        W[L, i] = sL[i] + sinv[i, 2] * ds + sinv[i, 3] * dh
    for i in range(n):
        W[H, i] = sH[i]
        W[K, i] = sk[i]
        W[ML, i] = smL[i]
        for j in range(4):
            INV[i, j] = sinv[i, j]
    return True


@_jit
def linearise(W, INV, As, b, lam, w, ie, bx, by, bz, tmin, tmax, hmin_H, curv, has_ref, pmin, pmax):
    """ConsistentIPK.allocate's per-cable loop, _hessian and the scaled problem (As, b, LBS, UBS,
    REFS, SQ). Returns -1, or the index of the first cable whose state is not finite (nothing
    after it is written then)."""
    n = W.shape[1]
    for i in range(n):
        Hc, Vc, Lc, k, mL = W[H, i], W[V, i], W[L, i], W[K, i], W[ML, i]
        te = math.hypot(Hc, Vc)
        if not (0.0 < te < 1e300 and abs(Vc * k) < 1e300 and abs(Lc) < 1e300):
            return i
        dte = (Hc + Vc * k) / te
        if dte < 1e-6:
            dte = 1e-6
        g = 1.0 / dte
        W[TE, i], W[G, i] = te, g
        c0 = Hc - te * g
        cz = Vc - k * te * g
        ux, uy = W[UX, i], W[UY, i]
        W[A0, i], W[A1, i], W[A2, i] = g * ux, g * uy, g * k
        bx -= c0 * ux
        by -= c0 * uy
        bz -= cz
        if curv:
            d2V, d2L = curvature_given_H(Hc, Vc, Lc, k, mL, INV[i, 0], INV[i, 1], INV[i, 2], INV[i, 3], w, ie)
            x2 = (1.0 + k * k + Vc * d2V - dte * dte) / te
            W[D2V, i], W[D2L, i], W[HXX, i] = d2V, d2L, -x2 * g * g * g
        else:
            W[D2V, i] = 0.0
            W[D2L, i] = 0.0
            W[HXX, i] = 0.0
        vt = Vc + w * Lc
        if abs(vt) >= abs(Vc):
            tl = math.hypot(Hc, vt)
            slope = (Hc + vt * (k + w * mL)) / tl * g
        else:
            tl, slope = te, 1.0
        if not slope > 1e-3:
            slope = 1.0
        lo = te + (tmin - tl) / slope
        hmin = te - (Hc - hmin_H) / g
        W[LB, i] = lo if lo > hmin else hmin
        W[UB, i] = te + (tmax - tl) / slope
    b[0], b[1], b[2] = bx, by, bz
    if curv:
        _hessian(W, lam, has_ref, pmin, pmax)
        for i in range(n):
            p = W[P, i]
            si = math.sqrt(p)
            W[SQ, i] = si
            te = W[TE, i]
            r = W[REF, i] if has_ref else 0.0
            W[REFS, i] = si * (te + (r - te) / p)
            As[0, i] = W[A0, i] / si
            As[1, i] = W[A1, i] / si
            As[2, i] = W[A2, i] / si
            W[LBS, i] = W[LB, i] * si
            W[UBS, i] = W[UB, i] * si
    else:
        for i in range(n):
            W[SQ, i] = 1.0
            W[REFS, i] = W[REF, i] if has_ref else 0.0
            As[0, i] = W[A0, i]
            As[1, i] = W[A1, i]
            As[2, i] = W[A2, i]
            W[LBS, i] = W[LB, i]
            W[UBS, i] = W[UB, i]
    return -1


@_jit
def _hessian(W, lam, has_ref, pmin, pmax):
    """ConsistentIPK._hessian: least-squares multipliers lam, then the diagonal P."""
    n = W.shape[1]
    m00 = m01 = m02 = m11 = m12 = m22 = r0 = r1 = r2 = 0.0
    free = 0
    for sweep in range(2):
        for i in range(n):
            te = W[TE, i]
            tol = 1e-7 * (1.0 + te)
            if sweep == 0 and not (W[LB, i] + tol < te < W[UB, i] - tol):
                continue
            a0, a1, a2 = W[A0, i], W[A1, i], W[A2, i]
            gi = te - (W[REF, i] if has_ref else 0.0)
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
        m00 = m01 = m02 = m11 = m12 = m22 = r0 = r1 = r2 = 0.0
        free = 0
    ok, lx, ly, lz = solve_sym3(m00, m01, m02, m11, m12, m22, r0, r1, r2)
    if not ok:
        lx, ly, lz = 0.0, 0.0, 0.0
    lam[0], lam[1], lam[2] = lx, ly, lz
    for i in range(n):
        g, k, hxx = W[G, i], W[K, i], W[HXX, i]
        vxx = W[D2V, i] * g * g + k * hxx
        p = 1.0 + (lx * W[UX, i] + ly * W[UY, i]) * hxx + lz * vxx
        W[P, i] = pmin if not p > pmin else (pmax if p > pmax else p)


@_jit
def unscale(W, y, has_ref):
    """ConsistentIPK._unscale's arithmetic: x = y / sqrt(p), bound violation and objective in x."""
    n = W.shape[1]
    x = np.empty(n)
    for i in range(n):
        x[i] = y[i] / W[SQ, i]
    viol = 0.0
    for i in range(n):
        v = W[LB, i] - x[i]
        v2 = x[i] - W[UB, i]
        if v2 > v:
            v = v2
        if v > viol:
            viol = v
    obj = 0.0
    if has_ref:
        for i in range(n):
            d = x[i] - W[REF, i]
            obj += d * d
    else:
        for i in range(n):
            obj += x[i] * x[i]
    return x, viol, obj


@_jit
def finish(W, INV, ITERS, x, w, ie, hmin_H, inner, rtol):
    """ConsistentIPK.finish's per-cable loop: step scale, H to second order, each cable's catenary
    (one elastic Newton step when inner == 1), tensions at both ends and the largest (rows TEN, TT,
    TLG). Returns (alpha, span residual m, net force fx, fy, fz N)."""
    n = W.shape[1]
    alpha = 1.0
    for i in range(n):
        dH = (x[i] - W[TE, i]) * W[G, i]
        cap = W[H, i] if dH > 0.0 else 0.5 * W[H, i]
        if abs(dH) * alpha > cap:
            alpha = cap / abs(dH)
    fx = fy = fz = 0.0
    span_res = 0.0
    one_step = inner == 1 and ie != 0.0
    for i in range(n):
        dx = (x[i] - W[TE, i]) * alpha
        dH = dx * W[G, i]
        d2 = 0.5 * W[HXX, i] * dx * dx
        if abs(d2) <= 0.25 * abs(dH):
            dH += d2
        H0 = W[H, i]
        Hc = H0 + dH
        if Hc < hmin_H:
            Hc = hmin_H
            dH = Hc - H0
        V0 = W[V, i] + (W[K, i] + 0.5 * W[D2V, i] * dH) * dH
        L0 = W[L, i] + (W[ML, i] + 0.5 * W[D2L, i] * dH) * dH
        if one_step:
            Vc, Lc, k, mL, i11, i12, i21, i22, it, sr = newton_step_given_H(Hc, W[S, i], W[HH, i], w, ie, V0, L0)
        else:
            Vc, Lc, k, mL, i11, i12, i21, i22, it, sr = solve_given_H(Hc, W[S, i], W[HH, i], w, ie, V0, L0,
                                                                      rtol, inner)
        W[H, i], W[V, i], W[L, i], W[K, i], W[ML, i] = Hc, Vc, Lc, k, mL
        INV[i, 0], INV[i, 1], INV[i, 2], INV[i, 3] = i11, i12, i21, i22
        ITERS[i] += it
        if sr > span_res:
            span_res = sr
        fx += Hc * W[UX, i]
        fy += Hc * W[UY, i]
        fz += Vc
        vt = Vc + w * Lc
        W[TEN, i] = math.hypot(Hc, Vc)
        W[TT, i] = math.hypot(Hc, vt)
        W[TLG, i] = math.hypot(Hc, vt if abs(vt) >= abs(Vc) else Vc)
    return alpha, span_res, fx, fy, fz


_WARM = [False]


def warm_up(n: int = 4) -> None:
    """Compile (or load from numba's cache) every kernel for the types the IPK passes, once per
    process: called by ConsistentIPK's constructor, so that no cycle ever pays for compilation."""
    if _WARM[0]:
        return
    W = np.ones((NROWS, n))
    W[UX] = 0.6
    W[UY] = 0.8
    INV = np.ones((n, 4))
    ITERS = np.zeros(n, dtype=np.int64)
    As = np.zeros((3, n), order="F")
    b = np.zeros(3)
    lam = np.zeros(3)
    anchors = np.arange(3.0 * n).reshape(n, 3) + 1.0
    geometry(W, anchors, 0.0, 0.0, 0.0)
    warm_state(W, INV, W[H].copy(), W[V].copy(), W[L].copy(), W[K].copy(), W[ML].copy(), INV.copy(),
               W[S].copy(), W[HH].copy(), 0.5)
    W[H] = 100.0
    W[V] = 10.0
    W[L] = 10.0
    linearise(W, INV, As, b, lam, 1.0, 1e-6, 0.0, 0.0, 0.0, 1.0, 1000.0, 1e-6, True, False, 0.05, 20.0)
    unscale(W, np.ones(n), False)
    finish(W, INV, ITERS, np.ones(n), 1.0, 1e-6, 1e-6, 1, 1e-7)
    _WARM[0] = True
