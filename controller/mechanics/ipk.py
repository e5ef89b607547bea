"""Inverse kinematics (pose -> cable lengths and tensions): consistent, thesis, straight.

``make_ipk(model, method, allocator, max_iter)`` returns a solver with ``solve(pose, warm=None)``.

Consistent method (the default; mechanics.md "Consistent catenary model"). Unknowns per cable:
H_i (horizontal tension), V_i (vertical force at the end-effector end), L_i (unstretched length).
Each cable satisfies its catenary through the pose (elastic when EA is finite); the end-effector is
in equilibrium, sum_i (H_i u_i + V_i e_z) = b = -F - m g_vec; the objective is the 2-norm of the
end-effector tensions T_e,i = sqrt(H_i^2 + V_i^2) (or the distance to a reference tension), with
Tmin <= largest tension along each cable <= Tmax.

It is solved as a sequence of allocations (SQP, a Newton method on the KKT conditions). For the
current H the cables' (V, L) and their first and second derivatives along each cable's family
through the fixed (s, h) are known; in the variable x = T_e the objective stays exact, the
equilibrium is linearised, and the bounds become linear bounds on x (slope of the largest tension
included). The problem is separable per cable, so the Lagrangian's Hessian is diagonal,
P = I + diag(lam . c_i''(x_i)), with lam the least-squares multipliers at the current point; it is
handed to any |x - ref| allocator by scaling the variables (y = sqrt(P) x), so piqp, the exact
allocator and the loop's capped QP all solve the Newton QP unchanged. One step is
    allocate(pose, warm) -> Solution   (the Newton QP: the bounded QP of the cycle)
    finish(pose, allocation) -> IPKResult   (H from x, then each cable's (V, L) exactly)
and solve() repeats them until the allocation is feasible, the equilibrium residual is below
``tol_force`` and the tension step below ``tol_tension``; convergence is quadratic (3-4 steps
from the cold guess anywhere in the workspace). Safeguards: P's entries are kept in
[hess_min, hess_max], a step is scaled down so that no H more than doubles or halves, and a step
whose linearised bounds are infeasible is a phase-1 step (bounds relaxed just enough). The cold
guess is the straight-line allocation with half of each cable's weight on the end-effector.

Real-time use (the controller loop times "allocate" and "IPK" separately): per cycle call
``sol = ipk.allocate(p_k, prev)`` then ``res = ipk.finish(p_k, sol)`` once, with ``prev`` the
previous cycle's IPKResult. The warm state carries each cable's sensitivities, so allocate
predicts (V, L) at the new pose to first order; the equilibrium residual left by one step is of
the second order in the pose change (micro-newtons at 1 kHz rates) and is reported in the result.
The per-cycle per-cable arithmetic (geometry, warm prediction, linearisation, Hessian diagonal,
scaling, unscaling, the catenary steps and tensions) runs in numba kernels (controller/mechanics/kernels.py)
on a float64 workspace allocated once here, compiled (or loaded from numba's cache) when the
solver is constructed; piqp's DenseSolver call stays in Python. The pure-Python path (scalar
``math`` on the workspace's Python lists: numpy's per-call overhead dominates 4-element arrays)
is the fallback, used when numba cannot be imported, when CABLEBOT_NO_JIT=1, or with
``jit=False``; both evaluate the same expressions in the same order (tests/test_kernels.py).
A result's arrays are fresh (a result stays valid after later calls: the loop keeps it as its
warm start).
"""

from __future__ import annotations

import math
import os
from operator import truediv as _truediv

import numpy as np

from protocol.errors import InputError

from controller.mechanics.allocation import ExactAllocator, Solution, make_allocator
from controller.mechanics.allocation.exact import solve_sym3
from controller.mechanics.allocation.solution import INFEASIBLE, NUMERICS, SOLVED
from controller.mechanics.catenary import SPAN_RTOL, curvature_given_H, inv_stiffness, newton_step_given_H, solve_given_H
from controller.mechanics.model import RobotModel
from controller.mechanics.results import IPKResult
from controller.mechanics.straight import wrench_matrix
from controller.mechanics.thesis import ThesisIPK

METHODS = ("consistent", "thesis", "straight")


def _load_kernels():
    """controller.mechanics.kernels (numba) when the JIT is enabled, else None: numba not importable, or
    CABLEBOT_NO_JIT=1 (e.g. inside a slow emulated guest where compiling would take a minute)."""
    if os.environ.get("CABLEBOT_NO_JIT", "") == "1":
        return None
    try:
        from controller.mechanics import kernels
    except ImportError:
        return None
    return kernels


def _all_finite(x) -> bool:
    """np.all(np.isfinite(x)) for a handful of floats, without numpy's per-call overhead."""
    return all(map(math.isfinite, x.tolist() if hasattr(x, "tolist") else x))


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
    # Allocators whose objective is |x - ref|^2 (the consistent IPK's): the curvature term of the
    # Lagrangian Hessian is passed to them by scaling the variables. "lp" minimises sum(x) instead.
    _NORM_ALLOCATORS = ("qp", "exact", "pi")

    def __init__(self, model: RobotModel, allocator: str = "qp", max_iter: int = 8,
                 tol_force: float = 1e-7, ref=None, *, jit: bool | None = None):
        """jit: run the per-cable arithmetic in controller.mechanics.kernels' compiled kernels (None: when
        numba is importable and CABLEBOT_NO_JIT is not 1; False: the pure-Python path; True:
        require the kernels). The kernels are compiled (or loaded from cache) here, never on a
        cycle. Both paths compute the same expressions in the same order."""
        self.model = model
        n = model.n
        self.n = n
        self.allocator_name = allocator
        self.allocator = make_allocator(allocator, n, 3)
        self.fallback = ExactAllocator(n, 3) if n == 4 else None
        self._least = ExactAllocator(n, 3) if n == 4 else make_allocator("pi", n, 3)
        self.max_iter = int(max_iter)
        self.tol_force = tol_force
        self.tol_span = 1e-10  # m: the catenaries' own residual at convergence
        self.inner_iter = 1
        self.guess_weight_share = 0.5  # of the cables' weight the cold guess hangs on the end-effector
        self.warm_radius = 0.5  # m: a warm start farther than this (in any cable's span) starts cold
        # N, largest tension step of the last outer iteration. Newton converges quadratically, so
        # the error left after a step of 1e-2 N is of the order of 1e-7 N (~1e-12 m in L).
        self.tol_tension = 1e-2
        # Safeguard of the curvature term: the diagonal Hessian entries are kept in this range
        # (a far-off first iterate can give a poor multiplier estimate; the solution never does).
        self.hess_min, self.hess_max = 0.05, 20.0
        self.ref = None if ref is None else np.asarray(ref, dtype=float)
        self.w = model.w
        self.inv_EA = inv_stiffness(model.EA)
        self.anchors = [tuple(float(v) for v in a) for a in model.anchors]
        self.target = model.wrench_target
        self.Hmin = 1e-6 * max(model.weight, 1.0)
        # Preallocated allocation problem.
        # The linearisation in x (columns a0, a1, a2 of A, bounds lb, ub: Python lists, the arithmetic
        # is scalar) and its scaled form (variables y = sqrt(p) x) handed to the allocator (numpy).
        self._a0, self._a1, self._a2 = [0.0] * n, [0.0] * n, [0.0] * n
        self._lb, self._ub = [0.0] * n, [0.0] * n
        self._sq, self._refl = [1.0] * n, [0.0] * n
        self._b = np.zeros(3)
        self._As = np.zeros((3, n), order="F")
        self._lbs = np.zeros(n)
        self._ubs = np.zeros(n)
        self._refs = np.zeros(n)
        self._sA = np.zeros((3, n), order="F")
        self._sb = np.array(self.target)
        self._slb = np.full(n, model.Tmin)
        self._sub = np.full(n, model.Tmax)
        # Per-cable workspace (Python lists of floats: the per-cable arithmetic is scalar).
        z = [0.0] * n
        self.s, self.h, self.ux, self.uy, self.le = list(z), list(z), list(z), list(z), list(z)
        self.H, self.V, self.L, self.k, self.mL = list(z), list(z), list(z), list(z), list(z)
        self.Te, self.g = list(z), list(z)
        self.d2V, self.d2L, self.Hxx = list(z), list(z), list(z)
        self.p = [1.0] * n
        self.lam = [0.0, 0.0, 0.0]
        self.inv = [(0.0, 0.0, 0.0, 0.0)] * n
        self.iters = [0] * n
        self._step_iters = [0] * n
        self.step_scale = 1.0  # the last finish()'s step factor (1: the full Newton step)
        self.phase1_steps = 0  # allocations since the last cold/warm start that needed phase 1
        kern = _load_kernels() if jit is None or jit else None
        if jit and kern is None:
            raise RuntimeError("ConsistentIPK(jit=True): numba kernels unavailable (numba missing or CABLEBOT_NO_JIT=1)")
        self._kern = kern
        self.jit = kern is not None
        if kern is not None:
            self._init_jit_workspace(kern)

    def _init_jit_workspace(self, kern) -> None:
        """The compiled path's workspace: one float64 row per per-cable quantity (the attributes
        above become views of its rows, so every other method reads the same names)."""
        n = self.n
        kern.warm_up(n)
        W = np.zeros((kern.NROWS, n))
        self._W = W
        self.s, self.h, self.ux, self.uy, self.le = W[kern.S], W[kern.HH], W[kern.UX], W[kern.UY], W[kern.LE]
        self.H, self.V, self.L, self.k, self.mL = W[kern.H], W[kern.V], W[kern.L], W[kern.K], W[kern.ML]
        self.Te, self.g = W[kern.TE], W[kern.G]
        self.d2V, self.d2L, self.Hxx = W[kern.D2V], W[kern.D2L], W[kern.HXX]
        self.p = W[kern.P]
        self.p[:] = 1.0
        self._a0, self._a1, self._a2 = W[kern.A0], W[kern.A1], W[kern.A2]
        self._lb, self._ub = W[kern.LB], W[kern.UB]
        self._sq = W[kern.SQ]
        self._sq[:] = 1.0
        self._refrow = W[kern.REF]
        self._lbs, self._ubs, self._refs = W[kern.LBS], W[kern.UBS], W[kern.REFS]
        self.lam = np.zeros(3)
        self.inv = np.zeros((n, 4))
        self.iters = np.zeros(n, dtype=np.int64)
        self._anchors_arr = np.ascontiguousarray(self.model.anchors, dtype=float)
        self._tmin, self._tmax = float(self.model.Tmin), float(self.model.Tmax)
        self._target = tuple(float(v) for v in self.target)

    def set_wrench(self, bx: float, by: float, bz: float) -> None:
        """The wrench b (N, frame {A}) the cables must supply from now on: sum_i f_i = b.

        The model's b is -F - m g_vec (:attr:`RobotModel.wrench_target`); the loop replaces it every
        cycle with its estimated mass and the planned inertial force, b = m (g e_z + a) - F. Both
        paths (numba and pure Python) and the cold guess read it from here. Allocation-free."""
        t = (float(bx), float(by), float(bz))
        self.target = t
        self._sb[0], self._sb[1] = t[0], t[1]
        if self._kern is not None:
            self._target = t

    # -- geometry and state ----------------------------------------------------------------
    def _geometry(self, pose) -> None:
        if hasattr(pose, "tolist"):
            pose = pose.tolist()  # (indexing an ndarray costs more than the conversion)
        px, py, pz = float(pose[0]), float(pose[1]), float(pose[2])
        if self._kern is not None:
            self._kern.geometry(self._W, self._anchors_arr, px, py, pz)
            return
        S, Hh, UX, UY, LE = self.s, self.h, self.ux, self.uy, self.le
        hyp = math.hypot
        for i, (ax, ay, az) in enumerate(self.anchors):
            dx, dy = ax - px, ay - py
            s = hyp(dx, dy)
            S[i], Hh[i] = s, az - pz
            UX[i], UY[i] = dx / s, dy / s
            LE[i] = hyp(s, az - pz)

    def _cold_state(self, pose) -> None:
        """The straight-line guess: min-norm straight-line tensions, then each cable's catenary.

        The straight-line equilibrium is given the cables' weight: a nearly straight cable hangs
        about half of its weight w Le on the end-effector, so the tensions are allocated against
        b + (0, 0, w sum(Le)/2). Without it the guess is about half the consistent tensions, and
        at the workspace's edges it leaves the long cables slack (tens of metres of sag).
        """
        A = wrench_matrix(self.model, pose, out=self._sA)
        self._sb[2] = self.target[2] + self.guess_weight_share * self.w * sum(self.le)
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
        H, V, L, k, mL, inv, s0, h0 = st[:8]
        if self._kern is not None:
            f = _as_f64
            return self._kern.warm_state(self._W, self.inv, f(H), f(V), f(L), f(k), f(mL),
                                         _as_f64_2d(inv), f(s0), f(h0), float(self.warm_radius))
        # The first-order prediction is only good nearby; from farther away the cold start (3-4
        # Newton steps anywhere in the workspace) is as fast and cannot be led astray.
        rad = self.warm_radius
        S, Hh, SV, SL = self.s, self.h, self.V, self.L
        for i in range(self.n):
            ds, dh = S[i] - s0[i], Hh[i] - h0[i]
            if abs(ds) > rad or abs(dh) > rad:
                return False  # (the cold state then overwrites every cable's V and L)
            i11, i12, i21, i22 = inv[i]
            SV[i] = V[i] + i11 * ds + i12 * dh
            SL[i] = L[i] + i21 * ds + i22 * dh
        # (slice assignment: the workspace lists keep their identity)
        self.H[:] = H
        self.k[:] = k
        self.mL[:] = mL
        self.inv[:] = inv
        return True

    # -- the two steps of a cycle ------------------------------------------------------------
    def allocate(self, pose, warm: IPKResult | None = None, ref=None, _keep_state: bool = False) -> Solution:
        """The tension allocation of one Newton (SQP) step at ``pose`` (warm: the previous IPKResult).

        Returns the allocator's Solution in x = end-effector tensions, N (falls back to the exact
        allocator when the QP's result is not usable). When the linearised bounds admit no
        solution, the returned x is a phase-1 step (the allocation with the bounds relaxed just
        enough, status infeasible) that :meth:`solve` follows toward the feasible set.
        """
        if not _keep_state:
            if self._kern is not None:
                self.iters[:] = 0
            else:
                self.iters = [0] * self.n
            self.phase1_steps = 0
            self._geometry(pose)
            if warm is None or not self._warm_state(warm):
                self._cold_state(pose)
        if self._kern is not None:
            return self._allocate_jit(ref)
        n, w, ie = self.n, self.w, self.inv_EA
        a0, a1, a2, lb, ub = self._a0, self._a1, self._a2, self._lb, self._ub
        bx, by, bz = self.target
        tmin, tmax = self.model.Tmin, self.model.Tmax
        hmin_H = self.Hmin
        curv = self.allocator_name in self._NORM_ALLOCATORS
        r = self.ref if ref is None else ref
        # (the workspace lists bound to locals: the loop is scalar arithmetic, attribute look-ups
        # were a good part of its cost)
        SH, SV, SL, SK, SML, INV = self.H, self.V, self.L, self.k, self.mL, self.inv
        TE, G, UX, UY, D2V, D2L, HXX = self.Te, self.g, self.ux, self.uy, self.d2V, self.d2L, self.Hxx
        hyp = math.hypot
        for i in range(n):
            H, V, L, k, mL = SH[i], SV[i], SL[i], SK[i], SML[i]
            te = hyp(H, V)
            if not (0.0 < te < 1e300 and abs(V * k) < 1e300 and abs(L) < 1e300):
                # A diverged iterate (only at poses without a solution, outside the workspace).
                return Solution(np.full(n, math.nan), NUMERICS, 0, math.inf, math.inf, solver=self.allocator_name,
                                detail=f"cable {i + 1}'s state is not finite (H = {H:.3g} N, V = {V:.3g} N)")
            dte = (H + V * k) / te  # dT_e/dH along the cable through the fixed (s, h)
            if dte < 1e-6:
                dte = 1e-6  # T_e must grow with H on the branch we use; guard the division
            g = 1.0 / dte  # dH/dx
            TE[i], G[i] = te, g
            c0 = H - te * g  # H = c0 + g x
            cz = V - k * te * g  # V = cz + k g x
            ux, uy = UX[i], UY[i]
            a0[i], a1[i], a2[i] = g * ux, g * uy, g * k
            bx -= c0 * ux
            by -= c0 * uy
            bz -= cz
            if curv:
                # Second derivatives of H(x) and V(x): the curvature of cable i's contribution
                # c_i(x_i) = (H u, V) to the equilibrium (the problem is separable per cable).
                i11, i12, i21, i22 = INV[i]
                d2V, d2L = curvature_given_H(H, V, L, k, mL, i11, i12, i21, i22, w, ie)
                x2 = (1.0 + k * k + V * d2V - dte * dte) / te  # d2T_e/dH2
                D2V[i], D2L[i], HXX[i] = d2V, d2L, -x2 * g * g * g
            else:
                D2V[i] = D2L[i] = HXX[i] = 0.0
            # Bounds on the largest tension T_l(x), linearised (exact slope: Newton on the bound too).
            vt = V + w * L
            if abs(vt) >= abs(V):
                tl = hyp(H, vt)
                slope = (H + vt * (k + w * mL)) / tl * g
            else:
                tl, slope = te, 1.0
            if not slope > 1e-3:
                slope = 1.0
            lo = te + (tmin - tl) / slope
            hmin = te - (H - hmin_H) / g  # keep H > 0
            lb[i] = lo if lo > hmin else hmin
            ub[i] = te + (tmax - tl) / slope
        b = self._b
        b[0], b[1], b[2] = bx, by, bz
        # The Newton QP  min 1/2 (x - x_k)' P (x - x_k) + (x_k - ref)' (x - x_k), P = diag(p),
        # is  min 1/2 (x - q)' P (x - q)  with q = x_k + (ref - x_k)/p; in y = sqrt(p) x it is the
        # allocators' own  min 1/2 |y - sqrt(p) q|^2  s.t. (A / sqrt(p)) y = b, sqrt(p) lb <= y <= sqrt(p) ub.
        sq = self._sq
        As, lbs, ubs, refs = self._As, self._lbs, self._ubs, self._refs
        if curv:
            self._hessian(r)
            pd, Te = self.p, self.Te
            for i in range(n):
                p = pd[i]
                si = math.sqrt(p)
                sq[i] = si
                te = Te[i]
                refs[i] = si * (te + ((0.0 if r is None else float(r[i])) - te) / p)
                As[0, i] = a0[i] / si
                As[1, i] = a1[i] / si
                As[2, i] = a2[i] / si
                lbs[i] = lb[i] * si
                ubs[i] = ub[i] * si
        else:
            for i in range(n):
                sq[i] = 1.0
                refs[i] = 0.0 if r is None else float(r[i])
                As[0, i] = a0[i]
                As[1, i] = a1[i]
                As[2, i] = a2[i]
                lbs[i] = lb[i]
                ubs[i] = ub[i]
        rs = refs if (curv or r is not None) else None
        return self._allocate_solve(As, b, lbs, ubs, rs, r)

    def _allocate_jit(self, ref) -> Solution:
        """allocate()'s linearisation, Hessian and scaling in one compiled kernel (same arithmetic)."""
        kern, W = self._kern, self._W
        curv = self.allocator_name in self._NORM_ALLOCATORS
        r = self.ref if ref is None else ref
        has_ref = r is not None
        if has_ref:
            self._refrow[:] = r
        bx, by, bz = self._target
        bad = kern.linearise(W, self.inv, self._As, self._b, self.lam, self.w, self.inv_EA, bx, by, bz,
                             self._tmin, self._tmax, self.Hmin, curv, has_ref, self.hess_min, self.hess_max)
        if bad >= 0:
            H, V = float(self.H[bad]), float(self.V[bad])
            return Solution(np.full(self.n, math.nan), NUMERICS, 0, math.inf, math.inf, solver=self.allocator_name,
                            detail=f"cable {bad + 1}'s state is not finite (H = {H:.3g} N, V = {V:.3g} N)")
        rs = self._refs if (curv or has_ref) else None
        return self._allocate_solve(self._As, self._b, self._lbs, self._ubs, rs, r)

    def _allocate_solve(self, As, b, lbs, ubs, rs, r) -> Solution:
        """The scaled QP's solve, its fallback, phase-1 step and polish, back in x."""
        sol = self.allocator.solve(As, b, lbs, ubs, rs)
        ok = sol.ok
        if not ok and self.fallback is not None and self.allocator_name != "pi":
            fb = self.fallback.solve(As, b, lbs, ubs, rs)
            if fb.ok or not _all_finite(sol.x):
                fb.detail = f"fallback after {self.allocator_name}: {sol.status}"
                sol = fb
                ok = sol.ok
        if sol.code == INFEASIBLE or not _all_finite(sol.x):
            sol = self._phase1(As, b, lbs, ubs, rs, sol)
        elif ok and sol.solver != "exact" and self.fallback is not None:
            self._polish(sol, As, b, lbs, ubs, rs)
        return self._unscale(sol, r)

    def _polish(self, sol: Solution, As, b, lbs, ubs, rs) -> None:
        """An interior-point QP leaves an active bound slightly inside (~1e-8 relative, ~1e-5 N,
        ~1e-7 m in L at the fixed point). With one degree of redundancy the same QP has a closed
        form: where a bound is (nearly) active, take its x (the Solution keeps its solver's status
        and iterations; ``detail`` says so)."""
        y = sol.x.tolist()
        for yi, lo, hi in zip(y, lbs.tolist(), ubs.tolist()):
            tol = 1e-6 * (1.0 + abs(yi))
            if yi - lo <= tol or hi - yi <= tol:
                break
        else:
            return
        ex = self.fallback.solve(As, b, lbs, ubs, rs)
        if ex.ok:
            sol.x, sol.eq_residual, sol.bound_violation = ex.x, ex.eq_residual, ex.bound_violation
            sol.detail = (sol.detail + "; " if sol.detail else "") + "active bound polished (exact)"

    def _hessian(self, r) -> None:
        """The Lagrangian Hessian's diagonal p (in x) from least-squares multipliers at x_k.

        Stationarity (x - ref) + A' lam = 0 on the cables not at a bound gives lam; then
        p_i = 1 + lam . c_i''(x_i) with c_i'' = (u_i H'', V'') (H'' = d2H/dx2, V'' = d2V/dx2).
        At a solution with one bound active its cable's p does not matter (the step there is fixed
        by the constraints), so a cable at a bound only leaves the estimate.
        """
        n = self.n
        A0, A1, A2, lb, ub = self._a0, self._a1, self._a2, self._lb, self._ub
        m00 = m01 = m02 = m11 = m12 = m22 = r0 = r1 = r2 = 0.0
        free = 0
        TE = self.Te
        for sweep in (0, 1):
            for i in range(n):
                te = TE[i]
                tol = 1e-7 * (1.0 + te)
                if sweep == 0 and not (lb[i] + tol < te < ub[i] - tol):
                    continue
                a0, a1, a2 = A0[i], A1[i], A2[i]
                gi = te - (0.0 if r is None else float(r[i]))
                m00 += a0 * a0; m01 += a0 * a1; m02 += a0 * a2
                m11 += a1 * a1; m12 += a1 * a2; m22 += a2 * a2
                r0 -= a0 * gi; r1 -= a1 * gi; r2 -= a2 * gi
                free += 1
            if free >= 3:
                break
            # Fewer than 3 cables off their bounds (a far-off iterate): use them all.
            m00 = m01 = m02 = m11 = m12 = m22 = r0 = r1 = r2 = 0.0
            free = 0
        lam = solve_sym3(m00, m01, m02, m11, m12, m22, r0, r1, r2)
        if lam is None:
            lam = (0.0, 0.0, 0.0)
        self.lam[0], self.lam[1], self.lam[2] = lam
        lx, ly, lz = lam
        pmin, pmax = self.hess_min, self.hess_max
        G, K, HXX, D2V, UX, UY, P = self.g, self.k, self.Hxx, self.d2V, self.ux, self.uy, self.p
        for i in range(n):
            g, k, hxx = G[i], K[i], HXX[i]
            vxx = D2V[i] * g * g + k * hxx
            p = 1.0 + (lx * UX[i] + ly * UY[i]) * hxx + lz * vxx
            P[i] = pmin if not p > pmin else (pmax if p > pmax else p)

    def _phase1(self, As, b, lbs, ubs, rs, sol: Solution) -> Solution:
        """The linearised bounds leave no point: step to the allocation with the bounds relaxed
        just enough (around the point of least worst violation on the equilibrium's solution set)."""
        self.phase1_steps += 1
        least = self._least.solve(As, b, lbs, ubs, rs)
        y = least.x
        if not _all_finite(y):
            return sol
        lo = np.minimum(lbs, y)
        hi = np.maximum(ubs, y)
        relax = max(max(float(lbs[i] - y[i]), float(y[i] - ubs[i])) for i in range(self.n))
        step = self.allocator.solve(As, b, lo, hi, rs)
        if not (step.ok and _all_finite(step.x)):
            step = least
        step.code = INFEASIBLE
        step.detail = f"linearised bounds infeasible (relaxed by {relax:.3g} N): phase-1 step"
        return step

    def _unscale(self, sol: Solution, r) -> Solution:
        """Back from y = sqrt(p) x to x: the Solution's x, bound violation and objective in x."""
        if self._kern is not None:
            x, viol, obj = self._kern.unscale(self._W, _as_f64(sol.x), r is not None)
            sol.x = x
            sol.bound_violation = viol if viol == viol else math.inf
            sol.objective = obj
            return sol
        sq, lb, ub = self._sq, self._lb, self._ub
        x = list(map(_truediv, sol.x.tolist(), sq))
        viol = 0.0
        for xi, lo, hi in zip(x, lb, ub):
            v = lo - xi
            v2 = xi - hi
            if v2 > v:  # (max(v, v2) exactly)
                v = v2
            if v > viol:
                viol = v
        if r is None:
            obj = 0.0
            for xi in x:
                obj += xi * xi
        else:
            obj = 0.0
            for i, xi in enumerate(x):
                d = xi - float(r[i])
                obj += d * d
        sol.x = np.array(x)
        sol.bound_violation = viol if viol == viol else math.inf
        sol.objective = obj
        return sol

    def finish(self, pose, allocation: Solution, warm: IPKResult | None = None) -> IPKResult:
        """H from the allocation, then each cable's exact catenary (V, L); the IPKResult."""
        if self._kern is not None:
            alpha, span_res, fx, fy, fz = self._kern.finish(
                self._W, self.inv, self.iters, _as_f64(allocation.x), self.w, self.inv_EA, self.Hmin,
                int(self.inner_iter), SPAN_RTOL)
            self.step_scale = alpha
            bx, by, bz = self.target
            resid = math.hypot(fx - bx, fy - by, fz - bz)
            return self._result_jit(pose, allocation, resid, span_res)
        w, ie = self.w, self.inv_EA
        x = allocation.x
        x = x.tolist() if hasattr(x, "tolist") else [float(v) for v in x]
        n = self.n
        SH, SV, SL, SK, SML, INV = self.H, self.V, self.L, self.k, self.mL, self.inv
        TE, G, HXX, D2V, D2L = self.Te, self.g, self.Hxx, self.d2V, self.d2L
        S, Hh, UX, UY, ITERS = self.s, self.h, self.ux, self.uy, self.iters
        # Safeguard for far-off iterates (cold starts at the workspace's edges, where the straight-line
        # guess leaves long cables slack): scale the whole step so that no H more than doubles or
        # falls below half. Near the solution the factor is 1 and the Newton step is taken whole.
        alpha = 1.0
        for i in range(n):
            dH = (x[i] - TE[i]) * G[i]
            cap = SH[i] if dH > 0.0 else 0.5 * SH[i]
            if abs(dH) * alpha > cap:
                alpha = cap / abs(dH)
        self.step_scale = alpha
        fx = fy = fz = 0.0
        span_res = 0.0
        hmin_H, inner, rtol = self.Hmin, self.inner_iter, SPAN_RTOL  # (positional: cheaper)
        one_step = inner == 1 and ie != 0.0  # the loop's case: one elastic Newton step, in one body
        TEn, TT, TLG, hyp = [0.0] * n, [0.0] * n, [0.0] * n, math.hypot
        for i in range(n):
            dx = (x[i] - TE[i]) * alpha
            # H(x) to second order (the first-order map alone would leave an O(dx^2) error), the
            # second-order term only where it is a correction (it is not, far from the solution).
            dH = dx * G[i]
            d2 = 0.5 * HXX[i] * dx * dx
            if abs(d2) <= 0.25 * abs(dH):
                dH += d2
            H0 = SH[i]
            H = H0 + dH
            if H < hmin_H:
                H = hmin_H
                dH = H - H0
            V0 = SV[i] + (SK[i] + 0.5 * D2V[i] * dH) * dH
            L0 = SL[i] + (SML[i] + 0.5 * D2L[i] * dH) * dH
            # One Newton step per cable per outer iteration: the outer loop is itself a Newton on the
            # whole system, and the span residual is part of its convergence test.
            if one_step:
                V, L, k, mL, i11, i12, i21, i22, it, sr = newton_step_given_H(H, S[i], Hh[i], w, ie, V0, L0)
            else:
                V, L, k, mL, i11, i12, i21, i22, it, sr = solve_given_H(H, S[i], Hh[i], w, ie, V0, L0, rtol, inner)
            SH[i], SV[i], SL[i], SK[i], SML[i] = H, V, L, k, mL
            INV[i] = (i11, i12, i21, i22)
            ITERS[i] += it
            if sr > span_res:  # (max(span_res, sr), NaN included)
                span_res = sr
            fx += H * UX[i]
            fy += H * UY[i]
            fz += V
            # The tensions at both ends and the largest along the cable (V(sigma) = V + w sigma).
            vt = V + w * L
            TEn[i] = hyp(H, V)
            TT[i] = hyp(H, vt)
            TLG[i] = hyp(H, vt if abs(vt) >= abs(V) else V)
        bx, by, bz = self.target
        resid = math.hypot(fx - bx, fy - by, fz - bz)  # (hypot: no OverflowError on a diverged step)
        return self._result(pose, allocation, resid, span_res, te=TEn, tt=TT, largest=TLG)

    def _result_jit(self, pose, allocation: Solution, resid: float, span_res: float, outer: int = 1) -> IPKResult:
        """:meth:`_result` of the compiled path: one copy of the workspace, the result's arrays and
        warm state are rows of it (fresh: the result stays valid after later calls)."""
        kern = self._kern
        C = self._W.copy()
        ok_alloc = allocation.ok
        converged = ok_alloc and resid <= self.tol_force * (1.0 + self.model.weight / 1000.0) * 10.0
        status = "solved" if converged else ("allocation " + allocation.status if not ok_alloc else "not converged")
        state = (C[kern.H], C[kern.V], C[kern.L], C[kern.K], C[kern.ML], self.inv.copy(), C[kern.S], C[kern.HH])
        return IPKResult(np.array(pose, dtype=float), C[kern.L], C[kern.LE], C[kern.TLG],
                         C[kern.TEN], C[kern.TT], C[kern.H], C[kern.V],
                         self.iters.copy(), resid, status, converged, allocation=allocation,
                         method="consistent", outer_iterations=outer, span_residual_m=span_res,
                         extra={"state": state, "multipliers": tuple(self.lam.tolist()),
                                "hessian_diag": tuple(self.p.tolist()), "phase1_steps": self.phase1_steps})

    def _result(self, pose, allocation: Solution, resid: float, span_res: float, outer: int = 1,
                te: list | None = None, tt: list | None = None, largest: list | None = None) -> IPKResult:
        """The IPKResult of the current state: fresh arrays (a result stays valid after later calls;
        the loop keeps the last one as its warm start), the per-cable tensions on floats (given by
        :meth:`finish`, which has them at hand, or computed here)."""
        Hl, Vl, Ll = self.H, self.V, self.L
        if te is None:
            w = self.w
            te, tt, largest = [0.0] * self.n, [0.0] * self.n, [0.0] * self.n
            hyp = math.hypot
            for i in range(self.n):
                H, V = Hl[i], Vl[i]
                vt = V + w * Ll[i]
                te[i] = hyp(H, V)
                tt[i] = hyp(H, vt)
                largest[i] = hyp(H, vt if abs(vt) >= abs(V) else V)
        ok_alloc = allocation.ok
        converged = ok_alloc and resid <= self.tol_force * (1.0 + self.model.weight / 1000.0) * 10.0
        status = "solved" if converged else ("allocation " + allocation.status if not ok_alloc else "not converged")
        state = (list(Hl), list(Vl), list(Ll), list(self.k), list(self.mL), list(self.inv),
                 list(self.s), list(self.h))
        return IPKResult(np.array(pose, dtype=float), np.array(Ll), np.array(self.le), np.array(largest),
                         np.array(te), np.array(tt), np.array(Hl), np.array(Vl),
                         np.array(self.iters), resid, status, converged, allocation=allocation,
                         method="consistent", outer_iterations=outer, span_residual_m=span_res,
                         extra={"state": state, "multipliers": tuple(self.lam), "hessian_diag": tuple(self.p),
                                "phase1_steps": self.phase1_steps})

    def solve(self, pose, warm: IPKResult | None = None, ref=None) -> IPKResult:
        """Newton (SQP) steps, allocate + finish, until converged (or max_iter).

        Converged: the allocation is feasible, the equilibrium residual is below ``tol_force``,
        the catenaries hold to ``tol_span`` and the last tension step was below ``tol_tension``.
        Steps whose linearised bounds are infeasible are phase-1 steps (see :meth:`allocate`);
        the pose is reported infeasible only if the bounds still cannot be met after max_iter.
        """
        res = None
        sol = None
        for outer in range(1, self.max_iter + 1):
            sol = self.allocate(pose, warm, ref, _keep_state=outer > 1)
            if not _all_finite(sol.x):
                break
            te = self.Te
            step = max(abs(float(sol.x[i]) - te[i]) for i in range(self.n))
            res = self.finish(pose, sol)
            res.outer_iterations = outer
            if not math.isfinite(res.equilibrium_residual_N):
                break  # diverged (a pose without a solution, far outside the workspace): give up
            if (sol.ok and res.equilibrium_residual_N <= self.tol_force and res.span_residual_m <= self.tol_span
                    and step <= self.tol_tension):
                res.converged = True
                res.status = "solved"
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


def _as_f64(v) -> np.ndarray:
    """v as a contiguous float64 array (no copy when it already is one)."""
    if type(v) is np.ndarray and v.dtype == np.float64 and v.flags.c_contiguous:
        return v
    return np.ascontiguousarray(v, dtype=np.float64)


def _as_f64_2d(v) -> np.ndarray:
    """The (n, 4) inverse Jacobians of a warm state as a contiguous float64 array."""
    if type(v) is np.ndarray and v.dtype == np.float64 and v.ndim == 2 and v.flags.c_contiguous:
        return v
    return np.ascontiguousarray(np.array([list(r) for r in v], dtype=np.float64))


def make_ipk(model: RobotModel, method: str = "consistent", allocator: str | None = None, max_iter: int | None = None):
    """An IPK solver by method name. allocator: "qp" | "lp" | "pi" (default: qp; lp for thesis)."""
    if method == "consistent":
        return ConsistentIPK(model, allocator or "qp", max_iter or 8)
    if method == "thesis":
        return ThesisIPK(model, allocator or "lp", max_iter or 30)
    if method == "straight":
        return StraightIPK(model, allocator or "qp")
    raise InputError(f"unknown IPK method {method!r} (expected one of {', '.join(METHODS)})")
