"""Forward kinematics (cable lengths -> pose): consistent, thesis, straight.

``make_fpk(model, method)`` returns a solver with ``solve(lengths, tensions=None, warm=None,
max_iter=None) -> FPKResult`` (any start, robust, for the CLI and offline use) and, for the loop,
``track(lengths, tensions, state, max_iter) -> FPKTrack``: warm-started from ``state`` (filled in
place, see :class:`FPKTrack`). Frame {A}, SI units; cables in the thesis' order.

Consistent, from lengths: 3 + 2n unknowns (p, H_i, V_i) and 3 + 2n equations (each cable's span
reaches its anchor from p: 2n; equilibrium at the end-effector: 3), well posed with sag. Newton
with the analytic Jacobian and backtracking; ``residual`` is the 2-norm of that system with the
spans in m and the forces divided by m g.
Consistent, from lengths plus measured TOWER tensions (what the load cells see): weighted least
squares (Gauss-Newton) over the same unknowns with n more residuals (T_tower,i - T_measured,i)/sigma_T;
spans weigh 1/sigma_L, equilibrium 1/sigma_F. ``residual`` is the weighted residual norm.
In the loop (``track``) the pose moves a few mm per cycle at most, so ONE Gauss-Newton step from the
previous cycle's solution is taken (its error is second order in the step): the fixed-size normal
equations J'J d = -J'r (11 x 11 for 4 cables) are built in preallocated arrays and solved by
Cholesky; the step is accepted when the residual is finite and has not grown and the pose step is
within ``track_step_m``. Otherwise the robust iteration (``solve``) continues from the warm state
under the cycle's iteration cap, so a call costs at most that cap.
Thesis: the pose whose thesis-method lengths are the given ones (tensions: the given ones or the
allocator's), damped Gauss-Newton (Levenberg-Marquardt) on p with a forward-difference Jacobian
and the 3 x 3 normal equations solved by cofactors: no LAPACK call, and a non-finite model length
(a pose where the thesis equations have no root) shortens the step or ends the solve as
"not converged" with the reason, never a NaN passed on. Straight: least squares on the chord lengths.
A warm start is a previous FPKResult or FPKTrack (its pose and end forces).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import lapack

from protocol.errors import InputError

from controller.mechanics import kernels
from controller.mechanics.catenary import inv_stiffness
from controller.mechanics.ipk import ConsistentIPK
from controller.mechanics.model import RobotModel
from controller.mechanics.results import FPKResult
from controller.mechanics.straight import StraightFPK
from controller.mechanics.thesis import ThesisIPK, thesis_cable

METHODS = ("consistent", "thesis", "straight")

_dposv = lapack.dposv
_hypot = math.hypot
_isfinite = math.isfinite


class FPKTrack:
    """The loop's FPK state and the status of its last call: allocated once, filled in place.

    z: [p (m, {A}), H_i (N), V_i (N)] (for the thesis and straight methods only p is used);
    pose_m / H_N / V_N are views of z. iterations: Gauss-Newton steps of the last call;
    residual: the solver's residual norm at the returned z (see the solver); converged: the
    returned z is usable; status: "solved" | "tracked" (one warm step accepted) | the reason of a
    failure; valid: z holds a solution to warm-start from (False: the next call starts cold).
    """

    __slots__ = ("z", "pose_m", "H_N", "V_N", "iterations", "residual", "converged", "status", "valid")

    def __init__(self, n: int) -> None:
        self.z = np.zeros(3 + 2 * n)
        self.pose_m = self.z[:3]
        self.H_N = self.z[3:3 + n]
        self.V_N = self.z[3 + n:]
        self.iterations = 0
        self.residual = math.nan
        self.converged = False
        self.status = "not started"
        self.valid = False

    def take(self, res: FPKResult) -> "FPKTrack":
        """Copy an FPKResult in (valid when it converged with finite values)."""
        n = self.H_N.shape[0]
        self.pose_m[:] = res.pose_m
        if res.H_N is not None and len(res.H_N) == n:
            self.H_N[:] = res.H_N
            self.V_N[:] = res.V_N
        else:
            self.H_N[:] = math.nan
            self.V_N[:] = math.nan
        self.iterations = int(res.iterations)
        self.residual = float(res.residual)
        self.converged = bool(res.converged) and bool(np.all(np.isfinite(self.pose_m)))
        self.status = res.status
        self.valid = self.converged
        return self


class ConsistentFPK:
    """Consistent catenary FPK (see the module docstring)."""

    method = "consistent"

    def __init__(self, model: RobotModel, max_iter: int = 30, tol: float = 1e-12,
                 sigma_L: float = 1e-4, sigma_F: float = 1e-2, sigma_T: float = 5.0,
                 track_step_m: float = 0.01, *, jit: bool | None = None):
        """jit: the execution of the residual's arithmetic (kernels.fpk_eval), as ConsistentIPK's."""
        self.model = model
        self.n = n = model.n
        self.max_iter = max_iter
        self.tol = tol
        # Stop when the scaled system residual is below this (spans 1e-8 m, forces 1e-8 m g): the
        # rounding floor of the 11 x 11 system near the workspace's edges is a few 1e-9.
        self.tol_stop = 1e-8
        self.sigma_L, self.sigma_F, self.sigma_T = sigma_L, sigma_F, sigma_T
        # The largest pose step (m, per axis) that one warm Gauss-Newton step may take and still
        # count as tracking: 5x the 2 mm a cycle moves at most, so its second-order error stays
        # far below the estimator's noise; larger steps go on to the full iteration.
        self.track_step_m = track_step_m
        # The rope's weight per metre (N/m) and compliance (1/N): the model's unless set_rope changes them.
        self.w = float(model.w)
        self.inv_EA = inv_stiffness(model.EA)
        self._straight = StraightFPK(model)
        self._ipk = ConsistentIPK(model, "exact" if n == 4 else "qp")
        self._nu = nu = 3 + 2 * n
        self._target = model.wrench_target  # a property that builds a tuple: read it once
        self.anchors = [tuple(float(v) for v in a) for a in model.anchors]
        # Row weights (spans, equilibrium, tensions), precomputed for both problems.
        self._wts_T = (1.0 / sigma_L, 1.0 / sigma_F, 1.0 / sigma_T)
        self._wts_L = (1.0, 1.0 / model.weight, 0.0)
        self._floor_T = self.tol_stop / sigma_L
        # Workspaces: the weighted residual and Jacobian as Python lists (filled by _eval with
        # floats; the sparsity pattern is fixed, so entries never written stay 0) and as numpy
        # arrays for the linear algebra, for both row counts (lengths only: 3 + 2n; with tensions: 3 + 3n).
        self._rows = {False: 3 + 2 * n, True: 3 + 3 * n}
        self._rl = {k: [0.0] * r for k, r in self._rows.items()}
        self._Jl = {k: [0.0] * (r * nu) for k, r in self._rows.items()}
        self._rw = {k: np.zeros(r) for k, r in self._rows.items()}
        self._Jw = {k: np.zeros((r, nu)) for k, r in self._rows.items()}
        self._Jflat = {k: self._Jw[k].reshape(-1) for k in self._rows}
        self._N = np.zeros((nu, nu))
        self._g = np.zeros(nu)
        self._zl = [0.0] * nu
        # The residual's arithmetic (kernels.fpk_eval): compiled unless the JIT is off (as ConsistentIPK).
        kern = kernels.compiled() if jit is None or jit else None
        if jit and kern is None:
            raise RuntimeError(f"ConsistentFPK(jit=True): numba kernels unavailable ({kernels.jit_off_reason()})")
        self.jit = kern is not None
        self._k = kern if kern is not None else kernels.PYTHON
        cols = [[a[c] for a in self.anchors] for c in range(3)]
        if self.jit:
            self._AX, self._AY, self._AZ = (np.array(c) for c in cols)
            self._zc, self._Lc, self._Tc = np.zeros(nu), np.zeros(n), np.zeros(n)
            self._zt, self._Nflat = np.zeros(nu), np.zeros(nu * nu)
        else:
            self._AX, self._AY, self._AZ = cols

    def set_wrench(self, bx: float, by: float, bz: float) -> None:
        """The force b (N, frame {A}) the cables exert on the end-effector in its equilibrium rows,
        sum_i f_i = b, from now on (default the model's -F - m g_vec). The loop sets
        b = m (g e_z + a) - F with its estimated mass and the acceleration: with inertia the
        cables do not balance the weight alone. Allocation-free."""
        self._target = (float(bx), float(by), float(bz))
        self._ipk.set_wrench(bx, by, bz)

    def set_rope(self, w: float, inv_EA: float) -> None:
        """The rope's weight per metre w (N/m) and compliance inv_EA = 1/EA (1/N) from now on, in
        place of the model's (the loop's online rope identification); also its cold-start IPK's.
        Allocation-free."""
        self.w = float(w)
        self.inv_EA = float(inv_EA)
        self._ipk.set_rope(w, inv_EA)

    # -- residual and Jacobian ----------------------------------------------------------------
    def _eval(self, z, L, Tm, jac: bool = True) -> float:
        """Weighted residual (rows: 2n spans, 3 equilibrium[, n tower tensions]) at z into the
        numpy workspace, and with ``jac`` its Jacobian; returns the weighted residual's 2-norm.
        z, L, Tm: sequences of floats (Tm None: lengths only). The arithmetic is
        controller.mechanics.kernels.fpk_eval: compiled, on preallocated arrays (z, L, Tm copied in,
        the residual and Jacobian written in place), or as plain Python on lists (then copied out)."""
        withT = Tm is not None
        wl, wf, wt = self._wts_T if withT else self._wts_L
        bx, by, bz = self._target
        if self.jit:
            zc, Lc = self._zc, self._Lc
            zc[:] = z
            Lc[:] = L
            if withT:
                Tc = self._Tc
                Tc[:] = Tm
            else:
                Tc = Lc
            return self._k.fpk_eval(zc, Lc, Tc, withT, jac, self._AX, self._AY, self._AZ, self.w,
                                    self.inv_EA, wl, wf, wt, bx, by, bz, self._rw[withT], self._Jflat[withT])
        rl, Jl = self._rl[withT], self._Jl[withT]
        norm = self._k.fpk_eval(z, L, Tm if withT else L, withT, jac, self._AX, self._AY, self._AZ, self.w,
                                self.inv_EA, wl, wf, wt, bx, by, bz, rl, Jl)
        if jac:
            self._Jflat[withT][:] = Jl
        self._rw[withT][:] = rl
        return norm

    # -- start ----------------------------------------------------------------------------------
    def _start(self, L, warm):
        n = self.n
        if warm is not None and warm.H_N is not None and len(warm.H_N) == n and np.all(np.isfinite(warm.H_N)) \
                and np.all(np.isfinite(warm.pose_m)):
            return np.concatenate([warm.pose_m, warm.H_N, warm.V_N]).astype(float)
        p0, *_ = self._straight.solve(L)
        p0 = np.asarray(p0, dtype=float)
        if self.model.workspace is not None and np.all(np.isfinite(p0)):
            # Sagging cables are longer than their chords, so the chord fit lands low and, at the
            # pond's x ends, outside the box where no consistent solution starts well: clip it in.
            for k, (lo, hi) in enumerate(self.model.workspace):
                p0[k] = min(max(p0[k], lo), hi)
        if not np.all(np.isfinite(p0)) or self.model.pose_problem(p0) is not None:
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

    def _check(self, lengths, tensions):
        n = self.n
        L = lengths.tolist() if isinstance(lengths, np.ndarray) else [float(v) for v in lengths]
        if len(L) != n:
            raise InputError(f"expected {n} cable lengths, got {len(L)}")
        Tm = None
        if tensions is not None:
            Tm = tensions.tolist() if isinstance(tensions, np.ndarray) else [float(v) for v in tensions]
            if len(Tm) != n:
                raise InputError(f"expected {n} tensions, got {len(Tm)}")
        return L, Tm

    # -- the robust solve -------------------------------------------------------------------------
    def solve(self, lengths, tensions=None, warm=None, max_iter: int | None = None) -> FPKResult:
        n = self.n
        L, Tm = self._check(lengths, tensions)
        max_iter = self.max_iter if max_iter is None else int(max_iter)
        z, it, norm, converged, status = self._iterate(self._start(L, warm), L, Tm, max_iter)
        return FPKResult(z[:3].copy(), z[3:3 + n].copy(), z[3 + n:].copy(), it, norm, status, converged,
                         method="consistent", lengths_m=np.array(L))

    def _iterate(self, z, L, Tm, max_iter: int):
        """Newton (lengths only) / Gauss-Newton (with tensions) with backtracking from z (numpy).
        Returns (z, iterations, residual, converged, status). LAPACK never sees a non-finite value."""
        n = self.n
        withT = Tm is not None
        norm = self._eval(z.tolist(), L, Tm)
        if not _isfinite(norm):
            return z, 0, norm, False, "non-finite residual at the start"
        it = 0
        converged = False
        failed = ""
        for it in range(1, max_iter + 1):
            J, rw = self._Jw[withT], self._rw[withT]
            if not np.isfinite(J).all():  # a finite residual can still have an overflowed slope
                failed = "non-finite Jacobian"
                break
            if not withT:
                try:
                    step = np.linalg.solve(J, -rw)
                except np.linalg.LinAlgError:
                    step = np.linalg.lstsq(J, -rw, rcond=None)[0]
            else:
                step = np.linalg.lstsq(J, -rw, rcond=None)[0]
            if not np.all(np.isfinite(step)):
                failed = "non-finite step"
                break
            # Backtracking: keep H > 0 and do not let the (weighted) residual grow.
            t = 1.0
            zn, nn = z, math.nan
            while t >= 1e-4:
                zt = z + t * step
                if np.all(zt[3:3 + n] > 0.0):
                    nt = self._eval(zt.tolist(), L, Tm)
                    if _isfinite(nt) and (nt <= norm * (1.0 - 1e-4 * t) or t < 1e-3
                                          or (withT and nt <= norm * (1 + 1e-12))):
                        zn, nn = zt, nt
                        break
                t *= 0.5
            if zn is z:
                failed = "no step keeps H > 0 with a finite residual"
                self._eval(z.tolist(), L, Tm)  # the workspace back at z
                break
            small = float(np.max(np.abs(zn[:3] - z[:3]))) < 1e-10 and \
                float(np.max(np.abs(zn[3:] - z[3:]))) < 1e-7 * (1.0 + float(np.max(np.abs(z[3:]))))
            z, norm = zn, nn
            if (not withT and norm < self.tol_stop) or small:
                converged = True
                break
        if not withT:
            converged = converged and norm < self.tol_stop
        if converged:
            status = "solved"
        elif failed:
            status = f"not converged: {failed} (iteration {it}, residual {norm:.3g})"
        else:
            status = f"not converged after {it} iterations (residual {norm:.3g})"
        return z, it, norm, converged, status

    # -- the loop's warm step -------------------------------------------------------------------
    def new_track(self) -> FPKTrack:
        return FPKTrack(self.n)

    def track(self, lengths, tensions, state: FPKTrack, max_iter: int | None = None) -> FPKTrack:
        """One warm Gauss-Newton step from ``state`` (see the module docstring); fills ``state``.

        A cold state (``valid`` False) or a step that is not accepted continues with the robust
        iteration under ``max_iter`` (counted together with the first step).

        With tensions the two executions take different routes to the same step: compiled, one call
        of kernels.fpk_track_step (its own Cholesky); in Python, numpy's J'J and LAPACK's dposv (whose
        kernels OpenBLAS picks for the CPU). They agree within 1e-12 relative in z, not in the last
        bit, so a decision taken at a threshold (a step accepted or not, convergence at the cap on an
        inconsistent load cell) may go either way between them; tests/test_kernels.py states it."""
        max_iter = self.max_iter if max_iter is None else int(max_iter)
        L, Tm = self._check(lengths, tensions)
        if not state.valid:
            return state.take(self.solve(L, Tm, None, max_iter))
        n, nu = self.n, self._nu
        withT = Tm is not None
        zs = state.z
        if withT and self.jit:
            # Compiled: the whole warm step in one call (kernels.fpk_track_step; its Cholesky in place of LAPACK's).
            Lc, Tc, zt = self._Lc, self._Tc, self._zt
            Lc[:] = L
            Tc[:] = Tm
            wl, wf, wt = self._wts_T
            bx, by, bz = self._target
            code, norm0, norm1 = self._k.fpk_track_step(
                zs, zt, Lc, Tc, self._AX, self._AY, self._AZ, self.w, self.inv_EA, wl, wf, wt, bx, by, bz,
                self._rw[True], self._Jflat[True], self._Nflat, self._g, self.track_step_m)
            if code == 0 and _isfinite(norm1) and (norm1 <= norm0 * (1.0 + 1e-9) or norm1 <= self._floor_T):
                zs[:] = zt
                state.iterations = 1
                state.residual = norm1
                state.converged = True
                state.status = "tracked"
                return state
            return self._track_robust(zs, L, Tm, max_iter, state)
        zl = self._zl
        zl[:] = zs.tolist()
        norm0 = self._eval(zl, L, Tm)
        step = None
        if _isfinite(norm0):
            J, rw = self._Jw[withT], self._rw[withT]
            if withT:
                N, g = self._N, self._g
                np.dot(J.T, J, out=N)
                np.dot(J.T, rw, out=g)
                # N is symmetric: its transpose is the Fortran-ordered view LAPACK takes without a copy.
                _, d, info = _dposv(N.T, g, lower=0, overwrite_a=1, overwrite_b=1)
                if info == 0:
                    step = d.tolist()
                    if not _isfinite(math.fsum(step)):
                        step = None
            else:
                try:
                    step = np.linalg.solve(J, rw).tolist() if np.isfinite(J).all() else None
                except np.linalg.LinAlgError:
                    step = None
                if step is not None and not _isfinite(math.fsum(step)):
                    step = None
        if step is not None:
            # d solves J'J d = J'r (the sign folded in here): the Gauss-Newton step is -d.
            big = self.track_step_m
            ok = abs(step[0]) <= big and abs(step[1]) <= big and abs(step[2]) <= big
            for j in range(nu):
                zl[j] -= step[j]
            for i in range(n):
                if not zl[3 + i] > 0.0:
                    ok = False
            if ok:
                norm1 = self._eval(zl, L, Tm, jac=False)
                # With tensions: the residual must not grow, up to the rounding floor of the weighted
                # system (spans 1e-8 m weigh 1e-8/sigma_L), reached when the pose does not move.
                accept = _isfinite(norm1) and (
                    (norm1 < self.tol_stop) if not withT else (norm1 <= norm0 * (1.0 + 1e-9) or norm1 <= self._floor_T))
                if accept:
                    zs[:] = zl
                    state.iterations = 1
                    state.residual = norm1
                    state.converged = True
                    state.status = "tracked"
                    return state
        return self._track_robust(zs, L, Tm, max_iter, state)

    def _track_robust(self, zs, L, Tm, max_iter: int, state: FPKTrack) -> FPKTrack:
        # Not accepted: the robust iteration from the warm state, the first step counted.
        z, it, norm, conv, status = self._iterate(zs.copy(), L, Tm, max(max_iter - 1, 1))
        if conv:
            zs[:] = z
        state.iterations = it + 1
        state.residual = norm
        state.converged = conv
        state.status = status
        state.valid = conv
        return state


class ThesisFPK:
    """The pose for which the thesis method commands these lengths (damped Gauss-Newton on p).

    ``allocator`` must be the one of the thesis IPK that commands the lengths (the loop's), else
    the FPK inverts a different model. Each model evaluation is a thesis IPK (allocation + one
    thesis catenary per cable), warm-started from the previous evaluation.
    """

    method = "thesis"

    def __init__(self, model: RobotModel, allocator: str = "lp", max_iter: int = 30, fd_step_m: float = 1e-6,
                 tol_step_m: float = 1e-9, track_step_m: float = 0.01):
        self.model = model
        self.n = model.n
        self._ipk = ThesisIPK(model, allocator)
        self._straight = StraightFPK(model)
        self.max_iter = max_iter
        self.fd_step = fd_step_m
        self.tol_step = tol_step_m
        self.track_step_m = track_step_m  # as ConsistentFPK.track_step_m
        self._warm_ipk = None
        self._model_ok = False
        self.evaluations = 0

    def _residual(self, p, tensions, L, out) -> bool:
        """out := model lengths at p minus L; False if the model has no finite length there."""
        self.evaluations += 1
        n = self.n
        if tensions is None:
            res = self._ipk.solve(p, self._warm_ipk)
            lm = res.lengths_m
            self._model_ok = bool(res.converged)  # allocation feasible, catenaries solved
            if res.converged and np.all(np.isfinite(lm)):
                self._warm_ipk = res
            for i in range(n):
                out[i] = float(lm[i]) - L[i]
        else:
            w = self.model.w
            ok = True
            for i, (ax, ay, az) in enumerate(self.model.anchors):
                s = math.hypot(ax - p[0], ay - p[1])
                _, _, Li, _, fn = thesis_cable(float(tensions[i]), s, p[2] - az, w)
                out[i] = Li - L[i]
                ok = ok and fn < 1e-6 * (1.0 + abs(Li))
            self._model_ok = ok
        return all(_isfinite(v) for v in out)

    def solve(self, lengths, tensions=None, warm=None, max_iter: int | None = None,
              one_step: bool = False) -> FPKResult:
        """Damped Gauss-Newton from ``warm`` (or the straight-line fit). ``one_step`` (the loop's
        tracking, from the last cycle's pose): stop after the first accepted step when it is within
        ``track_step_m`` (status "tracked"); the iteration continues otherwise."""
        n = self.n
        L = [float(v) for v in lengths]
        if len(L) != n:
            raise InputError(f"expected {n} cable lengths, got {len(L)}")
        La = np.array(L)
        if not all(_isfinite(v) for v in L):
            return FPKResult(np.full(3, math.nan), None, None, 0, math.nan, "not converged: non-finite lengths",
                             False, method="thesis", lengths_m=La)
        if warm is not None and np.all(np.isfinite(warm.pose_m)):
            p = [float(v) for v in warm.pose_m]
        else:
            p = [float(v) for v in self._straight.solve(La)[0]]
            self._warm_ipk = None
        r, rt, rk = [0.0] * n, [0.0] * n, [0.0] * n
        if not self._residual(p, tensions, L, r):
            return FPKResult(np.array(p), None, None, 0, math.nan,
                             "not converged: the thesis equations have no solution at the start pose",
                             False, method="thesis", lengths_m=La)
        norm = math.sqrt(sum(v * v for v in r))
        p_ok = self._model_ok
        it, converged, why, mu = 0, False, "", 0.0
        h = self.fd_step
        for it in range(1, (max_iter or self.max_iter) + 1):
            # Forward-difference Jacobian (n x 3); a column without a finite model is unusable.
            cols = []
            for k in range(3):
                pk = list(p)
                pk[k] += h
                if not self._residual(pk, tensions, L, rk):
                    pk[k] -= 2.0 * h
                    if not self._residual(pk, tensions, L, rk):
                        break
                    cols.append([(r[i] - rk[i]) / h for i in range(n)])
                else:
                    cols.append([(rk[i] - r[i]) / h for i in range(n)])
            if len(cols) < 3:
                why = "no finite model lengths around the pose"
                break
            a00 = sum(c * c for c in cols[0]); a01 = sum(a * b for a, b in zip(cols[0], cols[1]))
            a02 = sum(a * b for a, b in zip(cols[0], cols[2])); a11 = sum(c * c for c in cols[1])
            a12 = sum(a * b for a, b in zip(cols[1], cols[2])); a22 = sum(c * c for c in cols[2])
            g0 = -sum(a * b for a, b in zip(cols[0], r)); g1 = -sum(a * b for a, b in zip(cols[1], r))
            g2 = -sum(a * b for a, b in zip(cols[2], r))
            # Levenberg-Marquardt: grow the damping until the step gives a finite, smaller residual.
            accepted = False
            first = math.inf  # the undamped(-most) step's length
            for _ in range(12):  # mu up to ~1e5: the step shrinks toward a short gradient step
                d = _solve_sym3(a00 * (1.0 + mu), a01, a02, a11 * (1.0 + mu), a12, a22 * (1.0 + mu), g0, g1, g2)
                if d is None:
                    mu = max(10.0 * mu, 1e-6)
                    continue
                pt = [p[0] + d[0], p[1] + d[1], p[2] + d[2]]
                if first == math.inf:
                    first = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
                if self._residual(pt, tensions, L, rt):
                    nt = math.sqrt(sum(v * v for v in rt))
                    # (up to the rounding of the model lengths, ~1e-10 m: an IPK solve each)
                    if nt <= norm * (1.0 + 1e-9) + 1e-10:
                        accepted = True
                        pt_ok = self._model_ok
                        break
                mu = max(10.0 * mu, 1e-6)
            if not accepted:
                why = "no damped step reduces the residual"
                if norm < 1e-9 * (1.0 + max(L)) or first < 1e3 * self.tol_step:
                    converged = True  # stationary: at the model's rounding floor, or only a ~um step left
                break
            mu *= 0.1 if mu > 1e-9 else 0.0
            p, r, rt = pt, rt, r
            norm, p_ok = nt, pt_ok
            dn = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            if dn < self.tol_step:
                converged = True
                break
            if one_step and it == 1 and dn <= self.track_step_m:
                converged, why = True, "tracked"
                break
        if converged and not p_ok:
            converged, why = False, "the thesis IPK has no feasible allocation or catenary at the pose found"
        if converged:
            status = "tracked" if why == "tracked" else "solved"
        elif why:
            status = f"not converged: {why} (iteration {it}, residual {norm:.3g} m)"
        else:
            status = f"not converged after {it} iterations (residual {norm:.3g} m)"
        return FPKResult(np.array(p), None, None, it, norm, status, converged, method="thesis", lengths_m=La)

    def new_track(self) -> FPKTrack:
        return FPKTrack(self.n)

    def track(self, lengths, tensions, state: FPKTrack, max_iter: int | None = None) -> FPKTrack:
        """One damped Gauss-Newton step from the last cycle's pose (the full iteration under
        ``max_iter`` when the state is cold or the step is not accepted); fills ``state``."""
        return state.take(self.solve(lengths, tensions, state if state.valid else None, max_iter,
                                     one_step=state.valid))


class StraightFPKSolver:
    """Straight-line FPK: least squares on the chord lengths."""

    method = "straight"

    def __init__(self, model: RobotModel, max_iter: int = 50):
        self.n = model.n
        self._s = StraightFPK(model, max_iter=max_iter)

    def solve(self, lengths, tensions=None, warm=None, max_iter: int | None = None) -> FPKResult:
        L = np.asarray(lengths, dtype=float)
        if not np.all(np.isfinite(L)):  # LAPACK (lstsq) must never see a NaN
            return FPKResult(np.full(3, math.nan), None, None, 0, math.nan, "not converged: non-finite lengths",
                             False, method="straight", lengths_m=L)
        w = None if warm is None or not np.all(np.isfinite(warm.pose_m)) else warm.pose_m
        p, it, res, conv = self._s.solve(L, w)
        return FPKResult(np.asarray(p), None, None, it, res, "solved" if conv else "not converged", conv,
                         method="straight", lengths_m=L)

    def new_track(self) -> FPKTrack:
        return FPKTrack(self.n)

    def track(self, lengths, tensions, state: FPKTrack, max_iter: int | None = None) -> FPKTrack:
        """Warm-started solve; fills ``state``."""
        return state.take(self.solve(lengths, None, state if state.valid else None, max_iter))


def _solve_sym3(a00, a01, a02, a11, a12, a22, b0, b1, b2):
    """Solve the symmetric 3 x 3 system by cofactors; None if it is (nearly) singular or not finite."""
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    scale = (abs(a00) + abs(a11) + abs(a22)) ** 3
    if not abs(det) > 1e-14 * scale:  # also False for NaN
        return None
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    x = ((c00 * b0 + c01 * b1 + c02 * b2) / det,
         (c01 * b0 + c11 * b1 + c12 * b2) / det,
         (c02 * b0 + c12 * b1 + c22 * b2) / det)
    return x if all(_isfinite(v) for v in x) else None


def make_fpk(model: RobotModel, method: str = "consistent", **kwargs):
    """An FPK solver by method name ("consistent", "thesis", "straight")."""
    if method == "consistent":
        return ConsistentFPK(model, **kwargs)
    if method == "thesis":
        return ThesisFPK(model, **kwargs)
    if method == "straight":
        return StraightFPKSolver(model, **kwargs)
    raise InputError(f"unknown FPK method {method!r} (expected one of {', '.join(METHODS)})")
