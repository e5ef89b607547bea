"""The plant: the physical robot the emulator simulates, the truth every test measures against.

A point-mass end-effector (mass m, gravity along -z, constant external force F) hangs on n >= 4
elastic catenary cables (Irvine's elastic catenary, weight w per metre, axial stiffness EA, EA = inf
inextensible) from the tower tops (the robot's anchors). Given the paid-out *unstretched* lengths L_i,
:meth:`Plant.settle` finds the static equilibrium: the pose, each cable's horizontal tension H_i and
vertical force V_i at the end-effector, the tension at each tower (what the load cell sees) and at the
end-effector. Frame {A} (origin at the centre of the pond surface, z up), SI units throughout.

Formulation (written independently of the controller's solvers, on purpose: a shared mistake must not
make a test pass). Instead of the 11-equation system in (p, H, V) this solver minimises the total
potential energy of the robot over the pose only:

    E(p) = m g p_z - F . p + sum_i U_i(s_i(p), h_i(p))

where s_i is the horizontal distance from p to anchor i, h_i = anchor_z - p_z, and U_i(s, h) the
potential energy of cable i stretched between its ends. U_i is the Legendre transform of the cable's
complementary energy C(H, V) (its gradient in (H, V) is Irvine's (s, h)):

    C(H, V) = 1/(2w) [(V + wL) T_t - V T_e + H^2 (asinh((V + wL)/H) - asinh(V/H))]
              + (H^2 L + V^2 L + w L^2 V) / (2 EA)
    U(s, h) = max_{H > 0, V} [H s + V h - C(H, V)],   dU/ds = H,  dU/dh = V

with T_e = sqrt(H^2 + V^2) and T_t = sqrt(H^2 + (V + wL)^2). C is strictly convex for H > 0 (its
Hessian is the cable's flexibility matrix), so each cable's inner problem (s, h, L) -> (H, V) is a
convex minimisation (damped Newton, never leaves H > 0), and E is convex in p (U is convex and
increasing in s, s(p) is convex, h(p) affine): the equilibrium is unique and a damped Newton method
with an energy line search converges from any feasible start. The gradient of E is minus the net force
on the end-effector; its Hessian (the robot's stiffness matrix) is analytic: per cable
G^T K G + (H/s) P, with K the inverse flexibility matrix and P the horizontal projector normal to the
cable's plane.

Slack model (explicit): a cable is *slack* when its unstretched length is at least what it needs to
hang slack, i.e. to drop vertically from the tower top to the ground (workspace.ground_z_m), lie on the
ground, and rise vertically to the end-effector: L_i >= (anchor_z - ground) + s_i + (p_z - ground).
Such a cable lies on the pond bottom; it is dropped from the equilibrium and reported with zero
tension at both ends (slack=True). Shorter cables hang as free catenaries; the solver does not model
a catenary resting partly on the ground (its lowest point is reported in ``lowest_z_m`` and
``touches_ground`` flags it), which makes the cable force jump to zero at the slack threshold.
A broken cable (:meth:`Plant.break_cable`) carries no tension either.

Cold start: the straight-line pose (Gauss-Newton on |P_i - p| = L_i). For inextensible cables the
feasible set (every chord shorter than its cable) has a boundary where the energy stays finite while
the force diverges, so the cold start first settles stiff elastic cables (EA 1e7 then 1e9 N) and then
steps up into the feasible set, choosing the raised pose of least energy. Warm start: the previous
state's pose, forces and slack set (2-4 Newton iterations for a 1 mm change of lengths).

No equilibrium (status ``"no_equilibrium"``, pose and tensions NaN, ``reason`` says why): inextensible
cables too short to reach one common point; the end-effector would come to rest below the ground;
no cable left to hold it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from protocol.robot import RobotDescription

from .plant_truth import PlantTruth

# Inner (per-cable) tolerance on the span residual, m. The axial stiffness EA/L of a 56 m cable of
# EA 2e7 N is ~3.6e5 N/m, so 1e-12 m keeps the force error of one cable near 4e-7 N.
_INNER_TOL_M = 1e-12
_INNER_MAX_IT = 80
# Outer tolerance on the net force on the end-effector, N, and on the Newton step, m.
_OUTER_TOL_N = 1e-6
_OUTER_STEP_TOL_M = 1e-11
_OUTER_MAX_IT = 200


@dataclass
class PlantState:
    """One static equilibrium of the plant (or the report that there is none).

    Units: m and N, frame {A}. Per-cable arrays are in the robot's cable order. ``H_N`` is each
    cable's horizontal tension, ``V_N`` the vertical component of its force on the end-effector
    (positive = pulls up). ``status``: ``"ok"`` (all cables carry load), ``"slack"`` (in equilibrium
    with at least one slack or broken cable), ``"no_equilibrium"`` (``reason`` says why; pose and
    tensions NaN), ``"not_converged"`` (iteration budget exhausted; the last iterate is returned).
    ``iterations`` counts outer Newton iterations (summed over active-set changes), ``residual_N`` is
    the norm of the net force on the end-effector at the returned pose.
    """

    pose_m: np.ndarray
    tensions_tower_N: np.ndarray
    tensions_effector_N: np.ndarray
    H_N: np.ndarray
    V_N: np.ndarray
    slack: np.ndarray
    broken: np.ndarray
    lowest_z_m: np.ndarray
    touches_ground: np.ndarray
    lengths_m: np.ndarray
    status: str
    iterations: int
    residual_N: float
    converged: bool
    reason: str = ""
    inner_iterations: int = 0
    cold_start: bool = True
    active: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))


# ---------------------------------------------------------------------------------------------------
# One cable: Irvine's elastic catenary. c = 1/EA (0 for an inextensible cable).


def _span(H: float, V: float, L: float, w: float, c: float) -> tuple[float, float, float, float, float, float, float]:
    """Irvine's span (s, h) of a cable of unstretched length L with end-effector forces (H, V).

    Returns s, h, the flexibility matrix entries f_HH = ds/dH, f_HV = ds/dV = dh/dH, f_VV = dh/dV,
    and the tensions at the end-effector T_e and at the tower T_t.
    """
    Vt = V + w * L
    Te = math.hypot(H, V)
    Tt = math.hypot(H, Vt)
    dA = math.asinh(Vt / H) - math.asinh(V / H)
    s = H * L * c + H / w * dA
    h = (V * L + 0.5 * w * L * L) * c + (Tt - Te) / w
    q = (Vt / Tt - V / Te) / w
    f_hh = L * c + dA / w - q
    f_hv = H / w * (1.0 / Tt - 1.0 / Te)
    f_vv = L * c + q
    return s, h, f_hh, f_hv, f_vv, Te, Tt


def _complementary(H: float, V: float, L: float, w: float, c: float) -> float:
    """The cable's complementary energy C(H, V), J (see the module docstring)."""
    Vt = V + w * L
    Te = math.hypot(H, V)
    Tt = math.hypot(H, Vt)
    dA = math.asinh(Vt / H) - math.asinh(V / H)
    return (Vt * Tt - V * Te + H * H * dA) / (2.0 * w) + 0.5 * c * (H * H * L + V * V * L + w * L * L * V)


def _guess(s: float, h: float, L: float, w: float, c: float) -> tuple[float, float]:
    """A cold starting point (H, V) for the inner problem: parabolic sag estimate or elastic stretch."""
    chord = math.hypot(s, h)
    if L > chord * (1.0 + 1e-9):
        # Sag parameter of a shallow catenary (lambda ~ s / (2 a)), kept away from 0 and infinity.
        ratio = (L * L - h * h) / (s * s) - 1.0
        lam = math.sqrt(3.0 * ratio) if ratio > 1e-12 else 1e-6
        lam = min(max(lam, 1e-6), 30.0)
        H = w * s / (2.0 * lam)
        a = H / w
        V = H * math.sinh(math.atanh(max(min(h / L, 1.0 - 1e-15), -1.0 + 1e-15)) - s / (2.0 * a))
        return H, V
    # Cable shorter than the chord: it must stretch (elastic only); straight elastic bar estimate.
    T = (chord / L - 1.0) / c if c > 0 else 1e12
    T = max(T, w * L)
    return T * s / chord, T * h / chord - 0.5 * w * L


def _hang(s: float, h: float, L: float, w: float, c: float, H: float, V: float):
    """Inner problem: the forces (H, V) at the end-effector of a cable spanning (s, h) with length L.

    Damped Newton on the convex function C(H, V) - H s - V h, started from (H, V). Returns
    (H, V, iterations, ok, (f_HH, f_HV, f_VV)) with the flexibility matrix at the solution; ok is
    False when no catenary exists (inextensible and L <= chord).
    """
    if c == 0.0 and L * L <= s * s + h * h:
        return H, V, 0, False, None
    if not (H > 0.0 and math.isfinite(H) and math.isfinite(V)):
        H, V = _guess(s, h, L, w, c)
    ss, hh, fhh, fhv, fvv, _, _ = _span(H, V, L, w, c)
    rs, rh = ss - s, hh - h
    phi = None  # computed only when the cheap residual test does not accept a step
    for it in range(1, _INNER_MAX_IT + 1):
        rnorm = abs(rs) + abs(rh)
        if rnorm <= _INNER_TOL_M:
            return H, V, it - 1, True, (fhh, fhv, fvv)
        det = fhh * fvv - fhv * fhv
        dH = -(fvv * rs - fhv * rh) / det
        dV = -(-fhv * rs + fhh * rh) / det
        alpha = 1.0
        if dH < 0.0 and H + dH <= 0.0:
            alpha = 0.5 * H / -dH  # stay inside H > 0 (the domain of the catenary)
        slope = rs * dH + rh * dV  # directional derivative of phi, < 0 for a Newton direction
        # phi is a difference of terms of size |H s| + |V h|: allow for their rounding noise.
        noise = 1e-13 * (abs(H * s) + abs(V * h) + 1.0)
        for _ in range(60):
            Hn, Vn = H + alpha * dH, V + alpha * dV
            ss, hh, fhh, fhv, fvv, _, _ = _span(Hn, Vn, L, w, c)
            rsn, rhn = ss - s, hh - h
            # A halved residual, or Armijo on the convex phi (the globalisation far from the root).
            if abs(rsn) + abs(rhn) <= 0.5 * rnorm:
                phi = None
                break
            if phi is None:
                phi = _complementary(H, V, L, w, c) - H * s - V * h
            phin = _complementary(Hn, Vn, L, w, c) - Hn * s - Vn * h
            if phin <= phi + 1e-4 * alpha * slope + noise:
                phi = phin
                break
            alpha *= 0.5
        H, V, rs, rh = Hn, Vn, rsn, rhn
    return H, V, _INNER_MAX_IT, abs(rs) + abs(rh) <= 1e3 * _INNER_TOL_M, (fhh, fhv, fvv)


def _lowest_z(z_eff: float, H: float, V: float, w: float, c: float) -> float:
    """Height of the lowest point of a hanging cable whose end-effector end sits at z_eff."""
    if V >= 0.0:
        return z_eff
    # The vertical force V + w sigma vanishes at sigma* = -V/w, inside the cable.
    return z_eff - c * V * V / (2.0 * w) + (H - math.hypot(H, V)) / w


def _length_for(s: float, h: float, H: float, w: float, c: float) -> tuple[float, float, float, float, bool]:
    """The cable that spans (s, h) with horizontal tension H: its V at the end-effector and its
    unstretched length L, with the derivatives dV/dH and dL/dH. Returns (V, L, dV/dH, dL/dH, ok).

    Newton on Irvine's two span equations in (V, L), started from the inextensible catenary.
    """
    a = H / w
    half = s / (2.0 * a)
    L = math.sqrt(h * h + (2.0 * a * math.sinh(half)) ** 2)
    V = H * math.sinh(math.atanh(h / L) - half)
    for _ in range(50):
        ss, hh, fhh, fhv, _, Te, Tt = _span(H, V, L, w, c)
        rs, rh = ss - s, hh - h
        Vt = V + w * L
        # d(s, h)/d(V, L) at fixed H
        sv, sl = fhv, H * c + H / Tt
        hv, hl = L * c + (Vt / Tt - V / Te) / w, c * Vt + Vt / Tt
        det = sv * hl - sl * hv
        dV = -(hl * rs - sl * rh) / det
        dL = -(-hv * rs + sv * rh) / det
        V += dV
        L += dL
        if abs(dL) + abs(dV) * 1e-6 <= 1e-14 * L and abs(rs) + abs(rh) <= 1e-11:
            break
    ss, hh, fhh, fhv, _, Te, Tt = _span(H, V, L, w, c)
    Vt = V + w * L
    sv, sl = fhv, H * c + H / Tt
    hv, hl = L * c + (Vt / Tt - V / Te) / w, c * Vt + Vt / Tt
    det = sv * hl - sl * hv
    # implicit derivative: d(V, L)/dH = -J_VL^-1 d(s, h)/dH
    dVdH = -(hl * fhh - sl * fhv) / det
    dLdH = -(-hv * fhh + sv * fhv) / det
    ok = abs(ss - s) + abs(hh - h) <= 1e-9 and L > 0.0
    return V, L, dVdH, dLdH, ok


@dataclass
class RestSolution:
    """The cable state at which the plant rests at a given pose (see :meth:`Plant.rest_lengths`)."""

    pose_m: np.ndarray
    lengths_m: np.ndarray
    H_N: np.ndarray
    V_N: np.ndarray
    tensions_effector_N: np.ndarray
    tensions_tower_N: np.ndarray
    active_bounds: list[str]
    equilibrium_residual_N: float
    kkt_residual: float
    iterations: int


def _solve3(a: list[float], b: list[float]) -> list[float] | None:
    """Solve the symmetric 3x3 system a x = b (a as [a00, a01, a02, a11, a12, a22]) by Cramer's rule."""
    a00, a01, a02, a11, a12, a22 = a
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    det = a00 * c00 + a01 * c01 + a02 * c02
    if not det > 0.0 or not math.isfinite(det):
        return None
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    return [
        (c00 * b[0] + c01 * b[1] + c02 * b[2]) / det,
        (c01 * b[0] + c11 * b[1] + c12 * b[2]) / det,
        (c02 * b[0] + c12 * b[1] + c22 * b[2]) / det,
    ]


class Plant:
    """The emulated robot's statics. Model (robot constants) built once; :meth:`settle` per SYNC."""

    def __init__(self, robot: RobotDescription) -> None:
        self.robot = robot
        self.n = robot.n_cables
        self.anchors = np.array(robot.anchors, dtype=float)
        self._ax = [float(a[0]) for a in robot.anchors]
        self._ay = [float(a[1]) for a in robot.anchors]
        self._az = [float(a[2]) for a in robot.anchors]
        self.w = robot.cable_weight
        ea = robot.axial_stiffness
        self.c = 0.0 if math.isinf(ea) else 1.0 / ea
        self.mass = robot.mass
        self.g = robot.gravity
        self._payload_kg = 0.0
        self._external = np.array(robot.external_force, dtype=float)
        # Applied load on the end-effector besides the cables: external force plus weight, N.
        self._load = (0.0, 0.0, 0.0)
        self._update_load()
        # The truth (see truth()): the last equilibrium settle() found and the pose before it.
        self._last: PlantState | None = None
        self._prev_pose: np.ndarray | None = None
        #: Interval between two settle() calls, s (set by whoever steps the plant at a fixed period,
        #: e.g. the rig); None: truth() reports zero velocity.
        self.velocity_dt_s: float | None = None
        self.ground_z = float(robot.section("workspace")["ground_z_m"])
        self.tension_min = robot.tension_min
        self.tension_max = robot.tension_max
        self.broken = [False] * self.n
        self._cold_counts = [0, 0]
        self._energy_noise = 0.0

    # --- loads ----------------------------------------------------------------------------------------
    @property
    def payload_kg(self) -> float:
        """Mass added at the end-effector, kg (default 0; negative removes mass). Settable any time:
        the next :meth:`settle` finds the equilibrium of the effector's weight (mass + payload) g."""
        return self._payload_kg

    @payload_kg.setter
    def payload_kg(self, value: float) -> None:
        value = float(value)
        if not math.isfinite(value) or self.mass + value <= 0.0:
            raise ValueError(f"payload {value} kg: the end-effector's mass {self.mass} kg + payload must stay > 0")
        self._payload_kg = value
        self._update_load()

    @property
    def external_force_N(self) -> np.ndarray:
        """External force on the end-effector besides gravity (wind), N, frame {A} (a copy; assign a
        new vector to change it). Default: the description's ``effector.external_force_N``."""
        return self._external.copy()

    @external_force_N.setter
    def external_force_N(self, value) -> None:
        f = np.asarray(value, dtype=float).reshape(3)
        if not np.all(np.isfinite(f)):
            raise ValueError(f"external force {f.tolist()} N must be finite")
        self._external = f
        self._update_load()

    @property
    def mass_total_kg(self) -> float:
        """The mass hanging at the end-effector: the effector's plus the payload, kg."""
        return self.mass + self._payload_kg

    def _update_load(self) -> None:
        fx, fy, fz = (float(v) for v in self._external)
        self._load = (fx, fy, fz - self.mass_total_kg * self.g)

    def truth(self) -> PlantTruth:
        """The plant's state at its last equilibrium (NaN pose before the first one; see PlantTruth).

        Velocity: the finite difference of the last two settled poses over ``velocity_dt_s`` (zero
        when that is not set or only one pose is known): a static plant has no velocity of its own.
        """
        st = self._last
        if st is None:
            return PlantTruth(np.full(3, np.nan), np.zeros(3), np.zeros(self.n), self.mass_total_kg)
        v = np.zeros(3)
        if self.velocity_dt_s and self._prev_pose is not None:
            v = (st.pose_m - self._prev_pose) / self.velocity_dt_s
        return PlantTruth(st.pose_m.copy(), v, np.array(st.tensions_tower_N, dtype=float), self.mass_total_kg)

    # --- faults -------------------------------------------------------------------------------------
    def break_cable(self, i: int) -> None:
        """Break cable i (0-based): from now on it carries no tension."""
        if not 0 <= i < self.n:
            raise IndexError(f"cable {i} does not exist (0..{self.n - 1})")
        self.broken[i] = True

    def repair(self) -> None:
        """Repair every broken cable."""
        self.broken = [False] * self.n

    # --- inverse statics ------------------------------------------------------------------------------
    def rest_lengths(self, pose) -> np.ndarray:
        """Unstretched lengths (m) at which the plant rests at ``pose`` (m, frame {A}).

        The one (n - 3) degree(s) of redundancy is resolved by the team-wide objective: minimise the
        2-norm of the end-effector tensions sqrt(H_i^2 + V_i^2), subject to equilibrium and
        Tmin <= the largest tension along each cable <= Tmax. Offline speed (SciPy SLSQP, then a
        Newton polish of its KKT conditions so the lengths are exact to ~1e-12 m).
        """
        return self.rest_solution(pose).lengths_m

    def _cable_fns(self, i: int, s: float, h: float, H: float):
        """V, L, max tension T and their H-derivatives for cable i at span (s, h)."""
        w = self.w
        V, L, dV, dL, ok = _length_for(s, h, H, w, self.c)
        if not ok:
            raise RuntimeError(f"cable {i + 1}: no catenary for H = {H} N at span ({s}, {h}) m")
        Vt = V + w * L
        Te, Tt = math.hypot(H, V), math.hypot(H, Vt)
        if Tt >= Te:  # the largest tension along the cable is at an end; usually the tower's
            T, dT = Tt, (H + Vt * (dV + w * dL)) / Tt
        else:
            T, dT = Te, (H + V * dV) / Te
        return V, L, dV, T, dT

    def rest_solution(self, pose) -> RestSolution:
        """Like :meth:`rest_lengths`, with the forces, tensions, active bounds and residuals."""
        p = np.asarray(pose, dtype=float).reshape(3)
        n, w = self.n, self.w
        d = self.anchors - p
        s = np.hypot(d[:, 0], d[:, 1])
        if np.any(s < 1e-6):
            raise ValueError("rest_lengths: the pose lies directly below an anchor")
        h = d[:, 2]
        u = d[:, :2] / s[:, None]
        fx, fy, fz = self._load
        mg = self.mass_total_kg * self.g
        scale = mg  # variables are H / mg, the objective is sum T_e^2 / mg^2
        tmin, tmax = self.tension_min, self.tension_max

        cache: dict[bytes, list] = {}

        def fns(x):
            key = x.tobytes()
            if key not in cache:
                cache.clear()
                cache[key] = [self._cable_fns(i, s[i], h[i], x[i] * scale) for i in range(n)]
            return cache[key]

        def obj(x):
            return sum((x[i] * scale) ** 2 + f[0] ** 2 for i, f in enumerate(fns(x))) / scale**2

        def obj_grad(x):
            return np.array([2.0 * (x[i] * scale + f[0] * f[2]) for i, f in enumerate(fns(x))]) / scale

        def eq(x):
            H = x * scale
            V = np.array([f[0] for f in fns(x)])
            return np.array([H @ u[:, 0] + fx, H @ u[:, 1] + fy, V.sum() + fz]) / scale

        def eq_jac(x):
            return np.vstack([u[:, 0], u[:, 1], [f[2] for f in fns(x)]])

        def ineq(x):
            T = np.array([f[3] for f in fns(x)])
            g = [T - tmin]
            if math.isfinite(tmax):
                g.append(tmax - T)
            return np.concatenate(g) / scale

        def ineq_jac(x):
            dT = np.diag([f[4] for f in fns(x)])
            return np.vstack([dT, -dT]) if math.isfinite(tmax) else dT

        # Start: straight-line minimum-norm tensions, doubled (the towers also carry the cables).
        A = np.vstack([(d / np.linalg.norm(d, axis=1)[:, None]).T])
        t0 = np.linalg.pinv(A) @ -np.array(self._load)
        lower = max(1e-2, 0.05 * tmin / scale)
        x0 = np.maximum(2.0 * t0 * s / np.linalg.norm(d, axis=1) / scale, max(lower, tmin / scale))
        res = minimize(
            obj,
            x0,
            jac=obj_grad,
            method="SLSQP",
            bounds=[(lower, None)] * n,
            constraints=[
                {"type": "eq", "fun": eq, "jac": eq_jac},
                {"type": "ineq", "fun": ineq, "jac": ineq_jac},
            ],
            options={"maxiter": 500, "ftol": 1e-15},
        )
        H = res.x * scale
        # Active tension bounds: kept as equalities in the polish.
        T = np.array([f[3] for f in fns(res.x)])
        act = [(i, tmin) for i in range(n) if T[i] - tmin <= 1e-6 * scale]
        if math.isfinite(tmax):
            act += [(i, tmax) for i in range(n) if tmax - T[i] <= 1e-6 * scale]
        H, kkt, it = self._polish(s, h, u, H, act)
        V = np.empty(n)
        L = np.empty(n)
        for i in range(n):
            V[i], L[i], *_ = self._cable_fns(i, s[i], h[i], H[i])
        net = np.array([H @ u[:, 0] + fx, H @ u[:, 1] + fy, V.sum() + fz])
        resid = float(np.linalg.norm(net))
        if not resid < 1e-6 or not kkt < 1e-6:
            raise RuntimeError(
                f"rest_lengths at {p.tolist()}: not solved (net force {resid:.3g} N, KKT residual {kkt:.3g}; {res.message})"
            )
        Te = np.hypot(H, V)
        Tt = np.hypot(H, V + w * L)
        names = [f"cable {i + 1} at {'Tmin' if b == tmin else 'Tmax'}" for i, b in act]
        return RestSolution(p, L, H, V, Te, Tt, names, resid, kkt, int(res.nit) + it)

    def _polish(self, s, h, u, H, act):
        """Newton on the KKT conditions of the allocation with the given active bounds.

        Unknowns H (n), multipliers of the 3 equilibrium equations and of the active bounds. The
        problem is separable per cable, so the Lagrangian's Hessian is diagonal; its second
        derivatives come from central differences of the analytic first derivatives (the fixed
        point, which only involves first derivatives, stays exact).
        """
        n = self.n
        fx, fy, fz = self._load
        k = len(act)
        H = np.array(H, dtype=float)
        lam = np.zeros(3 + k)

        def first(Hv):
            out = [self._cable_fns(i, s[i], h[i], Hv[i]) for i in range(n)]
            V = np.array([o[0] for o in out])
            dV = np.array([o[2] for o in out])
            T = np.array([o[3] for o in out])
            dT = np.array([o[4] for o in out])
            return V, dV, T, dT

        def system(Hv, lamv):
            V, dV, T, dT = first(Hv)
            Jc = np.zeros((3 + k, n))
            Jc[0], Jc[1], Jc[2] = u[:, 0], u[:, 1], dV
            cv = [Hv @ u[:, 0] + fx, Hv @ u[:, 1] + fy, V.sum() + fz]
            for j, (i, b) in enumerate(act):
                Jc[3 + j, i] = dT[i]
                cv.append(T[i] - b)
            grad = 2.0 * (Hv + V * dV)
            return grad - Jc.T @ lamv, np.array(cv), Jc, V, dV, T, dT

        r, cv, Jc, V, dV, T, dT = system(H, lam)
        # Initial multipliers: least squares on stationarity.
        lam = np.linalg.lstsq(Jc.T, 2.0 * (H + V * dV), rcond=None)[0]
        mg = self.mass_total_kg * self.g
        it = 0
        for it in range(1, 40):
            r, cv, Jc, V, dV, T, dT = system(H, lam)
            norm = float(np.linalg.norm(r) / mg + np.linalg.norm(cv) / mg)
            if norm < 1e-13:
                break
            eps = 1e-5 * H
            Vp, dVp, Tp, dTp = first(H + eps)
            Vm, dVm, Tm, dTm = first(H - eps)
            d2V = (dVp - dVm) / (2.0 * eps)
            d2T = (dTp - dTm) / (2.0 * eps)
            W = 2.0 + 2.0 * dV**2 + 2.0 * V * d2V - lam[2] * d2V
            for j, (i, _) in enumerate(act):
                W[i] -= lam[3 + j] * d2T[i]
            K = np.zeros((n + 3 + k, n + 3 + k))
            K[:n, :n] = np.diag(W)
            K[:n, n:] = -Jc.T
            K[n:, :n] = Jc
            step = np.linalg.solve(K, -np.concatenate([r, cv]))
            H = H + step[:n]
            lam = lam + step[n:]
        r, cv, *_ = system(H, lam)
        return H, float(np.linalg.norm(r) / mg + np.linalg.norm(cv) / mg), it

    # --- equilibrium ---------------------------------------------------------------------------------
    def _slack_length(self, i: int, p: list[float]) -> float:
        """Length cable i needs to hang slack: down to the ground, along it, up to the end-effector."""
        s = math.hypot(self._ax[i] - p[0], self._ay[i] - p[1])
        return (self._az[i] - self.ground_z) + s + max(p[2] - self.ground_z, 0.0)

    def _evaluate(self, p, active, L, H, V, need_hessian):
        """Inner-solve every active cable at pose p; fill H, V in place.

        Returns (ok, energy, gradient (3), hessian (6 upper entries) or None, inner iterations).
        """
        w, c = self.w, self.c
        fx, fy, fz = self._load
        energy = -(fx * p[0] + fy * p[1] + fz * p[2])
        gx, gy, gz = -fx, -fy, -fz
        hes = [0.0] * 6
        inner = 0
        scale = abs(energy) + 1.0  # size of the terms summed into the energy (for its rounding noise)
        for i in active:
            dx, dy = self._ax[i] - p[0], self._ay[i] - p[1]
            s = math.hypot(dx, dy)
            if s < 1e-9:
                s = 1e-9  # directly below the anchor: the direction is arbitrary, the force vertical
            h = self._az[i] - p[2]
            Hi, Vi, it, ok, flex = _hang(s, h, L[i], w, c, H[i], V[i])
            inner += it
            if not ok:
                return False, math.inf, None, None, inner
            H[i], V[i] = Hi, Vi
            energy += Hi * s + Vi * h - _complementary(Hi, Vi, L[i], w, c)
            scale += abs(Hi * s) + abs(Vi * h)
            ux, uy = dx / s, dy / s
            # dE/dp = -(force of the cable on the end-effector) = -(H u + V e_z)
            gx -= Hi * ux
            gy -= Hi * uy
            gz -= Vi
            if need_hessian:
                fhh, fhv, fvv = flex
                det = fhh * fvv - fhv * fhv
                k11, k12, k22 = fvv / det, -fhv / det, fhh / det
                q = Hi / s
                hes[0] += k11 * ux * ux + q * (1.0 - ux * ux)
                hes[1] += k11 * ux * uy - q * ux * uy
                hes[2] += k12 * ux
                hes[3] += k11 * uy * uy + q * (1.0 - uy * uy)
                hes[4] += k12 * uy
                hes[5] += k22
        self._energy_noise = 1e-13 * scale
        return True, energy, [gx, gy, gz], (hes if need_hessian else None), inner

    def _newton(self, p, active, L, H, V):
        """Damped Newton on the potential energy from a feasible p. Returns (p, converged, it, inner, |g|)."""
        ok, E, g, hes, inner = self._evaluate(p, active, L, H, V, True)
        if not ok:
            return p, False, 0, inner, math.inf
        gnorm = math.sqrt(g[0] ** 2 + g[1] ** 2 + g[2] ** 2)
        for it in range(1, _OUTER_MAX_IT + 1):
            d = _solve3(hes, [-g[0], -g[1], -g[2]])
            if d is None:  # not positive definite (degenerate geometry): fall back to a gradient step
                scale = 1e-4 / max(gnorm, 1e-30)
                d = [-scale * g[0], -scale * g[1], -scale * g[2]]
            step = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
            # Converged: the net force is below tolerance, or the Newton step says the pose is exact
            # to _OUTER_STEP_TOL_M (then the force left is the rounding of very stiff cables).
            if (gnorm <= _OUTER_TOL_N and step <= 1e3 * _OUTER_STEP_TOL_M) or step <= _OUTER_STEP_TOL_M:
                return p, True, it - 1, inner, gnorm
            slope = g[0] * d[0] + g[1] * d[1] + g[2] * d[2]
            alpha = 1.0
            Hs, Vs = list(H), list(V)
            accepted = False
            for _ in range(50):
                q = [p[0] + alpha * d[0], p[1] + alpha * d[1], p[2] + alpha * d[2]]
                H[:], V[:] = Hs, Vs  # warm-start every trial from the last accepted forces
                ok, En, gn, hn, k = self._evaluate(q, active, L, H, V, True)
                inner += k
                if ok:
                    gnn = math.sqrt(gn[0] ** 2 + gn[1] ** 2 + gn[2] ** 2)
                    # Armijo on the energy, with a rounding allowance: near the solution the energy
                    # change is below its rounding noise and the force norm decides.
                    if En <= E + 1e-4 * alpha * slope + self._energy_noise or gnn < 0.5 * gnorm:
                        accepted = True
                        break
                alpha *= 0.5
            if not accepted:
                H[:], V[:] = Hs, Vs
                return p, gnorm <= _OUTER_TOL_N or step <= 1e2 * _OUTER_STEP_TOL_M, it, inner, gnorm
            p, E, g, hes, gnorm = q, En, gn, hn, gnn
            if gnorm <= _OUTER_TOL_N and alpha * step <= _OUTER_STEP_TOL_M:
                return p, True, it, inner, gnorm
        return p, gnorm <= _OUTER_TOL_N, _OUTER_MAX_IT, inner, gnorm

    def _cold_pose(self, active, L) -> list[float] | None:
        """A feasible starting pose: straight-line estimate, raised until every cable can sag.

        Returns None when inextensible cables cannot reach one common point.
        """
        A = self.anchors[active]
        Ls = np.asarray([L[i] for i in active])
        p = np.array([A[:, 0].mean(), A[:, 1].mean(), A[:, 2].min() - Ls.min()])
        for _ in range(50):  # Gauss-Newton on |P_i - p| = L_i (minimum-norm steps for 2 cables)
            d = p - A
            r = np.linalg.norm(d, axis=1)
            J = d / r[:, None]
            step = np.linalg.lstsq(J, Ls - r, rcond=None)[0]
            p = p + step
            if np.linalg.norm(step) < 1e-10:
                break
        zmax = float(A[:, 2].min())
        if self.c > 0.0:
            return [float(p[0]), float(p[1]), float(min(p[2], zmax - 1e-3))]
        # Inextensible: far from the solution the damped Newton would crawl along the boundary where
        # a cable is taut (its energy stays finite there while its force diverges). Continuation:
        # settle stiff elastic cables first (no such boundary), then step inside the feasible set.
        q = [float(p[0]), float(p[1]), float(min(p[2], zmax - 1e-3))]
        H, V = [0.0] * self.n, [0.0] * self.n
        try:
            for ea in (1e7, 1e9):
                self.c = 1.0 / ea
                q, conv, it, inner, _ = self._newton(q, active, L, H, V)
                self._cold_counts[0] += it
                self._cold_counts[1] += inner
                if not conv:
                    break
            else:
                p = np.array(q)
        finally:
            self.c = 0.0
        # Moving up toward the anchors' height shortens every chord: of the raised poses where every
        # cable can sag, take the one of least potential energy (away from the nearly-taut boundary,
        # where the cable forces are huge and Newton steps short).
        best, best_e = None, math.inf
        H, V = [0.0] * self.n, [0.0] * self.n
        for dz in (1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.2, 0.4, 0.7, 1.0, 1.5, 2.0, 3.0, 5.0, 10.0, 30.0):
            q = [float(p[0]), float(p[1]), float(min(p[2] + dz, zmax))]
            if np.all(np.linalg.norm(A - np.array(q), axis=1) < Ls * (1.0 - 1e-7)):
                for i in active:
                    H[i] = V[i] = 0.0
                ok, e, *_ = self._evaluate(q, active, L, H, V, False)
                if ok and e < best_e:
                    best, best_e = q, e
                elif best is not None:
                    break  # the energy is convex along the vertical: past its minimum
        if best is not None:
            return best
        # General fallback: the point deepest inside all the balls |P_i - p| <= L_i.
        res = minimize(
            lambda x: -x[3],
            np.r_[p, 0.0],
            constraints=[{"type": "ineq", "fun": lambda x: Ls - np.linalg.norm(A - x[:3], axis=1) - x[3]}],
            method="SLSQP",
            options={"maxiter": 200, "ftol": 1e-12},
        )
        if res.x[3] > 1e-9 * float(Ls.max()):
            return [float(v) for v in res.x[:3]]
        return None

    def _vertical_hang(self, i: int, L: list[float]) -> tuple[list[float], float]:
        """The pose and V of an end-effector hanging on cable i alone (no horizontal load)."""
        V = -self._load[2]
        drop = L[i] + self.c * (V * L[i] + 0.5 * self.w * L[i] ** 2)
        return [self._ax[i], self._ay[i], self._az[i] - drop], V

    def settle(self, lengths, warm: PlantState | None = None) -> PlantState:
        """Static equilibrium for the paid-out unstretched lengths (m), warm-started from ``warm``.

        A converged ``warm`` state (the previous SYNC's) supplies the pose, the cable forces and the
        slack set, so a small change of lengths costs a few Newton iterations. The weight is
        (mass + :attr:`payload_kg`) g, the external force :attr:`external_force_N`, as they are now.
        A converged equilibrium becomes the plant's :meth:`truth`.
        """
        state = self._settle(lengths, warm)
        if state.converged and state.status in ("ok", "slack"):
            self._prev_pose = None if self._last is None else self._last.pose_m
            self._last = state
        return state

    def _settle(self, lengths, warm: PlantState | None) -> PlantState:
        n = self.n
        L = [float(x) for x in lengths]
        if len(L) != n:
            raise ValueError(f"expected {n} lengths, got {len(L)}")
        if not all(math.isfinite(x) and x > 0.0 for x in L):
            raise ValueError(f"lengths must be finite and > 0, got {L}")
        H = [0.0] * n
        V = [0.0] * n
        use_warm = warm is not None and warm.converged and warm.status in ("ok", "slack")
        if use_warm:
            p = [float(v) for v in warm.pose_m]
            H = [float(v) for v in warm.H_N]
            V = [float(v) for v in warm.V_N]
            slack = [bool(v) for v in warm.slack]
        else:
            p = None
            slack = [False] * n
        total_it = 0
        total_inner = 0
        seen: set[tuple[bool, ...]] = set()
        status, reason = "ok", ""
        converged = False
        gnorm = math.inf
        for _ in range(2 * n + 2):  # active-set loop over slack cables
            active = [i for i in range(n) if not self.broken[i] and not slack[i]]
            seen.add(tuple(slack))
            if not active:
                return self._no_equilibrium(L, slack, "no cable holds the end-effector", total_it)
            if len(active) == 1:
                p, Vi = self._vertical_hang(active[0], L)
                H = [0.0] * n
                V = [0.0] * n
                V[active[0]] = Vi
                converged, gnorm = True, abs(self._load[0]) + abs(self._load[1])
                if gnorm > _OUTER_TOL_N:
                    return self._no_equilibrium(L, slack, "one cable cannot hold a horizontal load", total_it)
            else:
                if p is None or (self.c == 0.0 and not self._feasible(p, active, L)):
                    self._cold_counts = [0, 0]
                    p = self._cold_pose(active, L)
                    total_it += self._cold_counts[0]  # continuation iterations count too
                    total_inner += self._cold_counts[1]
                    if p is None:
                        return self._no_equilibrium(
                            L, slack, "the cables are too short to reach one common point", total_it
                        )
                    for i in active:
                        H[i] = V[i] = 0.0  # cold inner guesses
                p, converged, it, inner, gnorm = self._newton(p, active, L, H, V)
                total_it += it
                total_inner += inner
            if not converged:
                status, reason = "not_converged", f"net force {gnorm:.3g} N after {total_it} iterations"
                break
            if p[2] < self.ground_z:  # it would hit the pond bottom before any cable goes slack
                return self._no_equilibrium(
                    L, slack, f"the end-effector would rest below the ground (z = {p[2]:.3f} m)", total_it
                )
            # Slack bookkeeping at this equilibrium: drop the worst offender, re-admit hanging ones.
            excess = [L[i] - self._slack_length(i, p) for i in range(n)]
            new = list(slack)
            offenders = [i for i in active if excess[i] >= 0.0]
            if offenders:
                new[max(offenders, key=lambda i: excess[i])] = True
            else:
                for i in range(n):
                    if slack[i] and not self.broken[i] and excess[i] < 0.0:
                        new[i] = False
            if new == slack:
                break
            if tuple(new) in seen:
                # Cable on the threshold (its force jumps at the slack length): keep it slack.
                break
            slack = new
        if p[2] < self.ground_z:
            return self._no_equilibrium(L, slack, f"the end-effector would rest below the ground (z = {p[2]:.3f} m)", total_it)
        return self._state(p, L, H, V, slack, status, reason, total_it, total_inner, converged, not use_warm)

    def _feasible(self, p, active, L) -> bool:
        return all(
            (self._ax[i] - p[0]) ** 2 + (self._ay[i] - p[1]) ** 2 + (self._az[i] - p[2]) ** 2 < L[i] * L[i]
            for i in active
        )

    def _state(self, p, L, H, V, slack, status, reason, it, inner, converged, cold) -> PlantState:
        n, w, c = self.n, self.w, self.c
        active = np.array([not self.broken[i] and not slack[i] for i in range(n)])
        Hs = np.where(active, H, 0.0)
        Vs = np.where(active, V, 0.0)
        te = np.hypot(Hs, Vs)
        tt = np.where(active, np.hypot(Hs, Vs + w * np.asarray(L)), 0.0)
        low = np.array([_lowest_z(p[2], Hs[i], Vs[i], w, c) if active[i] else self.ground_z for i in range(n)])
        net = np.array(self._load, dtype=float)
        for i in range(n):
            if active[i]:
                dx, dy = self._ax[i] - p[0], self._ay[i] - p[1]
                s = max(math.hypot(dx, dy), 1e-9)
                net += (Hs[i] * dx / s, Hs[i] * dy / s, Vs[i])
        if status == "ok" and not active.all():
            status = "slack"
        return PlantState(
            pose_m=np.array(p, dtype=float),
            tensions_tower_N=tt,
            tensions_effector_N=te,
            H_N=Hs,
            V_N=Vs,
            slack=np.array(slack, dtype=bool) & ~np.array(self.broken),
            broken=np.array(self.broken, dtype=bool),
            lowest_z_m=low,
            touches_ground=active & (low < self.ground_z),
            lengths_m=np.array(L, dtype=float),
            status=status,
            iterations=it,
            residual_N=float(np.linalg.norm(net)),
            converged=converged,
            reason=reason,
            inner_iterations=inner,
            cold_start=cold,
            active=active,
        )

    def _no_equilibrium(self, L, slack, reason: str, it: int) -> PlantState:
        n = self.n
        nan = np.full(n, np.nan)
        return PlantState(
            pose_m=np.full(3, np.nan),
            tensions_tower_N=nan.copy(),
            tensions_effector_N=nan.copy(),
            H_N=nan.copy(),
            V_N=nan.copy(),
            slack=np.array(slack, dtype=bool) & ~np.array(self.broken),
            broken=np.array(self.broken, dtype=bool),
            lowest_z_m=nan.copy(),
            touches_ground=np.zeros(n, dtype=bool),
            lengths_m=np.array(L, dtype=float),
            status="no_equilibrium",
            iterations=it,
            residual_N=math.nan,
            converged=False,
            reason=reason,
            active=np.zeros(n, dtype=bool),
        )
