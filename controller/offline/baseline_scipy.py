"""The thesis method as the thesis ran it: SciPy ``linprog`` for the tensions, SciPy ``fsolve`` per cable.

This is the baseline of the speed-up figure of ``cablebot bench`` and an independent recomputation of
the thesis' tables for ``cablebot study`` and its tests. It is deliberately written the way an offline
script would be (SciPy calls, fresh arrays every call), not the way the cycle path is written.

The method (Sridhar 2015, ../shared/spec/mechanics.md, "Thesis sag model"):

1. Straight-line statics: wrench matrix A (3 x n) with columns (P_i - p)/Le_i; the tensions T minimise
   sum(T) subject to A T = (0, 0, m g) - F and Tmin <= T <= Tmax (``linprog``). At symmetric poses the
   LP has a whole face of optima; the thesis printed the central one (MATLAB's interior point), so the
   tie is broken toward the least 2-norm point of the optimal face (see :func:`allocate_lp`).
2. Per cable, in the cable's vertical plane (origin at the tower top, x toward the end-effector,
   x_end = horizontal span, z_end = p_z - P_z < 0, and the thesis' g = -9.81 < 0), solve
   F1 = F2 = F3 = 0 in (Tx, Tz, L) with ``fsolve``; L is the "sag" cable length.

Two initial guesses are offered: the thesis code's (10, -10, Le) -- from which MINPACK can land on a
wrong branch -- and (T x_end/Le, T z_end/Le, Le), the straight-line force, which converges to the
thesis' printed values. Both are timed by ``cablebot bench``.

Units: SI (m, N, kg); frame {A} (origin at the pond surface centre, z up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.optimize import fsolve, linprog

from protocol.robot import RobotDescription

GUESS_THESIS_CODE = "thesis_code"  # (10, -10, Le), as the thesis' MATLAB code starts fsolve
GUESS_STRAIGHT_FORCE = "straight_force"  # (T x_end/Le, T z_end/Le, Le)
GUESSES = (GUESS_THESIS_CODE, GUESS_STRAIGHT_FORCE)


@dataclass(frozen=True)
class ThesisParams:
    """What the thesis method needs of a robot: anchors (n x 3, m), mass (kg), g (m/s^2, > 0),
    linear density rho_L (kg/m), tension bounds (N), external force (N, frame {A})."""

    anchors: np.ndarray
    mass: float
    gravity: float
    linear_density: float
    tension_min: float
    tension_max: float
    external_force: np.ndarray

    @classmethod
    def from_robot(cls, robot: RobotDescription) -> "ThesisParams":
        return cls(
            anchors=np.array(robot.anchors, dtype=float),
            mass=robot.mass,
            gravity=robot.gravity,
            linear_density=robot.linear_density,
            tension_min=robot.tension_min,
            tension_max=robot.tension_max,
            external_force=np.array(robot.external_force, dtype=float),
        )


@dataclass
class CableSolve:
    """One cable's fsolve: the solution (Tx, Tz, L) in N, N, m; MINPACK's status and evaluations."""

    tx_N: float
    tz_N: float
    length_m: float
    converged: bool
    ier: int
    nfev: int
    residual: float  # max |F_k| at the solution (m for F1, F2; N for F3)
    message: str


@dataclass
class ThesisResult:
    """The thesis method at one pose.

    ``lengths_m`` are the thesis' sag lengths L, ``straight_lengths_m`` Le, ``tensions_N`` the LP (or
    PI) tensions; ``D_mm`` = (L - Le) in mm and ``ER_percent`` = D/L*100 as in Tables 3-4; ``nfev``
    per cable is MINPACK's count of function evaluations (SciPy's fsolve reports no iteration count;
    MATLAB's fsolve iteration counts of the thesis are the comparable figure only in order of
    magnitude). ``lp_status`` is linprog's status (0 = optimal)."""

    pose_m: np.ndarray
    straight_lengths_m: np.ndarray
    lengths_m: np.ndarray
    tensions_N: np.ndarray
    cables: list[CableSolve] = field(default_factory=list)
    lp_status: int = 0
    guess: str = GUESS_STRAIGHT_FORCE

    @property
    def D_mm(self) -> np.ndarray:
        return (self.lengths_m - self.straight_lengths_m) * 1e3

    @property
    def ER_percent(self) -> np.ndarray:
        return (self.lengths_m - self.straight_lengths_m) / self.lengths_m * 100.0

    @property
    def nfev(self) -> list[int]:
        return [c.nfev for c in self.cables]

    @property
    def converged(self) -> bool:
        return self.lp_status == 0 and all(c.converged for c in self.cables)


def wrench_matrix(params: ThesisParams, pose: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Straight-line wrench matrix A (3 x n, unit vectors from the pose to the anchors) and Le (m)."""
    d = params.anchors - np.asarray(pose, dtype=float)[None, :]
    le = np.sqrt((d * d).sum(axis=1))
    return (d / le[:, None]).T, le


def allocate_lp(params: ThesisParams, a: np.ndarray) -> tuple[np.ndarray, int]:
    """Tensions minimising sum(T) s.t. A T = (0, 0, m g) - F, Tmin <= T <= Tmax (``linprog``, HiGHS).

    Ties: the LP's optimal face is {T_p + lambda n} cut by the bounds and by sum(T) = optimum, with n
    spanning the null space of A. When the objective is constant along n (sum(n) ~ 0, symmetric poses)
    the face is a segment and the point of least 2-norm on it is taken -- the central solution the
    thesis printed (MATLAB's interior point), deterministic and symmetric. Returns (T, linprog status).
    """
    n = a.shape[1]
    b = np.array([0.0, 0.0, params.mass * params.gravity]) - params.external_force
    ub = None if math.isinf(params.tension_max) else params.tension_max
    res = linprog(np.ones(n), A_eq=a, b_eq=b, bounds=[(params.tension_min, ub)] * n, method="highs")
    if res.status != 0:
        return np.full(n, np.nan), int(res.status)
    t = np.asarray(res.x, dtype=float)
    if n - a.shape[0] == 1:
        null = np.linalg.svd(a)[2][-1]
        s = null.sum()
        if abs(s) < 1e-9 * np.abs(null).sum():
            # Objective flat along the null direction: the whole feasible segment is optimal.
            lo, hi = -math.inf, math.inf
            tmax = params.tension_max
            for ti, ni in zip(t, null):
                if abs(ni) < 1e-15:
                    continue
                a1, a2 = (params.tension_min - ti) / ni, (tmax - ti) / ni
                lo, hi = max(lo, min(a1, a2)), min(hi, max(a1, a2))
            lam = -float(t @ null) / float(null @ null)  # least 2-norm along the line
            lam = min(max(lam, lo), hi)
            t = t + lam * null
    return t, 0


def allocate_pi(params: ThesisParams, a: np.ndarray) -> np.ndarray:
    """The thesis' PI tensions: T = pinv(A) b (minimum 2-norm, bounds ignored)."""
    b = np.array([0.0, 0.0, params.mass * params.gravity]) - params.external_force
    return np.linalg.pinv(a) @ b


def _equations(x: np.ndarray, t: float, x_end: float, z_end: float, wg: float) -> list[float]:
    """F1, F2, F3 of the thesis (its code's signs); wg = rho_L * g with the thesis' g < 0."""
    tx, tz, length = x
    f1 = tx / wg * (math.asinh(tz / tx) - math.asinh((tz - wg * length) / tx)) - x_end
    f2 = (t - math.sqrt(tx * tx + (tz - wg * length) ** 2)) / wg - z_end
    f3 = math.sqrt(tx * tx + tz * tz) - t
    return [f1, f2, f3]


def solve_cable(
    params: ThesisParams, anchor: np.ndarray, pose: np.ndarray, tension: float, guess: str = GUESS_STRAIGHT_FORCE
) -> CableSolve:
    """fsolve one cable's (Tx, Tz, L) for the allocated tension magnitude (N) at the tower end."""
    z_end = float(pose[2] - anchor[2])
    le = float(np.linalg.norm(anchor - pose))
    x_end = math.sqrt(max(le * le - z_end * z_end, 0.0))
    wg = -params.linear_density * params.gravity  # the thesis writes g = -9.81
    if guess == GUESS_THESIS_CODE:
        x0 = np.array([10.0, -10.0, le])
    elif guess == GUESS_STRAIGHT_FORCE:
        x0 = np.array([tension * x_end / le, tension * z_end / le, le])
    else:
        raise ValueError(f"unknown initial guess {guess!r}; expected one of {GUESSES}")
    with np.errstate(all="ignore"):
        try:
            sol, info, ier, msg = fsolve(_equations, x0, args=(tension, x_end, z_end, wg), full_output=True)
            res = float(np.max(np.abs(info["fvec"])))
        except (ValueError, ZeroDivisionError, OverflowError) as exc:  # math domain errors on a bad branch
            return CableSolve(math.nan, math.nan, math.nan, False, -1, 0, math.inf, str(exc))
    ok = ier == 1 and math.isfinite(res) and res < 1e-6 * max(1.0, tension)
    return CableSolve(float(sol[0]), float(sol[1]), float(sol[2]), ok, int(ier), int(info["nfev"]), res, str(msg))


def thesis_ipk(
    params: ThesisParams, pose: Sequence[float], allocator: str = "lp", guess: str = GUESS_STRAIGHT_FORCE
) -> ThesisResult:
    """The thesis method at one pose: LP (or PI) tensions, then fsolve per cable. See module doc."""
    p = np.asarray(pose, dtype=float)
    a, le = wrench_matrix(params, p)
    if allocator == "lp":
        t, status = allocate_lp(params, a)
    elif allocator == "pi":
        t, status = allocate_pi(params, a), 0
    else:
        raise ValueError(f"unknown allocator {allocator!r}; the thesis used 'lp' or 'pi'")
    cables = [solve_cable(params, params.anchors[i], p, float(t[i]), guess) for i in range(len(le))] if status == 0 else []
    lengths = np.array([c.length_m for c in cables]) if cables else np.full(len(le), np.nan)
    return ThesisResult(p, le, lengths, t, cables, status, guess)
