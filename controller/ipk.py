"""Inverse kinematics (pose -> cable lengths and tensions): consistent, thesis, straight.

``make_ipk(model, method, allocator, max_iter)`` returns a solver with ``solve(pose, warm=None)``.

Consistent method (the default; mechanics.md "Consistent catenary model"). Unknowns per cable:
H_i (horizontal tension), V_i (vertical force at the end-effector end), L_i (unstretched length).
Each cable satisfies its catenary through the pose (elastic when EA is finite); the end-effector is
in equilibrium, sum_i (H_i u_i + V_i e_z) = b = -F - m g_vec; the objective is the 2-norm of the
end-effector tensions T_e,i = sqrt(H_i^2 + V_i^2) (or the distance to a reference tension), with
Tmin <= largest tension along each cable <= Tmax.

It is solved as a sequence of allocations (SQP). For the current H the cables' (V, L) and their
sensitivities to H and to the geometry are known; in the variable x = T_e the equilibrium is
linearised, x = T_e keeps the objective exact and the bounds become x + (T_largest - T_e) in
[Tmin, Tmax]. One step is
    allocate(pose, warm) -> Solution   (the linearised allocation: the bounded QP of the cycle)
    finish(pose, allocation) -> IPKResult   (H from x, then each cable's (V, L) exactly)
and solve() repeats them until the equilibrium residual is below ``tol_force``. The fixed point
is the optimum (Gauss-Newton linearisation: the KKT conditions coincide).

Real-time use (the controller loop times "allocate" and "IPK" separately): per cycle call
``sol = ipk.allocate(p_k, prev)`` then ``res = ipk.finish(p_k, sol)`` once, with ``prev`` the
previous cycle's IPKResult. The warm state carries each cable's sensitivities, so allocate
predicts (V, L) at the new pose to first order; the equilibrium residual left by one step is of
the second order in the pose change (micro-newtons at 1 kHz rates) and is reported in the result.
"""

from __future__ import annotations

import math

import numpy as np

from protocol.errors import InputError

from .allocation import ExactAllocator, Solution, make_allocator
from .allocation.solution import SOLVED
from .catenary import inv_stiffness, solve_given_H
from .model import RobotModel
from .results import IPKResult
from .straight import wrench_matrix
from .thesis import ThesisIPK

METHODS = ("consistent", "thesis", "straight")


class StraightIPK:
    """Straight-line IPK: chord lengths, tensions allocated on the straight-line wrench matrix."""

    method = "straight"

    def __init__(self, model: RobotModel, allocator: str = "qp", max_iter: int = 1):
        self.model = model
        self.allocator_name = allocator
        self.allocator = make_allocator(allocator, model.n, 3)
        self._A = np.zeros((3, model.n), order="F")
        self._b = np.array(model.wrench_target)
        self._lb = np.full(model.n, model.Tmin)
        self._ub = np.full(model.n, model.Tmax)

    def solve(self, pose, warm: IPKResult | None = None) -> IPKResult:
        m = self.model
        p = np.asarray(pose, dtype=float)
        d = m.anchors - p
        le = np.sqrt(np.einsum("ij,ij->i", d, d))
        A = wrench_matrix(m, p, out=self._A)
        sol = self.allocator.solve(A, self._b, self._lb, self._ub)
        T = np.array(sol.x, dtype=float)
        H = T * np.hypot(d[:, 0], d[:, 1]) / le
        V = T * d[:, 2] / le
        return IPKResult(p.copy(), le.copy(), le, T, T.copy(), T.copy(), H, V, np.zeros(m.n, dtype=int),
                         sol.eq_residual, "solved" if sol.ok else "allocation " + sol.status, sol.ok,
                         allocation=sol, method="straight", outer_iterations=1)


class ConsistentIPK:
    """Kinetostatically consistent catenary IPK (see the module docstring)."""

    method = "consistent"

    def __init__(self, model: RobotModel, allocator: str = "qp", max_iter: int = 8,
                 tol_force: float = 1e-7, ref=None):
        self.model = model
        n = model.n
        self.n = n
        self.allocator_name = allocator
        self.allocator = make_allocator(allocator, n, 3)
        self.fallback = ExactAllocator(n, 3) if n == 4 else None
        self.max_iter = int(max_iter)
        self.tol_force = tol_force
        self.tol_span = 1e-10  # m: the catenaries' own residual at convergence
        self.inner_iter = 1
        self.tol_tension = 1e-2  # N, largest tension step of the last outer iteration (~1e-7 m in L)
        self.ref = None if ref is None else np.asarray(ref, dtype=float)
        self.w = model.w
        self.inv_EA = inv_stiffness(model.EA)
        self.anchors = [tuple(float(v) for v in a) for a in model.anchors]
        self.target = model.wrench_target
        self.Hmin = 1e-6 * max(model.weight, 1.0)
        # Preallocated allocation problem (numpy, as the allocators want it).
        self._A = np.zeros((3, n), order="F")
        self._b = np.zeros(3)
        self._lb = np.zeros(n)
        self._ub = np.zeros(n)
        self._sA = np.zeros((3, n), order="F")
        self._sb = np.array(self.target)
        self._slb = np.full(n, model.Tmin)
        self._sub = np.full(n, model.Tmax)
        # Per-cable workspace (Python lists of floats: the per-cable arithmetic is scalar).
        z = [0.0] * n
        self.s, self.h, self.ux, self.uy, self.le = list(z), list(z), list(z), list(z), list(z)
        self.H, self.V, self.L, self.k, self.mL = list(z), list(z), list(z), list(z), list(z)
        self.Te, self.g = list(z), list(z)
        self.inv = [(0.0, 0.0, 0.0, 0.0)] * n
        self.iters = [0] * n
        self._step_iters = [0] * n

    # -- geometry and state ----------------------------------------------------------------
    def _geometry(self, pose) -> None:
        px, py, pz = float(pose[0]), float(pose[1]), float(pose[2])
        for i, (ax, ay, az) in enumerate(self.anchors):
            dx, dy = ax - px, ay - py
            s = math.hypot(dx, dy)
            self.s[i], self.h[i] = s, az - pz
            self.ux[i], self.uy[i] = dx / s, dy / s
            self.le[i] = math.hypot(s, az - pz)

    def _cold_state(self, pose) -> None:
        """The straight-line guess: min-norm straight-line tensions, then each cable's catenary."""
        A = wrench_matrix(self.model, pose, out=self._sA)
        sol = ExactAllocator().solve(A, self._sb, self._slb, self._sub) if self.n == 4 else None
        if sol is None or sol.code != SOLVED:
            sol = make_allocator("pi", self.n, 3).solve(A, self._sb, self._slb, self._sub)
        w, ie = self.w, self.inv_EA
        for i in range(self.n):
            H = max(float(sol.x[i]) * self.s[i] / self.le[i], self.Hmin)
            # The guess is closed form (inextensible catenary for this H, shortened by the mean
            # stretch when elastic): no Newton step, so it adds nothing to the iteration count.
            V, L, k, mL, i11, i12, i21, i22, _, _ = solve_given_H(H, self.s[i], self.h[i], w, 0.0)
            if ie:
                L = L / (1.0 + math.hypot(H, V) * ie)
                V, L, k, mL, i11, i12, i21, i22, _, _ = solve_given_H(H, self.s[i], self.h[i], w, ie, V, L,
                                                                      max_iter=0)
            self.H[i], self.V[i], self.L[i], self.k[i], self.mL[i] = H, V, L, k, mL
            self.inv[i] = (i11, i12, i21, i22)

    def _warm_state(self, warm: IPKResult) -> bool:
        """Predict (V, L) at the new geometry from the warm result's sensitivities (fixed H)."""
        st = warm.extra.get("state") if warm is not None else None
        if st is None or warm.method != "consistent" or len(st[0]) != self.n:
            return False
        H, V, L, k, mL, inv, s0, h0 = st
        for i in range(self.n):
            i11, i12, i21, i22 = inv[i]
            ds, dh = self.s[i] - s0[i], self.h[i] - h0[i]
            self.H[i] = H[i]
            self.V[i] = V[i] + i11 * ds + i12 * dh
            self.L[i] = L[i] + i21 * ds + i22 * dh
            self.k[i], self.mL[i] = k[i], mL[i]
            self.inv[i] = inv[i]
        return True

    # -- the two steps of a cycle ------------------------------------------------------------
    def allocate(self, pose, warm: IPKResult | None = None, ref=None, _keep_state: bool = False) -> Solution:
        """The linearised tension allocation at ``pose`` (warm: the previous IPKResult).

        Returns the allocator's Solution in x = end-effector tensions, N (falls back to the exact
        allocator when the QP's result is not usable).
        """
        if not _keep_state:
            self.iters = [0] * self.n
            self._geometry(pose)
            if warm is None or not self._warm_state(warm):
                self._cold_state(pose)
        w, A, b = self.w, self._A, self._b
        bx, by, bz = self.target
        tmin, tmax = self.model.Tmin, self.model.Tmax
        for i in range(self.n):
            H, V, L, k = self.H[i], self.V[i], self.L[i], self.k[i]
            te = math.hypot(H, V)
            dte = (H + V * k) / te
            if dte < 1e-6:
                dte = 1e-6  # T_e must grow with H on the branch we use; guard the division
            g = 1.0 / dte
            self.Te[i], self.g[i] = te, g
            c0 = H - te * g  # H = c0 + g x
            cz = V - k * te * g  # V = cz + k g x
            A[0, i] = g * self.ux[i]
            A[1, i] = g * self.uy[i]
            A[2, i] = g * k
            bx -= c0 * self.ux[i]
            by -= c0 * self.uy[i]
            bz -= cz
            vt = V + w * L
            delta = math.hypot(H, vt if abs(vt) >= abs(V) else V) - te
            lo = tmin - delta
            hmin = te - (H - self.Hmin) / g  # keep H > 0
            self._lb[i] = lo if lo > hmin else hmin
            self._ub[i] = tmax - delta
        b[0], b[1], b[2] = bx, by, bz
        r = self.ref if ref is None else ref
        sol = self.allocator.solve(A, b, self._lb, self._ub, r)
        if not sol.ok and self.fallback is not None and self.allocator_name != "pi":
            fb = self.fallback.solve(A, b, self._lb, self._ub, r)
            if fb.ok or not np.all(np.isfinite(sol.x)):
                fb.detail = f"fallback after {self.allocator_name}: {sol.status}"
                sol = fb
        return sol

    def finish(self, pose, allocation: Solution, warm: IPKResult | None = None) -> IPKResult:
        """H from the allocation, then each cable's exact catenary (V, L); the IPKResult."""
        w, ie = self.w, self.inv_EA
        x = allocation.x
        fx = fy = fz = 0.0
        span_res = 0.0
        for i in range(self.n):
            dH = (float(x[i]) - self.Te[i]) * self.g[i]
            H = self.H[i] + dH
            if H < self.Hmin:
                H = self.Hmin
                dH = H - self.H[i]
            V0 = self.V[i] + self.k[i] * dH
            L0 = self.L[i] + self.mL[i] * dH
            # One Newton step per cable per outer iteration: the outer loop is itself a Newton on the
            # whole system, and the span residual is part of its convergence test.
            V, L, k, mL, i11, i12, i21, i22, it, sr = solve_given_H(H, self.s[i], self.h[i], w, ie, V0, L0,
                                                                    max_iter=self.inner_iter)
            self.H[i], self.V[i], self.L[i], self.k[i], self.mL[i] = H, V, L, k, mL
            self.inv[i] = (i11, i12, i21, i22)
            self.iters[i] += it
            span_res = max(span_res, sr)
            fx += H * self.ux[i]
            fy += H * self.uy[i]
            fz += V
        bx, by, bz = self.target
        resid = math.sqrt((fx - bx) ** 2 + (fy - by) ** 2 + (fz - bz) ** 2)
        return self._result(pose, allocation, resid, span_res)

    def _result(self, pose, allocation: Solution, resid: float, span_res: float, outer: int = 1) -> IPKResult:
        w = self.w
        H = np.array(self.H)
        V = np.array(self.V)
        L = np.array(self.L)
        te = np.hypot(H, V)
        vt = V + w * L
        tt = np.hypot(H, vt)
        largest = np.hypot(H, np.where(np.abs(vt) >= np.abs(V), vt, V))
        ok_alloc = allocation.ok
        converged = ok_alloc and resid <= self.tol_force * (1.0 + self.model.weight / 1000.0) * 10.0
        status = "solved" if converged else ("allocation " + allocation.status if not ok_alloc else "not converged")
        state = (list(self.H), list(self.V), list(self.L), list(self.k), list(self.mL), list(self.inv),
                 list(self.s), list(self.h))
        return IPKResult(np.array(pose, dtype=float), L, np.array(self.le), largest, te, tt, H, V,
                         np.array(self.iters), resid, status, converged, allocation=allocation,
                         method="consistent", outer_iterations=outer, span_residual_m=span_res,
                         extra={"state": state})

    def solve(self, pose, warm: IPKResult | None = None, ref=None) -> IPKResult:
        """Allocate + finish until the equilibrium residual is below tol_force (or max_iter)."""
        res = None
        prev_dx = None
        for outer in range(1, self.max_iter + 1):
            sol = self.allocate(pose, warm, ref, _keep_state=outer > 1)
            if sol.code not in (SOLVED, 2) or not np.all(np.isfinite(sol.x)):
                res = self.finish(pose, sol) if np.all(np.isfinite(sol.x)) else None
                break
            # The Gauss-Newton linearisation neglects the cables' curvature, so along the
            # redundant direction the iteration converges linearly, and oscillates (rate r < 0)
            # where long cables sag much. Aitken-style: when the tension step reverses, stretch
            # it by 1/(1 - r), which removes that mode to first order; stay inside the bounds.
            te = np.array(self.Te)
            dx = sol.x - te
            if prev_dx is not None:
                den = float(np.dot(prev_dx, prev_dx))
                r = float(np.dot(dx, prev_dx)) / den if den > 0.0 else 0.0
                if r < -0.3:
                    sol.x = np.clip(te + dx / (1.0 - r), self._lb, self._ub)
            prev_dx = dx
            res = self.finish(pose, sol)
            res.outer_iterations = outer
            # Converged: equilibrium and catenaries hold, and the tension step along the redundant
            # direction (where the linearisation converges linearly) has become negligible.
            if (res.equilibrium_residual_N <= self.tol_force and res.span_residual_m <= self.tol_span
                    and float(np.max(np.abs(dx))) <= self.tol_tension):
                res.converged = sol.ok
                res.status = "solved" if sol.ok else "allocation " + sol.status
                return res
        if res is None:
            n = self.n
            nan = np.full(n, math.nan)
            return IPKResult(np.array(pose, dtype=float), nan, np.array(self.le), nan, nan, nan, nan, nan,
                             np.array(self.iters), math.inf, "allocation " + sol.status, False,
                             allocation=sol, method="consistent")
        res.converged = False
        if res.allocation is not None and not res.allocation.ok:
            res.status = "allocation " + res.allocation.status
        else:
            res.status = f"not converged after {self.max_iter} iterations"
        return res


def make_ipk(model: RobotModel, method: str = "consistent", allocator: str | None = None, max_iter: int | None = None):
    """An IPK solver by method name. allocator: "qp" | "lp" | "pi" (default: qp; lp for thesis)."""
    if method == "consistent":
        return ConsistentIPK(model, allocator or "qp", max_iter or 8)
    if method == "thesis":
        return ThesisIPK(model, allocator or "lp", max_iter or 30)
    if method == "straight":
        return StraightIPK(model, allocator or "qp")
    raise InputError(f"unknown IPK method {method!r} (expected one of {', '.join(METHODS)})")
