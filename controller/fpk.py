"""Forward kinematics (cable lengths -> pose): consistent, thesis, straight.

``make_fpk(model, method)`` returns a solver with ``solve(lengths, tensions=None, warm=None,
max_iter=None) -> FPKResult``. Frame {A}, SI units; cables in the thesis' order.

Consistent, from lengths: 3 + 2n unknowns (p, H_i, V_i) and 3 + 2n equations (each cable's span
reaches its anchor from p: 2n; equilibrium at the end-effector: 3), well posed with sag. Newton
with the analytic Jacobian and backtracking; ``residual`` is the 2-norm of that system with the
spans in m and the forces divided by m g.
Consistent, from lengths plus measured TOWER tensions (what the load cells see): weighted least
squares (Gauss-Newton) over the same unknowns with n more residuals (T_tower,i - T_measured,i)/sigma_T;
spans weigh 1/sigma_L, equilibrium 1/sigma_F. ``residual`` is the weighted residual norm.
Thesis: the pose whose thesis-method lengths are the given ones (tensions: the given ones or the
allocator's). Straight: least squares on the chord lengths.
A warm start is a previous FPKResult (its pose and end forces).
"""

from __future__ import annotations

import math

import numpy as np

from protocol.errors import InputError

from .catenary import inv_stiffness, span_jac
from .ipk import ConsistentIPK
from .model import RobotModel
from .results import FPKResult
from .straight import StraightFPK
from .thesis import ThesisIPK

METHODS = ("consistent", "thesis", "straight")


class ConsistentFPK:
    """Consistent catenary FPK (see the module docstring)."""

    method = "consistent"

    def __init__(self, model: RobotModel, max_iter: int = 30, tol: float = 1e-12,
                 sigma_L: float = 1e-4, sigma_F: float = 1e-2, sigma_T: float = 5.0):
        self.model = model
        self.n = n = model.n
        self.max_iter = max_iter
        self.tol = tol
        # Stop when the scaled system residual is below this (spans 1e-8 m, forces 1e-8 m g): the
        # rounding floor of the 11 x 11 system near the workspace's edges is a few 1e-9.
        self.tol_stop = 1e-8
        self.sigma_L, self.sigma_F, self.sigma_T = sigma_L, sigma_F, sigma_T
        self.inv_EA = inv_stiffness(model.EA)
        self._straight = StraightFPK(model)
        self._ipk = ConsistentIPK(model, "exact" if n == 4 else "qp")
        self._nu = 3 + 2 * n
        self._J = np.zeros((3 + 3 * n, self._nu))
        self._r = np.zeros(3 + 3 * n)
        self.anchors = [tuple(float(v) for v in a) for a in model.anchors]

    def _system(self, z, L, Tm):
        """Fill residual r and Jacobian J (rows: 2n spans, 3 equilibrium[, n tensions])."""
        n, w, ie = self.n, self.model.w, self.inv_EA
        px, py, pz = z[0], z[1], z[2]
        J, r = self._J, self._r
        J[:] = 0.0
        bx, by, bz = self.model.wrench_target
        fx = fy = fz = 0.0
        for i, (ax, ay, az) in enumerate(self.anchors):
            H, V = z[3 + i], z[3 + n + i]
            dx, dy = ax - px, ay - py
            s = math.hypot(dx, dy)
            ux, uy = dx / s, dy / s
            ss, hh, sH, sV, sL, hH, hV, hL = span_jac(H, V, L[i], w, ie)
            r[2 * i] = ss - s
            r[2 * i + 1] = hh - (az - pz)
            J[2 * i, 0], J[2 * i, 1] = ux, uy
            J[2 * i + 1, 2] = 1.0
            J[2 * i, 3 + i], J[2 * i, 3 + n + i] = sH, sV
            J[2 * i + 1, 3 + i], J[2 * i + 1, 3 + n + i] = hH, hV
            fx += H * ux
            fy += H * uy
            fz += V
            e = 2 * n
            J[e, 3 + i], J[e + 1, 3 + i], J[e + 2, 3 + n + i] = ux, uy, 1.0
            # d u / d p (horizontal): du_x/dpx = -uy^2/s, du_x/dpy = ux uy/s, du_y/dpy = -ux^2/s.
            J[e, 0] += H * (-uy * uy / s)
            J[e, 1] += H * (ux * uy / s)
            J[e + 1, 0] += H * (ux * uy / s)
            J[e + 1, 1] += H * (-ux * ux / s)
            if Tm is not None:
                vt = V + w * L[i]
                tt = math.hypot(H, vt)
                k = 2 * n + 3 + i
                r[k] = tt - Tm[i]
                J[k, 3 + i] = H / tt
                J[k, 3 + n + i] = vt / tt
        e = 2 * n
        r[e], r[e + 1], r[e + 2] = fx - bx, fy - by, fz - bz

    def _start(self, L, warm):
        n = self.n
        if warm is not None and warm.H_N is not None and np.all(np.isfinite(warm.H_N)):
            return np.concatenate([warm.pose_m, warm.H_N, warm.V_N]).astype(float)
        p0, *_ = self._straight.solve(L)
        p0 = np.asarray(p0, dtype=float)
        if self.model.pose_problem(p0) is not None:
            p0 = np.array([*self.model.anchors[:, :2].mean(axis=0), self.model.anchors[:, 2].min() - 5.0])
        res = self._ipk.solve(p0)
        if res.converged and np.all(np.isfinite(res.H_N)):
            return np.concatenate([p0, res.H_N, res.V_N])
        # p0 (the chord fit of sagging lengths) can be a pose without a consistent solution: start
        # from the straight-line guess there instead (min-norm straight tensions, their catenaries).
        ipk = self._ipk
        ipk._geometry(p0)
        ipk._cold_state(p0)
        return np.concatenate([p0, np.array(ipk.H), np.array(ipk.V)])

    def solve(self, lengths, tensions=None, warm: FPKResult | None = None, max_iter: int | None = None) -> FPKResult:
        n = self.n
        L = [float(v) for v in lengths]
        if len(L) != n:
            raise InputError(f"expected {n} cable lengths, got {len(L)}")
        Tm = None if tensions is None else [float(v) for v in tensions]
        if Tm is not None and len(Tm) != n:
            raise InputError(f"expected {n} tensions, got {len(Tm)}")
        max_iter = self.max_iter if max_iter is None else int(max_iter)
        z = self._start(L, warm)
        rows = 3 + 2 * n + (n if Tm is not None else 0)
        wts = np.concatenate([np.full(2 * n, 1.0 / self.sigma_L if Tm is not None else 1.0),
                              np.full(3, 1.0 / self.sigma_F if Tm is not None else 1.0 / self.model.weight),
                              np.full(n, 1.0 / self.sigma_T)])[:rows]

        def evaluate(zz):
            self._system(zz, L, Tm)
            return self._r[:rows] * wts

        rw = evaluate(z)
        norm = float(np.linalg.norm(rw))
        it = 0
        converged = False
        for it in range(1, max_iter + 1):
            J = self._J[:rows] * wts[:, None]
            if Tm is None:
                try:
                    step = np.linalg.solve(J, -rw)
                except np.linalg.LinAlgError:
                    step = np.linalg.lstsq(J, -rw, rcond=None)[0]
            else:
                step = np.linalg.lstsq(J, -rw, rcond=None)[0]
            # Backtracking: keep H > 0 and do not let the (weighted) residual grow.
            t = 1.0
            while True:
                zn = z + t * step
                if np.all(zn[3:3 + n] > 0.0):
                    rn = evaluate(zn)
                    nn = float(np.linalg.norm(rn))
                    if nn <= norm * (1.0 - 1e-4 * t) or t < 1e-3 or (Tm is not None and nn <= norm * (1 + 1e-12)):
                        break
                t *= 0.5
                if t < 1e-4:
                    zn = z + t * step
                    rn = evaluate(zn)
                    nn = float(np.linalg.norm(rn))
                    break
            small = float(np.max(np.abs(zn[:3] - z[:3]))) < 1e-10 and \
                float(np.max(np.abs(zn[3:] - z[3:]))) < 1e-7 * (1.0 + float(np.max(np.abs(z[3:]))))
            z, rw, norm = zn, rn, nn
            if (Tm is None and norm < self.tol_stop) or small:
                converged = True
                break
        if Tm is None:
            converged = converged and norm < self.tol_stop
        status = "solved" if converged else f"not converged after {it} iterations (residual {norm:.3g})"
        return FPKResult(z[:3].copy(), z[3:3 + n].copy(), z[3 + n:].copy(), it, norm, status, converged,
                         method="consistent", lengths_m=np.array(L))


class ThesisFPK:
    """The pose for which the thesis method commands these lengths (Gauss-Newton on p)."""

    method = "thesis"

    def __init__(self, model: RobotModel, allocator: str = "lp", max_iter: int = 30):
        self.model = model
        self._ipk = ThesisIPK(model, allocator)
        self._straight = StraightFPK(model)
        self.max_iter = max_iter

    def _lengths(self, p, tensions):
        if tensions is None:
            return self._ipk.solve(p).lengths_m
        from .thesis import thesis_cable

        out = np.empty(self.model.n)
        for i, (ax, ay, az) in enumerate(self.model.anchors):
            s = math.hypot(ax - p[0], ay - p[1])
            out[i] = thesis_cable(float(tensions[i]), s, p[2] - az, self.model.w)[2]
        return out

    def solve(self, lengths, tensions=None, warm: FPKResult | None = None, max_iter: int | None = None) -> FPKResult:
        L = np.asarray(lengths, dtype=float)
        p = np.array(warm.pose_m, dtype=float) if warm is not None else np.asarray(self._straight.solve(L)[0])
        it, norm, converged = 0, math.inf, False
        for it in range(1, (max_iter or self.max_iter) + 1):
            r = self._lengths(p, tensions) - L
            norm = float(np.linalg.norm(r))
            J = np.empty((len(L), 3))
            for k in range(3):
                dp = np.zeros(3)
                dp[k] = 1e-6
                J[:, k] = (self._lengths(p + dp, tensions) - self._lengths(p - dp, tensions) - 0.0) / 2e-6
            step = np.linalg.lstsq(J, -r, rcond=None)[0]
            p = p + step
            if float(np.linalg.norm(step)) < 1e-9:
                converged = True
                break
        norm = float(np.linalg.norm(self._lengths(p, tensions) - L))
        return FPKResult(p, None, None, it, norm, "solved" if converged else "not converged", converged,
                         method="thesis", lengths_m=L)


class StraightFPKSolver:
    """Straight-line FPK: least squares on the chord lengths."""

    method = "straight"

    def __init__(self, model: RobotModel, max_iter: int = 50):
        self._s = StraightFPK(model, max_iter=max_iter)

    def solve(self, lengths, tensions=None, warm: FPKResult | None = None, max_iter: int | None = None) -> FPKResult:
        p, it, res, conv = self._s.solve(lengths, None if warm is None else warm.pose_m)
        return FPKResult(np.asarray(p), None, None, it, res, "solved" if conv else "not converged", conv,
                         method="straight", lengths_m=np.asarray(lengths, dtype=float))


def make_fpk(model: RobotModel, method: str = "consistent", **kwargs):
    """An FPK solver by method name ("consistent", "thesis", "straight")."""
    if method == "consistent":
        return ConsistentFPK(model, **kwargs)
    if method == "thesis":
        return ThesisFPK(model, **kwargs)
    if method == "straight":
        return StraightFPKSolver(model, **kwargs)
    raise InputError(f"unknown FPK method {method!r} (expected one of {', '.join(METHODS)})")
