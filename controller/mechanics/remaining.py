"""The static workspace on the remaining cables after one cable breaks: can they hold the platform at p?

After a cable breaks (issue 25) the platform hangs on the n - 1 others. Where it can be *held* (brought
to rest and kept there by the winches) is the static workspace of the remaining cables: the poses p
(m, frame {A}: origin at the centre of the pond surface, z up) where an equilibrium of the point mass
on those elastic catenaries exists with every remaining cable's largest tension inside the band

    [tension.min_N (1 + margin), tension.max_N (1 - margin)]

(``margin`` 0.1 by default: 10 % inside each bound, for what a static answer does not see: the error of
the estimated pose and mass, the tensions' swing while the platform moves, the load cells' noise), and
with no cable sagging below the pond surface z = 0 (``surface_z_m``; see :meth:`RemainingWorkspace._lowest_z`).
This is a property of a pose alone, not of the motion that gets the platform there: where a break can
be *caught* within the drives' limits is a dynamic question (issue 25's break-safe map), of which this
is the static half.

The cables are the consistent model's (mechanics.md, "Consistent catenary model"): cable i's force on the
platform is f_i = H_i u_i + V_i e_z, each cable an elastic catenary through its tower top, and the
platform in equilibrium: sum_i f_i = b = -F - m g_vec.

- **Three remaining cables** (the 4-cable thesis robot after a break): 3 equations, 3 unknowns H_i, and
  no redundancy. The horizontal equations sum_i H_i u_i = (b_x, b_y) fix H up to one scale:
  H = H_p + lambda c, with c the null vector of the 2 x 3 matrix [u_1 u_2 u_3] (c_i = the cross products
  of the other two u's: all of one sign exactly when p lies strictly inside the three towers' triangle,
  seen from above). The vertical one is then one equation in lambda, g(lambda) = sum_i V_i(H_i) - b_z = 0,
  with V_i(H) the vertical force of the catenary through cable i's fixed (s_i, h_i) at horizontal tension
  H (``solve_given_H``); it rises with H (a tauter cable lifts more), so the root is unique, and it is
  found by Newton's method on a bracket (bisection when a step leaves it). The equilibrium tensions are
  then those of the only equilibrium there is: the pose is holdable iff they lie in the band.
- **Four or more remaining cables** (the 8-cable robot, or no break at all): redundant; the consistent
  IPK (:class:`~controller.mechanics.ipk.ConsistentIPK`, its QP allocation) on the remaining cables with the
  band as its tension bounds: holdable iff it converges to an allocation inside them. Where it reports no
  allocation, SciPy's SLSQP on the same catenaries (the least sum of squared tensions at the platform,
  analytic gradients) gives a second opinion: the IPK's SQP can miss a solution where many cables sit on
  the band's floor (the 8-cable robot at the sweep's corners).

Every answer is a :class:`HoldResult` with its status, iterations and residuals. Plain Python on
floats, about a millisecond a pose (a map of the pond is a few thousand of them); the planning side of
the controller (studies, the recovery target), not the cycle path. The static equilibrium's stability
is not checked here: a point mass hanging below its towers on cables in tension is at a minimum of its
potential energy with the lengths held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protocol.errors import InputError

from controller.mechanics.catenary import inv_stiffness, solve_given_H, tension_largest, tension_tower
from controller.mechanics.model import RobotModel

DEFAULT_MARGIN = 0.1  # fraction of each tension bound kept free (see the module docstring)

HOLDABLE = "holdable"
OUTSIDE = "outside the remaining towers"
SLACK = "a tension below the band"
OVERLOAD = "a tension above the band"
IN_POND = "a cable hangs into the pond"
NO_ALLOCATION = "no tensions within the band"
NOT_CONVERGED = "not converged"
TOO_FEW = "fewer than 3 cables remain"


@dataclass
class HoldResult:
    """Whether the remaining cables can hold the platform at ``pose_m`` (m, {A}), and with what.

    Arrays are per cable of the robot in its order (the broken cable's entries NaN):
    ``tensions_N`` the largest tension along each cable, ``tensions_tower_N`` at the tower (what its
    load cell reads), ``H_N`` horizontal tension, ``V_N`` vertical force on the platform (positive
    lifts it), N; ``lengths_m`` the unstretched lengths that hold it there, m.
    ``band_N`` (lower, upper) the band the tensions must lie in; ``band_distance_N`` the least distance of
    any remaining cable's tension inside the band (negative: the amount by which the worst one leaves it).
    ``iterations`` of the solve (Newton steps in lambda, or the IPK's outer iterations);
    ``equilibrium_residual_N`` |sum_i f_i - b|; ``span_residual_m`` the catenaries' largest residual.
    ``converged`` False when the equilibrium itself was not found (then ``holdable`` is False too).
    """

    pose_m: np.ndarray
    broken_cable: int | None
    holdable: bool
    status: str
    tensions_N: np.ndarray
    tensions_tower_N: np.ndarray
    H_N: np.ndarray
    V_N: np.ndarray
    lengths_m: np.ndarray
    band_N: tuple[float, float]
    band_distance_N: float
    iterations: int
    equilibrium_residual_N: float
    span_residual_m: float
    converged: bool
    method: str
    detail: str = ""
    extra: dict = field(default_factory=dict)


class RemainingWorkspace:
    """The static workspace of ``model``'s robot with cable ``broken_cable`` (1-based, as the scenarios'
    ``node`` and the messages number them; None: no cable broken) gone.

    ``margin``: fraction of each tension bound kept free (the band is [Tmin (1 + margin), Tmax (1 - margin)],
    N). ``mass_kg``: the platform's mass with its payload (default: the model's effector mass).
    Built once per (robot, broken cable, mass); :meth:`hold` answers for one pose.
    """

    def __init__(self, model: RobotModel, broken_cable: int | None, margin: float = DEFAULT_MARGIN,
                 mass_kg: float | None = None, surface_z_m: float = 0.0, tol_force_N: float | None = None,
                 max_iter: int = 60):
        if broken_cable is not None and not 1 <= int(broken_cable) <= model.n:
            raise InputError(f"broken cable {broken_cable}: the robot has cables 1..{model.n}")
        if not 0.0 <= margin < 1.0:
            raise InputError(f"tension margin {margin}: must be in [0, 1)")
        if mass_kg is not None and not mass_kg > 0.0:
            raise InputError(f"platform mass {mass_kg} kg: must be positive")
        self.model = model
        self.broken_cable = None if broken_cable is None else int(broken_cable)
        self.margin = float(margin)
        # m: no cable may sag below this (the pond surface): a catenary that dips into the water is not the
        # model's (drag, buoyancy, the rope on the pond bottom) and is not a way to hold the platform. Near
        # an edge of the remaining triangle the cable across from it would otherwise "hold" with hundreds
        # of metres of rope hanging in the pond and the tension of that rope's weight at the tower.
        self.surface_z = float(surface_z_m)
        self.mass = float(model.mass if mass_kg is None else mass_kg)
        self.remaining = tuple(i for i in range(model.n) if self.broken_cable is None or i != self.broken_cable - 1)
        lower = model.Tmin * (1.0 + margin)
        upper = model.Tmax * (1.0 - margin) if math.isfinite(model.Tmax) else math.inf
        self.band = (float(lower), float(upper))
        anchors = np.array(model.anchors[list(self.remaining)], dtype=float)
        anchors.setflags(write=False)
        # The robot on its remaining cables, its tension bounds the band: pose_problem (the towers' hull,
        # below the towers, above the ground) and, for 4 or more cables, the IPK work on it.
        self.sub = model.replace(anchors=anchors, mass=self.mass, Tmin=lower, Tmax=upper)
        self.w = model.w
        self.inv_EA = inv_stiffness(model.EA)
        self.target = self.sub.wrench_target
        self.max_iter = int(max_iter)
        # N: Newton converges quadratically, so stopping at 1e-8 of the weight costs one step at most
        self.tol_force = float(tol_force_N) if tol_force_N is not None else 1e-8 * self.mass * model.g
        self._ipk = None
        if len(self.remaining) >= 4:
            from controller.mechanics.ipk import ConsistentIPK

            self._ipk = ConsistentIPK(self.sub, "qp", max_iter=12)

    @property
    def method(self) -> str:
        k = len(self.remaining)
        return "unique equilibrium (3 cables)" if k == 3 else ("consistent IPK" if k > 3 else "none")

    # -- results ---------------------------------------------------------------------------------------
    def _empty(self, pose, status: str, detail: str, iterations: int = 0, converged: bool = False) -> HoldResult:
        nan = np.full(self.model.n, math.nan)
        return HoldResult(np.array(pose, dtype=float), self.broken_cable, False, status, nan, nan.copy(), nan.copy(),
                          nan.copy(), nan.copy(), self.band, -math.inf, iterations, math.inf, math.inf, converged,
                          self.method, detail)

    def _classify(self, pose, H, V, L, iterations: int, eq_res: float, span_res: float) -> HoldResult:
        """The result of a found equilibrium (per remaining cable H, V, L): its tensions against the band."""
        n = self.model.n
        out = {k: np.full(n, math.nan) for k in ("T", "Tt", "H", "V", "L")}
        lo, hi = self.band
        worst, worst_cable, worst_T = math.inf, -1, math.nan
        low_z, low_cable = math.inf, -1
        for j, i in enumerate(self.remaining):
            z = self._lowest_z(pose[2], H[j], V[j])
            if z < low_z:
                low_z, low_cable = z, i + 1
            t = tension_largest(H[j], V[j], L[j], self.w)
            out["T"][i], out["Tt"][i] = t, tension_tower(H[j], V[j], L[j], self.w)
            out["H"][i], out["V"][i], out["L"][i] = H[j], V[j], L[j]
            d = min(t - lo, hi - t)
            if d < worst:
                worst, worst_cable, worst_T = d, i + 1, t
        if low_z < self.surface_z:
            status, detail = IN_POND, f"cable {low_cable} sags to z = {low_z:.2f} m"
        elif worst >= 0.0:
            status, detail = HOLDABLE, ""
        elif worst_T < lo:
            status, detail = SLACK, f"cable {worst_cable}: {worst_T:.0f} N below {lo:.0f} N"
        else:
            status, detail = OVERLOAD, f"cable {worst_cable}: {worst_T:.0f} N above {hi:.0f} N"
        return HoldResult(np.array(pose, dtype=float), self.broken_cable, status == HOLDABLE, status, out["T"],
                          out["Tt"], out["H"], out["V"], out["L"], self.band, float(worst), iterations, eq_res,
                          span_res, True, self.method, detail, {"lowest_cable_z_m": low_z})

    def _lowest_z(self, pz: float, H: float, V: float) -> float:
        """The lowest point of a cable leaving the platform (at height ``pz``, m) with end forces (H, V), N.

        V >= 0: the cable rises from the platform, which is its lowest point. V < 0: it first goes down, to
        its vertex at unstretched arc length sigma* = -V/w, whose depth below the platform is the catenary's
        h(sigma*) = (H - sqrt(H^2 + V^2))/w - V^2/(2 w EA) (mechanics.md's h with V + w sigma* = 0)."""
        if V >= 0.0:
            return pz
        return pz + (H - math.sqrt(H * H + V * V)) / self.w - 0.5 * V * V / self.w * self.inv_EA

    # -- the answer ------------------------------------------------------------------------------------
    def hold(self, pose) -> HoldResult:
        """Can the remaining cables hold the platform at ``pose`` (m, {A}) with every tension in the band?"""
        p = [float(v) for v in pose]
        k = len(self.remaining)
        if k < 3:
            return self._empty(p, TOO_FEW, f"{k} cables cannot hold a point mass in 3 directions")
        why = self.sub.pose_problem(p)
        if why is not None:
            return self._empty(p, OUTSIDE, why)
        if k == 3:
            return self._hold3(p)
        return self._hold_ipk(p)

    def _hold_ipk(self, p) -> HoldResult:
        res = self._ipk.solve(p)
        if not res.converged:
            # The IPK's SQP can call a pose infeasible where many lower bounds are active (the 8-cable robot
            # at the sweep's corners): a second opinion from SciPy's SLSQP on the same catenaries.
            second = self._hold_slsqp(p, res.H_N)
            if second is not None:
                second.detail = (f"{second.detail}; " if second.detail else "") + f"SLSQP after the IPK's {res.status!r}"
                return second
            alloc = res.allocation
            infeasible = alloc is not None and not alloc.ok
            return self._empty(p, NO_ALLOCATION if infeasible else NOT_CONVERGED, res.status,
                               res.outer_iterations)
        # (the QP meets its bounds to ~1e-6 relative: its tensions are classified against the band as they are)
        r = self._classify(p, res.H_N.tolist(), res.V_N.tolist(), res.lengths_m.tolist(), res.outer_iterations,
                           float(res.equilibrium_residual_N), float(res.span_residual_m))
        tol = 1e-6 * (1.0 + self.band[0])
        if not r.holdable and r.band_distance_N >= -tol:
            r.holdable, r.status, r.detail = True, HOLDABLE, f"on the band's edge within {tol:.2g} N (QP tolerance)"
        return r

    def _hold_slsqp(self, p, H_guess) -> HoldResult | None:
        """min sum_i T_e,i^2 over the remaining cables' H_i (SciPy SLSQP, analytic gradients) subject to the
        equilibrium and the band on each cable's largest tension; each cable's (V_i, L_i) from its catenary
        through the fixed (s_i, h_i). None if SLSQP finds no point meeting both to their tolerances."""
        from scipy.optimize import minimize

        A = self.sub.anchors
        k_n = A.shape[0]
        w, iea = self.w, self.inv_EA
        bx, by, bz = self.target
        d = A - np.asarray(p, dtype=float)
        s = np.hypot(d[:, 0], d[:, 1])
        h = d[:, 2]
        ux, uy = d[:, 0] / s, d[:, 1] / s
        lo, hi = self.band
        scale = self.mass * self.model.g  # variables H / (m g): the problem is of order 1
        cache: dict[bytes, tuple] = {}

        def cables(x):
            key = x.tobytes()
            if key not in cache:
                cache.clear()
                V, L, dV, T, dT = (np.empty(k_n) for _ in range(5))
                for i in range(k_n):
                    H = float(x[i]) * scale
                    Vi, Li, k, mL, *_r = solve_given_H(H, float(s[i]), float(h[i]), w, iea, math.nan, math.nan, 1e-13, 40)
                    vt = Vi + w * Li
                    V[i], L[i], dV[i] = Vi, Li, k
                    if abs(vt) >= abs(Vi):  # the largest tension at the tower end
                        T[i] = math.sqrt(H * H + vt * vt)
                        dT[i] = (H + vt * (k + w * mL)) / T[i]
                    else:
                        T[i] = math.sqrt(H * H + Vi * Vi)
                        dT[i] = (H + Vi * k) / T[i]
                cache[key] = (V, L, dV, T, dT)
            return cache[key]

        def obj(x):
            V, _, dV, _, _ = cables(x)
            H = x * scale
            return float(np.sum(H * H + V * V)) / scale**2, (2.0 * (H + V * dV)) / scale

        def eq(x):
            V = cables(x)[0]
            H = x * scale
            return np.array([H @ ux - bx, H @ uy - by, V.sum() - bz]) / scale

        def eq_jac(x):
            dV = cables(x)[2]
            return np.vstack([ux, uy, dV])

        def ineq(x):
            T = cables(x)[3]
            top = (hi - T) if math.isfinite(hi) else np.ones(k_n)
            return np.concatenate([T - lo, top]) / scale

        def ineq_jac(x):
            dT = cables(x)[4]
            return np.vstack([np.diag(dT), -np.diag(dT) if math.isfinite(hi) else np.zeros((k_n, k_n))])

        # (H_guess: the IPK's, per remaining cable: it solved the robot on them)
        x0 = np.asarray(H_guess, dtype=float) if H_guess is not None else np.full(k_n, math.nan)
        if x0.shape != (k_n,):
            x0 = np.full(k_n, math.nan)
        if not np.all(np.isfinite(x0) & (x0 > 0.0)):
            x0 = np.full(k_n, 4.0 * scale)
        x0 = x0 / scale
        try:
            with np.errstate(all="ignore"):
                sol = minimize(obj, x0, jac=True, method="SLSQP", bounds=[(1e-3, None)] * k_n,
                               constraints=[{"type": "eq", "fun": eq, "jac": eq_jac},
                                            {"type": "ineq", "fun": ineq, "jac": ineq_jac}],
                               options={"maxiter": 200, "ftol": 1e-14})
        except (ValueError, ArithmeticError):
            return None
        x = np.asarray(sol.x, dtype=float)
        V, L, _, T, _ = cables(x)
        if not (np.all(np.isfinite(V)) and np.all(np.isfinite(L))):
            return None
        H = x * scale
        resid = float(np.linalg.norm(eq(x)) * scale)
        if resid > 1e-6 * scale or np.min(T) < lo * (1.0 - 1e-9) or (math.isfinite(hi) and np.max(T) > hi * (1.0 + 1e-9)):
            return None
        r = self._classify(p, H.tolist(), V.tolist(), L.tolist(), int(sol.nit), resid, 0.0)
        tol = 1e-6 * (1.0 + lo)
        if not r.holdable and r.band_distance_N >= -tol:
            r.holdable, r.status, r.detail = True, HOLDABLE, f"on the band's edge within {tol:.2g} N"
        return r

    def _hold3(self, p) -> HoldResult:
        """The unique equilibrium on three cables (module docstring): Newton in lambda on a bracket."""
        px, py, pz = p
        A = self.sub.anchors
        w, iea = self.w, self.inv_EA
        bx, by, bz = self.target
        s, h, ux, uy, le = [], [], [], [], []
        for a in A.tolist():
            dx, dy, dz = a[0] - px, a[1] - py, a[2] - pz
            si = math.sqrt(dx * dx + dy * dy)
            s.append(si)
            h.append(dz)
            ux.append(dx / si)
            uy.append(dy / si)
            le.append(math.sqrt(si * si + dz * dz))
        # Null vector of [u_0 u_1 u_2] (2 x 3): c_i = u_j x u_k, (i, j, k) cyclic; sum_i c_i u_i = 0.
        c = [ux[1] * uy[2] - uy[1] * ux[2], ux[2] * uy[0] - uy[2] * ux[0], ux[0] * uy[1] - uy[0] * ux[1]]
        if sum(c) < 0.0:
            c = [-v for v in c]
        cn = math.sqrt(sum(v * v for v in c))
        c = [v / cn for v in c]
        if min(c) <= 1e-12:
            # pose_problem checks the hull with a tolerance in m^2; this is the same test in the u's
            return self._empty(p, OUTSIDE, "on the edge of the remaining towers' triangle (a cable's H would be 0)")
        # Particular solution of the horizontal equations, minimum norm: H_p = U' (U U')^-1 (b_x, b_y)
        # (0 without a horizontal external force).
        a11 = sum(v * v for v in ux)
        a12 = sum(x * y for x, y in zip(ux, uy))
        a22 = sum(v * v for v in uy)
        det = a11 * a22 - a12 * a12
        y1, y2 = (a22 * bx - a12 * by) / det, (a11 * by - a12 * bx) / det
        Hp = [ux[i] * y1 + uy[i] * y2 for i in range(3)]
        lam_min = max(-Hp[i] / c[i] for i in range(3))  # every H_i > 0 above it
        # Cold guess: straight cables carrying the weight plus half their own (the IPK's cold guess).
        slope = sum(c[i] * h[i] / s[i] for i in range(3))
        lift = bz + 0.5 * w * sum(le) - sum(Hp[i] * h[i] / s[i] for i in range(3))
        lam = lift / slope if slope > 0.0 else math.nan
        lo, hi = lam_min, math.inf
        if not (math.isfinite(lam) and lam > lo):
            lam = lo + max(self.model.weight, 1.0)
        V = [0.0] * 3
        L = [0.0] * 3
        span_res = math.inf
        for it in range(1, self.max_iter + 1):
            g, dg, ok, span_res = -bz, 0.0, True, 0.0
            for i in range(3):
                Hi = Hp[i] + lam * c[i]
                Vi, Li, k, _mL, *_inv, _n, r = solve_given_H(Hi, s[i], h[i], w, iea, math.nan, math.nan, 1e-13, 40)
                if not (math.isfinite(Vi) and math.isfinite(Li) and math.isfinite(k)):
                    ok = False  # no catenary through (s, h) this slack: lambda is too small
                    break
                V[i], L[i] = Vi, Li
                g += Vi
                dg += k * c[i]
                span_res = max(span_res, r)
            if not ok:
                lo = lam
                lam = 2.0 * lam if hi == math.inf else 0.5 * (lo + hi)
                continue
            if abs(g) <= self.tol_force:
                H = [Hp[i] + lam * c[i] for i in range(3)]
                fx = sum(H[i] * ux[i] for i in range(3)) - bx
                fy = sum(H[i] * uy[i] for i in range(3)) - by
                eq = math.sqrt(fx * fx + fy * fy + g * g)
                r = self._classify(p, H, V, L, it, eq, span_res)
                r.extra.update(lambda_N=lam, null_vector=tuple(c), dV_dlambda=dg)
                return r
            if g > 0.0:
                hi = lam
            else:
                lo = lam
                # The equilibrium lies above lam, where every H_i = Hp_i + lambda c_i (c_i > 0) is larger
                # still: a cable whose H alone is above the band here is above it there. Certain, without
                # the equilibrium (near a diagonal, lambda runs to 1e8 N and takes the bracket's floats).
                k = max(range(3), key=lambda i: Hp[i] + lam * c[i])
                Hk = Hp[k] + lam * c[k]
                if Hk > self.band[1]:
                    why = (f"cable {self.remaining[k] + 1}: its horizontal tension alone is over {Hk:.3g} N, above "
                           f"{self.band[1]:.0f} N (the equilibrium lies beyond; a nearly collinear triangle)")
                    r = self._empty(p, OVERLOAD, why, it)
                    r.extra = {"H_lower_bound_N": Hk}
                    return r
            step = lam - g / dg if dg > 0.0 else math.nan
            if not (lo < step < hi):
                step = 0.5 * (lo + hi) if hi < math.inf else 2.0 * lam
            if step == lam or (hi < math.inf and hi - lo <= 1e-14 * hi):
                # The bracket has collapsed to a few floats with g still off by more than the tolerance: a
                # cable so slack (H of a few N, kilometres of rope) that one float of lambda moves its V
                # by more than that. Not a way to hold the platform; reported with that cable.
                # If that cable, as it is at the bracket, hangs into the pond, so it does at the equilibrium
                # a float away: the answer (not holdable, and why) is certain even if the residual is not met.
                k = max(range(3), key=lambda i: L[i] / le[i])
                Hk = Hp[k] + lam * c[k]
                z_low = self._lowest_z(pz, Hk, V[k])
                why = (f"ill-conditioned: cable {self.remaining[k] + 1} nearly slack (H {Hk:.3g} N, {L[k]:.4g} m of "
                       f"rope for a {le[k]:.4g} m chord, down to z = {z_low:.4g} m)")
                r = self._empty(p, IN_POND if z_low < self.surface_z else NOT_CONVERGED, why, it)
                r.extra = {"length_to_chord": L[k] / le[k], "lowest_cable_z_m": z_low}
                return r
            lam = step
        return self._empty(p, NOT_CONVERGED, f"no equilibrium to {self.tol_force:.2g} N after {self.max_iter} "
                                             f"Newton steps (bracket [{lo:.6g}, {hi:.6g}] N)", self.max_iter)
