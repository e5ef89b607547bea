"""The break-safe map (issue 25): can *any* motion of the remaining winches, within the drives' limits,
catch the platform after a cable breaks at a pose?

The recovery mode (controller/loop/recovery.py) is one strategy; whether a break at a pose can be
caught at all is a property of the robot and its drives, not of that strategy. This module answers it
by a search over the winches' motions on a reduced model of the robot after the break, so that the
map says where a break is survivable and the study can count apart the cases that no motion saves.

**The reduced model** (:func:`_simulate`). The platform is a point mass (``[effector] mass_kg``) at rest
at the pose, held by all n cables at the consistent IPK's lengths. At t = 0 one cable breaks. The
remaining n - 1 are elastic catenaries through their tower tops (mechanics.md, "Consistent catenary
model"), quasi-static: each cycle's force of cable i on the platform is that of the catenary of
unstretched length L_i(t) through the tower top and the platform (its weight in, its inertia out),
found by Newton's method on (H_i, V_i) warm-started from the step before. The platform then moves by
Newton's second law (symplectic Euler, ``dt`` 2 ms: the stiffest mode, a taut rope's axial one, is
~11 Hz). No damping, no drag: what takes the energy out is the winches alone. The pond bottom
(``[workspace] ground_z_m``) ends a run (the platform has fallen through the water).

**The winches** follow a velocity profile within the drives' limits (``[drive] max_speed_m_s``,
``max_accel_m_s2``): each cable's target speed is piecewise constant on ``segments`` intervals of
``segment_s``, then zero, and the winch's speed follows it at the acceleration limit. They start
``reaction_s`` after the break: the controller names a break in the cycle after it (controller/loop/
safety.py) and the drives take the new setpoint one SYNC later, two 100 Hz cycles.

**The search** (:meth:`BreakSafety.catch`): none when every winch holding (the quick stop's motion)
already catches the platform; else, maximising the lowest z the platform reaches within ``horizon_s``
and the tension margin together (:meth:`Motion.score`: the smaller of the lowest z's margin above
the surface and the peak tension's below ``tension.max_N``, so that a catch that breaks a second rope
does not count):

1. every remaining cable in one of {reel in, hold, pay out} at full speed for a duration in
   ``durations_s``, then stopped (3^(n-1) x durations: the bang-bang motions);
2. where none of those keeps the platform above the surface, SciPy's bounded Powell search on every
   interval's target speed, started from the best of step 1, for at most ``max_evaluations`` runs.

A pose is *catchable* for that cable when the best motion found keeps the platform at or above the
surface (z = 0, ``surface_z_m``) with no tower tension above ``tension.max_N``. This is a lower bound
on what is possible: a motion the search did not find might do better, so an uncatchable case is
"none found", and its evidence is the best motion's lowest z. What the reduced model leaves out, and
what it was checked against, is on the docs' cable-break page: it is compared there with the
dynamic plant's quick stop (every winch holding, the all-zero motion here) at issue 25's twelve cases.

Units: m, s, N; frame {A} (origin at the pond's surface centre, z up). Offline (studies), not the
cycle path; compiled with numba where the JIT is on (controller/mechanics/kernels.py's switch), else
plain Python (some 100 times slower).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.mechanics import kernels
from controller.mechanics.kernels import span_jac
from controller.mechanics.model import RobotModel

SURFACE_Z_M = 0.0
TENSION_MARGIN_M = 10.0     # m of score per max_N of tension margin (Motion.score)
NEWTON_MAX = 12
FAILED_SCORE_M = -1.0e3      # a motion whose simulation failed: below every motion that ran

# simulate()'s out[] slots
O_LOWEST, O_T_LOWEST, O_PEAK, O_X, O_Y, O_Z, O_SPEED, O_STATUS, O_PEAK_CABLE = range(9)
N_OUT = 9
ST_OK, ST_GROUND, ST_NEWTON = 0, 1, 2
STATUS_NAMES = {ST_OK: "ok", ST_GROUND: "reached the pond bottom", ST_NEWTON: "catenary solve failed"}


def _simulate(A, L0, H0, V0, p0, vt, segment_s, v_max, a_max, reaction_s, horizon_s, dt, w, inv_EA, mass, g,
              ground_z, m_inertia, out):
    """One motion after the break on the reduced model (module docstring).

    A: (k, 3) the remaining cables' tower tops; L0, H0, V0: (k,) their unstretched lengths (m) and
    end-effector forces (N) at the break; p0: (3,) the pose; vt: (k, K) target winch speeds, m/s
    (negative reels in), of the K intervals of ``segment_s`` from ``reaction_s`` on. Writes
    ``out[O_*]``; returns nothing. Plain floats and loops (compiled by numba or run as Python)."""
    k = A.shape[0]
    K = vt.shape[1]
    L = np.empty(k)
    H = np.empty(k)
    V = np.empty(k)
    v = np.zeros(k)
    for i in range(k):
        L[i] = L0[i]
        H[i] = H0[i]
        V[i] = V0[i]
    px, py, pz = p0[0], p0[1], p0[2]
    vx = 0.0
    vy = 0.0
    vz = 0.0
    lowest = pz
    t_lowest = 0.0
    peak = 0.0
    peak_cable = -1.0
    status = ST_OK
    n_steps = int(horizon_s / dt + 0.5)
    dv = a_max * dt
    t = 0.0
    for step in range(n_steps):
        t = (step + 1) * dt
        # the winches: speed follows the target at the acceleration limit
        tr = t - reaction_s
        for i in range(k):
            target = 0.0
            if tr >= 0.0:
                j = int(tr / segment_s)
                if j < K:
                    target = vt[i, j]
                    if target > v_max:
                        target = v_max
                    elif target < -v_max:
                        target = -v_max
            d = target - v[i]
            if d > dv:
                d = dv
            elif d < -dv:
                d = -dv
            v[i] += d
            L[i] += v[i] * dt
        # the cables' forces: quasi-static elastic catenaries through (s, h), warm Newton on (H, V)
        fx = 0.0
        fy = 0.0
        fz = -mass * g
        for i in range(k):
            dx = A[i, 0] - px
            dy = A[i, 1] - py
            s = math.sqrt(dx * dx + dy * dy)
            h = A[i, 2] - pz
            Hi = H[i]
            Vi = V[i]
            ok = False
            for _ in range(NEWTON_MAX):
                ss, hh, sH, sV, sL, hH, hV, hL = span_jac(Hi, Vi, L[i], w, inv_EA)
                rs = ss - s
                rh = hh - h
                if abs(rs) < 1e-7 and abs(rh) < 1e-7:
                    ok = True
                    break
                det = sH * hV - sV * hH
                dH = -(hV * rs - sV * rh) / det
                dVv = -(-hH * rs + sH * rh) / det
                if dH < -0.8 * Hi:   # keep H > 0: a step that would cross zero goes 80 % of the way
                    f = -0.8 * Hi / dH
                    dH *= f
                    dVv *= f
                Hi += dH
                Vi += dVv
            if not ok:
                status = ST_NEWTON
                break
            H[i] = Hi
            V[i] = Vi
            fx += Hi * dx / s
            fy += Hi * dy / s
            fz += Vi
            vtop = Vi + w * L[i]
            tt = math.sqrt(Hi * Hi + vtop * vtop)
            if tt > peak:
                peak = tt
                peak_cable = float(i)
        if status != ST_OK:
            break
        vx += fx / m_inertia * dt
        vy += fy / m_inertia * dt
        vz += fz / m_inertia * dt
        px += vx * dt
        py += vy * dt
        pz += vz * dt
        if pz < lowest:
            lowest = pz
            t_lowest = t
        if pz <= ground_z:
            lowest = ground_z
            status = ST_GROUND
            break
    out[O_LOWEST] = lowest
    out[O_T_LOWEST] = t_lowest
    out[O_PEAK] = peak
    out[O_X] = px
    out[O_Y] = py
    out[O_Z] = pz
    out[O_SPEED] = math.sqrt(vx * vx + vy * vy + vz * vz)
    out[O_STATUS] = float(status)
    out[O_PEAK_CABLE] = peak_cable


_SIM: list = []


def simulator():
    """:func:`_simulate` compiled by numba (once per process), or the plain function with the JIT off."""
    if not _SIM:
        if kernels.compiled() is None:   # (compiling kernels registers span_jac as jitable)
            _SIM.append(_simulate)
        else:
            import numba

            _SIM.append(numba.njit(cache=False, fastmath=False, nogil=True)(_simulate))
    return _SIM[0]


@dataclass(frozen=True)
class Limits:
    """The drives' limits the motions keep to (m/s, m/s^2) and when they can start (s after the break)."""

    v_max: float
    a_max: float
    reaction_s: float = 0.02

    @classmethod
    def of(cls, robot: Any) -> "Limits":
        d = robot.raw.get("drive", {})
        return cls(float(d.get("max_speed_m_s", 1.0)), float(d.get("max_accel_m_s2", 2.0)))


@dataclass(frozen=True)
class SearchSettings:
    """The search's budget (module docstring). Defaults: 12 s after the break, 8 intervals of 0.5 s."""

    horizon_s: float = 12.0
    dt: float = 0.002
    segments: int = 8
    segment_s: float = 0.5
    durations_s: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    max_evaluations: int = 300
    surface_z_m: float = SURFACE_Z_M


@dataclass
class Motion:
    """One simulated motion: its target speeds (k, K), m/s, and what the platform did."""

    speeds_m_s: np.ndarray
    lowest_z_m: float
    lowest_after_s: float
    peak_tension_N: float
    peak_cable: int          # 1-based cable number, 0 when none
    end_m: tuple[float, float, float]
    end_speed_m_s: float
    status: str

    def score(self, max_N: float, surface_z: float, horizon_s: float) -> float:
        """What the search maximises, m: the smaller of two margins, the lowest z above the surface and
        the peak tension below ``max_N`` (10 m per max_N), so that a motion is a catch iff its score is
        >= 0. A motion that reaches the pond bottom scores 1 m or less below it, the later the better
        (a gradient for the search where every motion falls); one whose catenary solve failed, lowest."""
        if self.status == STATUS_NAMES[ST_NEWTON]:
            return FAILED_SCORE_M     # (its figures stop where the solve failed: they prove nothing)
        if self.status == STATUS_NAMES[ST_GROUND]:
            return self.lowest_z_m - surface_z - 1.0 + self.lowest_after_s / horizon_s
        m = self.lowest_z_m - surface_z
        if math.isfinite(max_N):
            m = min(m, TENSION_MARGIN_M * (1.0 - self.peak_tension_N / max_N))
        return m


@dataclass
class CatchResult:
    """Whether a break of ``cable`` at ``pose`` can be caught (status ``catchable``, ``uncatchable``
    or ``failed``: no equilibrium at the pose to start from), the best motion found and the
    all-hold motion (every winch stopped, the quick stop's), with the evaluations spent."""

    pose_m: tuple[float, float, float]
    cable: int
    status: str
    best: Motion | None
    hold: Motion | None
    evaluations: int
    limits: Limits
    detail: str = ""

    @property
    def catchable(self) -> bool:
        return self.status == "catchable"


class BreakSafety:
    """The reduced model of one robot after a break, and the search (module docstring). Build once per
    robot and limits; :meth:`catch` per (pose, cable)."""

    def __init__(self, model: RobotModel, limits: Limits, settings: SearchSettings = SearchSettings()) -> None:
        from controller.mechanics.ipk import make_ipk

        self.model = model
        self.limits = limits
        self.settings = settings
        self._ipk = make_ipk(model)
        self._sim = simulator()
        self._out = np.zeros(N_OUT)
        self._inv_EA = 0.0 if math.isinf(model.EA) else 1.0 / model.EA
        self._ground = model.ground_z if math.isfinite(model.ground_z) else -1e3
        self.m_inertia = model.mass

    def _run(self, st: dict, speeds: np.ndarray) -> Motion:
        s, lim = self.settings, self.limits
        self._sim(st["A"], st["L"], st["H"], st["V"], st["p"], speeds, s.segment_s, lim.v_max, lim.a_max,
                  lim.reaction_s, s.horizon_s, s.dt, self.model.w, self._inv_EA, self.model.mass, self.model.g,
                  self._ground, self.m_inertia, self._out)
        o = self._out
        pc = int(o[O_PEAK_CABLE])
        return Motion(speeds.copy(), float(o[O_LOWEST]), float(o[O_T_LOWEST]), float(o[O_PEAK]),
                      int(st["remaining"][pc]) + 1 if pc >= 0 else 0,
                      (float(o[O_X]), float(o[O_Y]), float(o[O_Z])), float(o[O_SPEED]),
                      STATUS_NAMES[int(o[O_STATUS])])

    def start(self, pose, cable: int) -> dict | None:
        """The state at the break: the platform at rest at ``pose`` on all cables (the consistent IPK),
        cable ``cable`` (1-based) then gone (0: none, a check of the model). None when the IPK finds no
        equilibrium there."""
        res = self._ipk.solve(np.asarray(pose, dtype=float))
        if not res.converged:
            return None
        rem = [i for i in range(self.model.n) if i != cable - 1]
        return {"A": np.ascontiguousarray(self.model.anchors[rem], dtype=float),
                "L": np.array(res.lengths_m[rem], dtype=float), "H": np.array(res.H_N[rem], dtype=float),
                "V": np.array(res.V_N[rem], dtype=float), "p": np.array(pose, dtype=float), "remaining": rem}

    def hold(self, pose, cable: int) -> Motion | None:
        """Every remaining winch stopped (the quick stop's motion) after a break of ``cable`` at ``pose``."""
        st = self.start(pose, cable)
        return None if st is None else self._run(st, np.zeros((self.model.n - 1, self.settings.segments)))

    def catch(self, pose, cable: int) -> CatchResult:
        """The best motion found after a break of ``cable`` (1-based) at ``pose`` (m, {A})."""
        s, lim, max_N = self.settings, self.limits, self.model.Tmax
        pose = tuple(float(v) for v in pose)
        st = self.start(pose, cable)
        if st is None:
            return CatchResult(pose, cable, "failed", None, None, 0, lim, "no equilibrium at the pose (IPK)")
        k = self.model.n - 1
        evals = 0

        def score(m: Motion) -> float:
            return m.score(max_N, s.surface_z_m, s.horizon_s)

        hold = self._run(st, np.zeros((k, s.segments)))
        evals += 1
        best = hold
        if self._ok(hold):
            # every winch holding already catches it: that is the answer (the search looks no further)
            return CatchResult(pose, cable, "catchable", hold, hold, evals, lim)
        # 1. the bang-bang motions: each cable reels in, holds or pays out at full speed for a duration
        for d in s.durations_s:
            n_on = max(1, min(s.segments, int(round(d / s.segment_s))))
            for signs in itertools.product((-1.0, 0.0, 1.0), repeat=k):
                if not any(signs):
                    continue
                sp = np.zeros((k, s.segments))
                sp[:, :n_on] = np.array(signs)[:, None] * lim.v_max
                m = self._run(st, sp)
                evals += 1
                if score(m) > score(best):
                    best = m
        # 2. where none keeps the platform above the surface: a bounded Powell search on every interval
        if not self._ok(best) and s.max_evaluations > 0:
            from scipy.optimize import minimize

            x0 = best.speeds_m_s.ravel() / lim.v_max
            found = [best]

            def f(x: np.ndarray) -> float:
                m = self._run(st, (np.clip(x, -1.0, 1.0) * lim.v_max).reshape(k, s.segments))
                if score(m) > score(found[0]):
                    found[0] = m
                return -score(m)

            r = minimize(f, x0, method="Powell", bounds=[(-1.0, 1.0)] * x0.size,
                         options={"maxfev": s.max_evaluations, "xtol": 1e-3, "ftol": 1e-4})
            evals += int(r.nfev)
            best = found[0]
        status = "catchable" if self._ok(best) else "uncatchable"
        return CatchResult(pose, cable, status, best, hold, evals, lim)

    def _ok(self, m: Motion) -> bool:
        return m.status == "ok" and m.score(self.model.Tmax, self.settings.surface_z_m, self.settings.horizon_s) >= 0.0
