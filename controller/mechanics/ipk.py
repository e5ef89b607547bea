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
scaling, unscaling, the catenary steps and tensions) is written once, in controller/mechanics/kernels.py,
on a workspace allocated once here; numba compiles it for the loop (compiled, or loaded from numba's
cache, when the solver is constructed), and the same functions run as plain Python (on the workspace's
Python lists) when numba cannot be imported, with CABLEBOT_NO_JIT=1 or NUMBA_DISABLE_JIT=1, or with
``jit=False``. piqp's DenseSolver call stays in Python. tests/test_kernels.py compares the two executions.
A result's arrays are fresh (a result stays valid after later calls: the loop keeps it as its
warm start).

The loop's fused step (compiled execution, piqp allocator, warm start): ``step_allocate(p_k, prev)``
then ``res = step_finish(p_k)`` computes the same as allocate + finish with four calls from Python
(one kernel, piqp's update and solve, one kernel): kernels.loop_allocate (geometry, warm prediction,
linearisation, piqp's data in one buffer) and kernels.loop_finish (the QP's residuals and acceptance,
unscaling, the catenary steps, the result's copies). Its results live in two preallocated buffers
used in turn, never the one holding the warm start it was given: a result stays valid until the
second step after it (the loop keeps only the last one as its warm start). Whatever the fused step
does not cover (a cold start, a QP result that is not usable as it is or needs polishing, other
allocators, the JIT off) goes through allocate + finish, which give the same numbers
(tests/test_ipk_step.py).
"""

from __future__ import annotations

import math

import numpy as np

from protocol.errors import InputError

from controller.mechanics.allocation import ExactAllocator, QPAllocator, Solution, make_allocator
from controller.mechanics import kernels
from controller.mechanics.allocation.qp import _BIG, _CODES
from controller.mechanics.allocation.solution import INFEASIBLE, NUMERICS, SOLVED
from controller.mechanics.catenary import SPAN_RTOL, inv_stiffness, solve_given_H
from controller.mechanics.kernels import (P_BIG, P_BX, P_BY, P_BZ, P_CURV, P_HMIN, P_IEA, P_INNER,
                                          P_PMAX, P_PMIN, P_POLISH, P_PX, P_PY, P_PZ, P_RAD, P_RTOL, P_TMAX,
                                          P_TMIN, P_TOLCAP, P_W, R_AX, R_AY, R_AZ, R_D2L, R_D2V, R_G, R_H,
                                          R_HH, R_HXX, R_I11, R_I12, R_I21, R_I22, R_K, R_L, R_LE, R_ML, R_P,
                                          R_REF, R_S, R_TE, R_TEN, R_TLG, R_TT, R_UX, R_UY, R_V)
from controller.mechanics.model import RobotModel
from controller.mechanics.results import IPKResult
from controller.mechanics.straight import wrench_matrix
from controller.mechanics.thesis import ThesisIPK

METHODS = ("consistent", "thesis", "straight")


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
        # The chords' kernel (compiled when the JIT is on) and the anchors in its workspace rows.
        kern = kernels.compiled()
        self._k = kern if kern is not None else kernels.PYTHON
        self._W = kernels.workspace(model.n, kern is not None)
        for r, col in ((R_AX, 0), (R_AY, 1), (R_AZ, 2)):
            self._W[r][:] = [float(a[col]) for a in model.anchors]

    def lengths(self, pose) -> np.ndarray:
        """The straight-line IPK proper: each cable's chord |P_i - p| (m) at the pose (m, {A}), a
        fresh array (one compiled call: the cheapest thing the loop can call)."""
        out = np.empty(self.model.n)
        if hasattr(pose, "tolist"):
            pose = pose.tolist()
        self._k.chords(self._W, pose[0], pose[1], pose[2], out)
        return out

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
        """jit: the execution of the per-cable arithmetic (controller.mechanics.kernels): None,
        compiled by numba unless the JIT is off (kernels.jit_off_reason); False, plain Python; True,
        compiled or RuntimeError. The kernels are compiled (or loaded from cache) here, never on a
        cycle. Both executions run the same functions."""
        self.model = model
        n = model.n
        self.n = n
        self.allocator_name = allocator
        self.allocator = make_allocator(allocator, n, 3)
        # The loop's allocator for step_allocate (e.g. piqp capped, at the loop's tolerances; the same
        # objective as ``allocator``); None: ``allocator``. solve() always uses ``allocator``.
        self.loop_qp = None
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
        self.target = model.wrench_target
        self._target = tuple(float(v) for v in self.target)
        self._tmin, self._tmax = float(model.Tmin), float(model.Tmax)
        self.Hmin = 1e-6 * max(model.weight, 1.0)
        kern = kernels.compiled() if jit is None or jit else None
        if jit and kern is None:
            raise RuntimeError(f"ConsistentIPK(jit=True): numba kernels unavailable ({kernels.jit_off_reason()})")
        self.jit = kern is not None
        self._k = kern if kern is not None else kernels.PYTHON
        # The per-cable workspace (kernels.workspace: a float64 ndarray for the compiled execution,
        # Python lists for the plain one); the attributes below are its rows.
        W = kernels.workspace(n, self.jit)
        self._W = W
        for r, col in ((R_AX, 0), (R_AY, 1), (R_AZ, 2)):
            W[r][:] = [float(a[col]) for a in model.anchors]
        self.s, self.h, self.ux, self.uy, self.le = W[R_S], W[R_HH], W[R_UX], W[R_UY], W[R_LE]
        self.H, self.V, self.L, self.k, self.mL = W[R_H], W[R_V], W[R_L], W[R_K], W[R_ML]
        self.Te, self.g, self.p = W[R_TE], W[R_G], W[R_P]
        self.d2V, self.d2L, self.Hxx = W[R_D2V], W[R_D2L], W[R_HXX]
        self._inv_rows = (W[R_I11], W[R_I12], W[R_I21], W[R_I22])
        self._refrow = W[R_REF]
        self.lam = np.zeros(3) if self.jit else [0.0, 0.0, 0.0]
        self.iters = np.zeros(n, dtype=np.int64) if self.jit else [0] * n
        self._zero_iters = [0] * n
        # The allocation problem handed to the allocators (numpy, preallocated): the scaled
        # equilibrium As y = b and bounds (variables y = sqrt(p) x), and the straight-line guess's.
        self._b = np.zeros(3)
        self._As = np.zeros((3, n), order="F")
        self._lbs = np.zeros(n)
        self._ubs = np.zeros(n)
        self._refs = np.zeros(n)
        self._sA = np.zeros((3, n), order="F")
        self._sb = np.array(self.target)
        self._slb = np.full(n, model.Tmin)
        self._sub = np.full(n, model.Tmax)
        self.step_scale = 1.0  # the last finish()'s step factor (1: the full Newton step)
        self.phase1_steps = 0  # allocations since the last cold/warm start that needed phase 1
        # The fused step's parameters, piqp's data buffer (its slices are update()'s arrays) and the
        # two result buffers (see the module docstring).
        par = np.zeros(kernels.NPAR)
        par[P_RAD], par[P_TMIN], par[P_TMAX], par[P_HMIN] = self.warm_radius, self._tmin, self._tmax, self.Hmin
        par[P_PMIN], par[P_PMAX], par[P_CURV], par[P_BIG] = self.hess_min, self.hess_max, 1.0, _BIG
        par[P_INNER], par[P_RTOL] = float(self.inner_iter), SPAN_RTOL
        par[P_POLISH] = 1e-6 if self.fallback is not None else -math.inf  # (the tolerance of _polish)
        par[P_BX], par[P_BY], par[P_BZ] = self._target
        self._par = par
        Q = np.zeros(kernels.q_size(n))
        self._Q = Q
        self._qc, self._qA, self._qb, self._qlb, self._qub, As, b, lbs, ubs, refs, lam = kernels.q_views(Q, n)
        if self.jit:  # (the IPK's scaled problem lives in Q, where the fused step writes it)
            self._As, self._b, self._lbs, self._ubs, self._refs, self.lam = As, b, lbs, ubs, refs, lam
        self._bufs = (_StepBuffer(n), _StepBuffer(n)) if self.jit else ()
        self._fast = False
        self._step_sol: Solution | None = None
        self._step_warm: IPKResult | None = None
        self._step_code = 0
        self._step_alloc: QPAllocator | None = None
        self._tol_converged = self.tol_force * (1.0 + model.weight / 1000.0) * 10.0  # as _result's

    def _step_qp(self):
        """The fused step's piqp allocator, or None when the step cannot be fused (JIT off, another
        allocator, a reference tension)."""
        qp = self.loop_qp or self.allocator
        return qp if (self.jit and type(qp) is QPAllocator and self.ref is None) else None

    def _vec(self, v):
        """A vector argument of a kernel in this execution's form: float64 ndarray or list of floats."""
        if self.jit:
            return _as_f64(v)
        return v.tolist() if hasattr(v, "tolist") else [float(e) for e in v]

    @property
    def inv(self) -> list[tuple[float, float, float, float]]:
        """Each cable's inverse span Jacobian (i11, i12, i21, i22) in (V, L) at fixed H (a copy)."""
        return list(zip(*(map(float, r) for r in self._inv_rows)))

    def set_wrench(self, bx: float, by: float, bz: float) -> None:
        """The wrench b (N, frame {A}) the cables must supply from now on: sum_i f_i = b.

        The model's b is -F - m g_vec (:attr:`RobotModel.wrench_target`); the loop replaces it every
        cycle with its estimated mass and the planned inertial force, b = m (g e_z + a) - F. The
        linearisation, the residual and the cold guess read it from here. Allocation-free."""
        t = (float(bx), float(by), float(bz))
        self.target = t
        self._target = t
        self._sb[0], self._sb[1] = t[0], t[1]
        par = self._par
        par[P_BX], par[P_BY], par[P_BZ] = t

    def set_rope(self, w: float, inv_EA: float) -> None:
        """The rope's weight per metre w (N/m) and compliance inv_EA = 1/EA (1/N; 0 = inextensible)
        from now on, in place of the model's (the loop's online rope identification). Allocation-free."""
        self.w = float(w)
        self.inv_EA = float(inv_EA)

    # -- geometry and state ----------------------------------------------------------------
    def _geometry(self, pose) -> None:
        if hasattr(pose, "tolist"):
            pose = pose.tolist()  # (indexing an ndarray costs more than the conversion)
        self._k.geometry(self._W, float(pose[0]), float(pose[1]), float(pose[2]))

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
            I11, I12, I21, I22 = self._inv_rows
            I11[i], I12[i], I21[i], I22[i] = i11, i12, i21, i22

    def _warm_state(self, warm: IPKResult) -> bool:
        """Predict (V, L) at the new geometry from the warm result's sensitivities (fixed H)."""
        st = warm.extra.get("state") if warm is not None else None
        if st is None or warm.method != "consistent" or len(st) != kernels.NROWS or len(st[0]) != self.n:
            return False
        # (the state is a copy of a workspace, as this execution or the other one keeps it)
        ST = _as_f64_2d(st) if self.jit else (st.tolist() if hasattr(st, "tolist") else st)
        return self._k.warm_state(self._W, ST, float(self.warm_radius))

    # -- the two steps of a cycle ------------------------------------------------------------
    def allocate(self, pose, warm: IPKResult | None = None, ref=None, _keep_state: bool = False,
                 allocator=None) -> Solution:
        """The tension allocation of one Newton (SQP) step at ``pose`` (warm: the previous IPKResult).

        Returns the allocator's Solution in x = end-effector tensions, N (falls back to the exact
        allocator when the QP's result is not usable). When the linearised bounds admit no
        solution, the returned x is a phase-1 step (the allocation with the bounds relaxed just
        enough, status infeasible) that :meth:`solve` follows toward the feasible set. ``allocator``:
        the QP's solver (default :attr:`allocator`; the loop passes its capped one, :attr:`loop_qp`).
        """
        if not _keep_state:
            self.iters[:] = self._zero_iters
            self.phase1_steps = 0
            self._geometry(pose)
            if warm is None or not self._warm_state(warm):
                self._cold_state(pose)
        curv = self.allocator_name in self._NORM_ALLOCATORS
        r = self.ref if ref is None else ref
        has_ref = r is not None
        if has_ref:
            self._refrow[:] = [float(v) for v in r]
        bx, by, bz = self._target
        bad = self._k.linearise(self._W, self._As, self._b, self._lbs, self._ubs, self._refs, self.lam, self.w,
                                self.inv_EA, bx, by, bz, self._tmin, self._tmax, self.Hmin, curv, has_ref,
                                self.hess_min, self.hess_max)
        if bad >= 0:
            H, V = float(self.H[bad]), float(self.V[bad])
            return Solution(np.full(self.n, math.nan), NUMERICS, 0, math.inf, math.inf, solver=self.allocator_name,
                            detail=f"cable {bad + 1}'s state is not finite (H = {H:.3g} N, V = {V:.3g} N)")
        rs = self._refs if (curv or has_ref) else None
        return self._allocate_solve(self._As, self._b, self._lbs, self._ubs, rs, r, allocator or self.allocator)

    def _allocate_solve(self, As, b, lbs, ubs, rs, r, allocator) -> Solution:
        """The scaled QP's solve, its fallback, phase-1 step and polish, back in x."""
        return self._after_qp(allocator.solve(As, b, lbs, ubs, rs), As, b, lbs, ubs, rs, r, allocator)

    def _after_qp(self, sol: Solution, As, b, lbs, ubs, rs, r, allocator) -> Solution:
        """The scaled QP's solution sol: its fallback, phase-1 step and polish, back in x."""
        ok = sol.ok
        if not ok and self.fallback is not None and self.allocator_name != "pi":
            fb = self.fallback.solve(As, b, lbs, ubs, rs)
            if fb.ok or not _all_finite(sol.x):
                fb.detail = f"fallback after {self.allocator_name}: {sol.status}"
                sol = fb
                ok = sol.ok
        if sol.code == INFEASIBLE or not _all_finite(sol.x):
            sol = self._phase1(As, b, lbs, ubs, rs, sol, allocator)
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

    def _phase1(self, As, b, lbs, ubs, rs, sol: Solution, allocator) -> Solution:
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
        step = allocator.solve(As, b, lo, hi, rs)
        if not (step.ok and _all_finite(step.x)):
            step = least
        step.code = INFEASIBLE
        step.detail = f"linearised bounds infeasible (relaxed by {relax:.3g} N): phase-1 step"
        return step

    def _unscale(self, sol: Solution, r) -> Solution:
        """Back from y = sqrt(p) x to x: the Solution's x, bound violation and objective in x."""
        x = np.empty(self.n) if self.jit else [0.0] * self.n
        viol, obj = self._k.unscale(self._W, self._vec(sol.x), x, r is not None)
        sol.x = x if self.jit else np.array(x)
        sol.bound_violation = float(viol) if viol == viol else math.inf
        sol.objective = float(obj)
        return sol

    def finish(self, pose, allocation: Solution, warm: IPKResult | None = None) -> IPKResult:
        """H from the allocation, then each cable's exact catenary (V, L); the IPKResult."""
        alpha, span_res, fx, fy, fz = self._k.finish(
            self._W, self.iters, self._vec(allocation.x), self.w, self.inv_EA, self.Hmin,
            int(self.inner_iter), SPAN_RTOL)
        self.step_scale = alpha
        bx, by, bz = self._target
        resid = math.hypot(fx - bx, fy - by, fz - bz)  # (hypot: no OverflowError on a diverged step)
        return self._result(pose, allocation, resid, span_res)

    def _result(self, pose, allocation: Solution, resid: float, span_res: float, outer: int = 1) -> IPKResult:
        """The IPKResult of the current state: fresh arrays, and a copy of the workspace as the warm
        state (a result stays valid after later calls; the loop keeps the last one as its warm start).
        Compiled execution: one copy of the ndarray workspace, its rows the result's arrays; Python
        execution: the workspace's lists copied, the result's seven rows in one array."""
        W = self._W
        if self.jit:
            state = C = W.copy()
            L, LE, TLG, TEN, TT, H, V = C[R_L], C[R_LE], C[R_TLG], C[R_TEN], C[R_TT], C[R_H], C[R_V]
        else:
            state = [r[:] for r in W]
            L, LE, TLG, TEN, TT, H, V = np.array([W[R_L], W[R_LE], W[R_TLG], W[R_TEN], W[R_TT], W[R_H], W[R_V]])
        ok_alloc = allocation.ok
        converged = ok_alloc and resid <= self.tol_force * (1.0 + self.model.weight / 1000.0) * 10.0
        status = "solved" if converged else ("allocation " + allocation.status if not ok_alloc else "not converged")
        return IPKResult(np.array(pose, dtype=float), L, LE, TLG, TEN, TT, H, V,
                         np.array(self.iters), resid, status, converged, allocation=allocation,
                         method="consistent", outer_iterations=outer, span_residual_m=span_res,
                         extra={"state": state, "multipliers": tuple(map(float, self.lam)),
                                "hessian_diag": tuple(map(float, self.p)), "phase1_steps": self.phase1_steps})

    # -- the loop's fused step ----------------------------------------------------------------------
    def step_allocate(self, pose, warm: IPKResult | None = None) -> None:
        """The allocate stage of the loop's step at ``pose`` (m, {A}) from ``warm`` (the previous
        cycle's result): :meth:`allocate`'s work, left for :meth:`step_finish` to take. Compiled,
        warm and on the piqp allocator it is one kernel and piqp's update + solve; otherwise
        :meth:`allocate` itself (on :attr:`loop_qp`)."""
        self._step_warm = warm
        qp = self._step_qp()
        st = warm.extra.get("state") if warm is not None else None
        if qp is None or type(st) is not np.ndarray or st.shape != self._W.shape:
            self._fast = False
            self._step_sol = self.allocate(pose, warm, allocator=self.loop_qp)
            return
        par = self._par
        if hasattr(pose, "tolist"):
            pose = pose.tolist()
        par[P_PX], par[P_PY], par[P_PZ] = pose[0], pose[1], pose[2]
        # (w and 1/EA every step: whoever identifies the ropes may change them between cycles)
        par[P_W], par[P_IEA], par[P_TOLCAP] = self.w, self.inv_EA, qp.accept_capped_tol
        self.phase1_steps = 0
        code = self._k.loop_allocate(self._W, st, self.iters, par, self._Q)
        if code != -1:
            # a warm state too far away (the cold start) or a cable not finite: the general path
            self._fast = False
            self._step_sol = self.allocate(pose, warm, allocator=qp)
            return
        S = qp.solver
        S.update(None, self._qc, self._qA, self._qb, None, None, None, self._qlb, self._qub)
        self._step_code = _CODES.get(S.solve().value, NUMERICS)
        self._step_alloc = qp
        self._fast = True

    def step_finish(self, pose) -> IPKResult:
        """The IPK stage of the loop's step (after :meth:`step_allocate` at the same pose): the
        IPKResult, as :meth:`finish` of :meth:`allocate`'s solution gives it (in one of the two
        step buffers; see the module docstring)."""
        if not self._fast:
            return self.finish(pose, self._step_sol)
        self._fast = False
        qp = self._step_alloc
        y = qp.result_x
        it = qp.result_info.iter
        code0 = self._step_code
        b0, b1 = self._bufs
        buf = b1 if self._step_warm is b0.result else b0
        flag, code, eq, viol, obj, alpha, span_res, fx, fy, fz, ok_x = self._k.loop_finish(
            self._W, self.iters, y, code0, self._par, self._Q, buf.B, buf.iters)
        qp.last_code = code0
        qp.last_iterations = it
        sol = buf.sol
        if code != code0:  # a capped result accepted: its residuals pass
            qp.accepted_capped += 1
            detail, tol_eq = "iteration cap reached; residuals pass", max(1e-6, qp.accept_capped_tol)
        else:
            detail, tol_eq = "", 1e-6
        if flag:
            # not usable as it is (or an active bound to polish): the general path takes piqp's y
            if code != SOLVED and not detail:
                detail = f"piqp status {qp.result_info.status}"
            s = Solution(np.array(y), code, it, eq, viol, solver=qp.name, detail=detail, tol_eq=tol_eq)
            return self.finish(pose, self._after_qp(s, self._As, self._b, self._lbs, self._ubs, self._refs, None, qp))
        self.step_scale = alpha
        sol.code, sol.iterations, sol.eq_residual, sol.bound_violation, sol.objective = code, it, eq, viol, obj
        if sol.detail != detail:
            sol.detail, sol.tol_eq = detail, tol_eq
        bx, by, bz = self._target
        resid = math.hypot(fx - bx, fy - by, fz - bz)
        res = buf.result
        res.equilibrium_residual_N = resid
        res.span_residual_m = span_res
        converged = ok_x and resid <= self._tol_converged
        res.converged = converged
        res.status = "solved" if converged else ("allocation " + sol.status if not ok_x else "not converged")
        return res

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


class _StepBuffer:
    """One of the fused step's two result buffers: a workspace copy (the warm state), the result's
    iterations, pose, multipliers and allocation, and the IPKResult whose arrays are views of them."""

    def __init__(self, n: int) -> None:
        nr = kernels.NROWS
        self.B = B = np.zeros((nr + 3, n))  # (kernels.loop_finish's layout)
        self.state = st = B[:nr]
        self.iters = np.zeros(n, dtype=np.int64)
        self.x = B[nr]
        self.pose = B[nr + 1, :3]
        self.lam = B[nr + 2, :3]
        self.sol = Solution(self.x, SOLVED, 0, 0.0, 0.0, solver="qp")
        self.result = IPKResult(self.pose, st[R_L], st[R_LE], st[R_TLG], st[R_TEN], st[R_TT], st[R_H], st[R_V],
                                self.iters, 0.0, "solved", True, allocation=self.sol, method="consistent",
                                outer_iterations=1, span_residual_m=0.0,
                                extra={"state": st, "multipliers": self.lam, "hessian_diag": st[R_P],
                                       "phase1_steps": 0})


def _as_f64(v) -> np.ndarray:
    """v as a contiguous float64 array (no copy when it already is one)."""
    if type(v) is np.ndarray and v.dtype == np.float64 and v.flags.c_contiguous:
        return v
    return np.ascontiguousarray(v, dtype=np.float64)


def _as_f64_2d(v) -> np.ndarray:
    """A warm state (a copy of a workspace, NROWS x n) as a contiguous float64 array."""
    if type(v) is np.ndarray and v.dtype == np.float64 and v.ndim == 2 and v.flags.c_contiguous:
        return v
    return np.ascontiguousarray(v, dtype=np.float64)


def make_ipk(model: RobotModel, method: str = "consistent", allocator: str | None = None, max_iter: int | None = None):
    """An IPK solver by method name. allocator: "qp" | "lp" | "pi" (default: qp; lp for thesis)."""
    if method == "consistent":
        return ConsistentIPK(model, allocator or "qp", max_iter or 8)
    if method == "thesis":
        return ThesisIPK(model, allocator or "lp", max_iter or 30)
    if method == "straight":
        return StraightIPK(model, allocator or "qp")
    raise InputError(f"unknown IPK method {method!r} (expected one of {', '.join(METHODS)})")
