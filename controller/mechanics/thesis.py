"""The thesis method (Sridhar 2015): straight-line tension allocation, then a catenary per cable.

Per cable, in a local frame at the tower top with x horizontal toward the end-effector and the
thesis' g = -9.81 (so c = rho_L g = -w), three equations in (Tx, Tz, L):

    F1 = Tx/c [asinh(Tz/Tx) - asinh((Tz - c L)/Tx)] - x_end = 0
    F2 = 1/c  [T - sqrt(Tx^2 + (Tz - c L)^2)]       - z_end = 0
    F3 = sqrt(Tx^2 + Tz^2) - T                              = 0

with T the allocated tension applied at the tower end. Solved here by Newton with the analytic
Jacobian from (T x_end/Le, T z_end/Le, Le) (the thesis' fsolve start (10, -10, Le) can land on a
wrong branch). The method never checks equilibrium at the end-effector: the residual is reported.
"""

from __future__ import annotations

import math

import numpy as np

from controller.mechanics.allocation import make_allocator
from controller.mechanics.model import RobotModel
from controller.mechanics.results import IPKResult
from controller.mechanics.straight import wrench_matrix

_asinh = math.asinh
_sqrt = math.sqrt


def thesis_cable(T: float, x_end: float, z_end: float, w: float, start=None,
                 tol: float = 1e-10, max_iter: int = 30):
    """Solve the thesis' three equations for one cable. Returns (Tx, Tz, L, iterations, |F|).

    T: tension at the tower, N. x_end > 0, z_end < 0: the end-effector in the local frame, m.
    start: (Tx, Tz, L) to start from (warm start); default (T x_end/Le, T z_end/Le, Le).
    """
    c = -w
    if start is None:
        le = math.hypot(x_end, z_end)
        tx, tz, L = T * x_end / le, T * z_end / le, le
    else:
        tx, tz, L = start
    it = 0
    fn = math.inf
    while it < max_iter:
        z = tz - c * L
        r0 = _sqrt(tx * tx + tz * tz)
        r1 = _sqrt(tx * tx + z * z)
        ad = _asinh(tz / tx) - _asinh(z / tx)
        f1 = tx / c * ad - x_end
        f2 = (T - r1) / c - z_end
        f3 = r0 - T
        fn = abs(f1) + abs(f2) + abs(f3) / (1.0 + T) * (1.0 + L)
        if fn < tol * (1.0 + L):
            break
        # Analytic Jacobian (rows F1..F3, columns Tx, Tz, L).
        a11 = ad / c + (-tz / r0 + z / r1) / c
        a12 = (tx / r0 - tx / r1) / c
        a13 = tx / r1
        a21 = -tx / r1 / c
        a22 = -z / r1 / c
        a23 = z / r1
        a31 = tx / r0
        a32 = tz / r0
        # Cramer's rule on J d = -F (a33 = 0).
        det = a11 * (a22 * 0.0 - a23 * a32) - a12 * (a21 * 0.0 - a23 * a31) + a13 * (a21 * a32 - a22 * a31)
        b1, b2, b3 = -f1, -f2, -f3
        d1 = (b1 * (a22 * 0.0 - a23 * a32) - a12 * (b2 * 0.0 - a23 * b3) + a13 * (b2 * a32 - a22 * b3)) / det
        d2 = (a11 * (b2 * 0.0 - a23 * b3) - b1 * (a21 * 0.0 - a23 * a31) + a13 * (a21 * b3 - b2 * a31)) / det
        d3 = (a11 * (a22 * b3 - b2 * a32) - a12 * (a21 * b3 - b2 * a31) + b1 * (a21 * a32 - a22 * a31)) / det
        tx += d1
        tz += d2
        L += d3
        it += 1
        if tx <= 0.0:
            tx = 1e-3 * T  # keep the horizontal tension positive (the right branch)
    return tx, tz, L, it, fn


class ThesisIPK:
    """IPK by the thesis method: allocation on the straight-line wrench matrix, then thesis_cable."""

    method = "thesis"

    def __init__(self, model: RobotModel, allocator: str = "lp", max_iter: int = 30):
        self.model = model
        self.allocator_name = allocator
        self.allocator = make_allocator(allocator, model.n, 3)
        self.max_iter = max_iter
        n = model.n
        self._A = np.zeros((3, n), order="F")
        self._b = np.array(model.wrench_target)
        self._lb = np.full(n, model.Tmin)
        self._ub = np.full(n, model.Tmax)

    def solve(self, pose, warm: IPKResult | None = None) -> IPKResult:
        m = self.model
        p = np.asarray(pose, dtype=float)
        A = wrench_matrix(m, p, out=self._A)
        sol = self.allocator.solve(A, self._b, self._lb, self._ub)
        n, w = m.n, m.w
        L = np.empty(n)
        H = np.empty(n)
        V = np.empty(n)
        it = np.zeros(n, dtype=int)
        le = np.empty(n)
        worst = 0.0
        fx = fy = 0.0
        fz = 0.0
        for i in range(n):
            ax, ay, az = m.anchors[i]
            dx, dy = ax - p[0], ay - p[1]
            s = math.hypot(dx, dy)
            z_end = p[2] - az
            le[i] = math.hypot(s, z_end)
            start = None
            if warm is not None and warm.method == "thesis":
                # Warm: the previous (Tx, Tz, L) of this cable.
                start = (float(warm.H_N[i]), float(-warm.V_N[i] - w * warm.lengths_m[i]), float(warm.lengths_m[i]))
            tx, tz, Li, k, fn = thesis_cable(float(sol.x[i]), s, z_end, w, start, max_iter=self.max_iter)
            L[i], it[i] = Li, k
            worst = max(worst, fn)
            # Force of the cable on the end-effector: minus its tension vector there, which in the
            # local frame is (Tx, Tz + w L); local x points from the tower toward the end-effector.
            H[i] = tx
            V[i] = -(tz + w * Li)
            fx += tx * dx / s
            fy += tx * dy / s
            fz += V[i]
        b = self._b
        resid = math.sqrt((fx - b[0]) ** 2 + (fy - b[1]) ** 2 + (fz - b[2]) ** 2)
        te = np.hypot(H, V)
        tt = np.hypot(H, V + w * L)
        ok = sol.ok and worst < 1e-6 * (1.0 + float(L.max()))
        status = "solved" if ok else ("allocation " + sol.status if not sol.ok else "catenary not converged")
        return IPKResult(p.copy(), L, le, np.array(sol.x, dtype=float), te, tt, H, V, it, resid, status, ok,
                         allocation=sol, method="thesis", outer_iterations=1, span_residual_m=worst)
