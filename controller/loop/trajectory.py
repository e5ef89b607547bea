"""Trajectories of the end-effector: named paths, waypoint files, time parameterisation, feasibility.

A trajectory is a polyline of waypoints (frame {A}, m). Consecutive collinear segments are merged
into one *leg*; the end-effector stops only where the direction changes. Each leg is timed with a
trapezoidal speed profile (speed limit ``v_max`` m/s, acceleration limit ``a_max`` m/s^2; a
triangle when the leg is too short to reach ``v_max``), so speed and acceleration stay within their
limits everywhere and the motion is continuous in position and speed.

With a jerk limit ``j_max`` (m/s^3; the robot description's ``motion.max_jerk_m_s3``) each leg is
timed instead by ruckig (the online trajectory generator, used here offline: one rest-to-rest
1-DOF profile per leg along its arc length, computed once when the trajectory is built): the
acceleration is then continuous too (piecewise linear), so the inertial feed-forward m a has no
steps that would ring the platform's soft vertical mode. :meth:`Trajectory.accel_at` gives the
planned acceleration (m/s^2, frame {A}) for the feed-forward; with the trapezoid it is piecewise
constant (+-a_max along the leg, 0 at cruise).

Named paths: ``thesis`` (the thesis' 25-pose pick-and-place path) and ``sweep`` (a harvesting sweep
over most of the pond); anything else is a waypoint file (``.csv``: ``x,y,z`` per line, optional
header, ``#`` comments; ``.toml``: ``[[waypoint]] pose_m = [x, y, z]`` and optional top-level
``max_speed_m_s``, ``max_accel_m_s2``). A bad file raises :class:`InputError` naming the line.

Before anything moves, :func:`check_feasible` samples the path and runs the IPK at every sample:
outside the workspace box or the anchors' hull, an IPK that does not converge, or tensions outside
[Tmin, Tmax] -> :class:`InputError` naming the waypoint (or the segment) and the reason.
"""

from __future__ import annotations

import bisect
import csv
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from protocol.errors import InputError

from controller.loop.trajectories_data import SWEEP_POSES_M, THESIS_POSES_M

NAMED = {"thesis": THESIS_POSES_M, "sweep": SWEEP_POSES_M}

#: Default limits of the end-effector's path (m/s, m/s^2). The cable speed never exceeds the
#: effector's speed, so v_max below the drives' cable-speed limit (drive.max_speed_m_s, 1 m/s on the
#: thesis robot) keeps every winch inside its own. At 0.5 m/s and 0.5 m/s^2 the thesis path (12 m,
#: three legs) takes 27 s.
DEFAULT_V_MAX = 0.5
DEFAULT_A_MAX = 0.5


@dataclass(frozen=True)
class Leg:
    """One straight piece of the path, timed with a trapezoidal profile (or, with ``profile``, by
    ruckig's jerk-limited profile along its arc length: ``profile.at_time(tau)`` gives
    ([s], [ds/dt], [d2s/dt2]))."""

    t0: float          # start time, s
    p0: tuple[float, float, float]
    u: tuple[float, float, float]   # unit direction
    length: float      # m
    v_peak: float      # m/s (v_max, or less for a triangle)
    t_acc: float       # duration of the acceleration (and of the deceleration), s
    t_total: float     # s
    first_waypoint: int  # index (from 0) of the waypoint the leg starts at
    last_waypoint: int   # index of the waypoint it ends at
    profile: Any = None  # ruckig.Trajectory (1 DOF, arc length) of a jerk-limited leg, else None

    def distance(self, tau: float) -> float:
        """Arc length travelled ``tau`` s after the start of the leg."""
        if tau <= 0.0:
            return 0.0
        if tau >= self.t_total:
            return self.length
        if self.profile is not None:
            return min(max(self.profile.at_time(tau)[0][0], 0.0), self.length)
        a = self.v_peak / self.t_acc if self.t_acc > 0 else 0.0
        if tau < self.t_acc:
            return 0.5 * a * tau * tau
        t_dec = self.t_total - self.t_acc
        if tau <= t_dec:
            return 0.5 * a * self.t_acc * self.t_acc + self.v_peak * (tau - self.t_acc)
        r = self.t_total - tau
        return self.length - 0.5 * a * r * r

    def path_accel(self, tau: float) -> float:
        """Acceleration along the leg ``tau`` s after its start, m/s^2 (0 before and after)."""
        if tau <= 0.0 or tau >= self.t_total:
            return 0.0
        if self.profile is not None:
            return self.profile.at_time(tau)[2][0]
        a = self.v_peak / self.t_acc if self.t_acc > 0 else 0.0
        if tau < self.t_acc:
            return a
        if tau <= self.t_total - self.t_acc:
            return 0.0
        return -a


def _ruckig_leg(length: float, v_max: float, a_max: float, j_max: float):
    """ruckig's rest-to-rest jerk-limited profile over ``length`` (1 DOF): (profile, v_peak, t_acc, t_total).

    t_acc is the time to the peak speed (the first phase), for the report; the profile is exact."""
    from ruckig import InputParameter, Result, Ruckig, Trajectory as RTrajectory

    from controller.loop.ruckig_result import calculate

    inp = InputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [float(length)], [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [float(v_max)], [float(a_max)], [float(j_max)]
    prof = RTrajectory(1)
    res = calculate(Ruckig(1), inp, prof)
    if res not in (Result.Working, Result.Finished):
        raise InputError(f"ruckig could not time a leg of {length:.3f} m ({res})")
    t_total = float(prof.duration)
    # peak speed: sample the profile (computed once per leg at start-up)
    n = 200
    v_peak, t_acc = 0.0, 0.0
    for k in range(n + 1):
        t = t_total * k / n
        v = prof.at_time(t)[1][0]
        if v > v_peak:
            v_peak, t_acc = v, t
    return prof, v_peak, t_acc, t_total


def _time_leg(length: float, v_max: float, a_max: float) -> tuple[float, float, float]:
    """(v_peak, t_acc, t_total) of a rest-to-rest trapezoid over ``length``."""
    if length <= 0.0:
        return 0.0, 0.0, 0.0
    d_acc = v_max * v_max / a_max
    if length >= d_acc:  # reaches v_max
        t_acc = v_max / a_max
        return v_max, t_acc, 2.0 * t_acc + (length - d_acc) / v_max
    v_peak = math.sqrt(length * a_max)
    t_acc = v_peak / a_max
    return v_peak, t_acc, 2.0 * t_acc


class Trajectory:
    """A timed path through waypoints; :meth:`pose_at` is allocation-free when given ``out``."""

    def __init__(self, name: str, waypoints: Sequence[Sequence[float]], v_max: float = DEFAULT_V_MAX,
                 a_max: float = DEFAULT_A_MAX, source: str | None = None, j_max: float | None = None) -> None:
        wp = np.asarray(waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[1] != 3 or len(wp) < 1:
            raise InputError(f"trajectory {name}: needs at least one waypoint of 3 coordinates")
        if not np.all(np.isfinite(wp)):
            bad = int(np.nonzero(~np.all(np.isfinite(wp), axis=1))[0][0])
            raise InputError(f"trajectory {name}: waypoint {bad + 1} is not finite")
        if not (v_max > 0 and a_max > 0 and math.isfinite(v_max) and math.isfinite(a_max)):
            raise InputError(f"trajectory {name}: speed and acceleration limits must be positive and finite")
        self.name = name
        self.source = source or name
        self.waypoints = wp
        if j_max is not None and not (j_max > 0):
            raise InputError(f"trajectory {name}: the jerk limit must be positive (or inf for none)")
        self.v_max = float(v_max)
        self.a_max = float(a_max)
        # None or inf: the trapezoid (acceleration steps); finite: ruckig's jerk-limited legs.
        self.j_max = None if j_max is None or math.isinf(j_max) else float(j_max)
        self.legs: list[Leg] = []
        t = 0.0
        i = 0
        n = len(wp)
        while i < n - 1:
            j = i + 1
            while j < n and np.linalg.norm(wp[j] - wp[i]) < 1e-12:
                j += 1  # repeated waypoint: skip it
            if j >= n:
                break
            d = wp[j] - wp[i]
            u = d / np.linalg.norm(d)
            # Merge following segments that keep the direction (collinear, same sense).
            k = j
            while k + 1 < n:
                e = wp[k + 1] - wp[k]
                ne = np.linalg.norm(e)
                if ne < 1e-12:
                    k += 1
                    continue
                if np.linalg.norm(np.cross(u, e / ne)) < 1e-9 and float(np.dot(u, e)) > 0:
                    k += 1
                else:
                    break
            length = float(np.linalg.norm(wp[k] - wp[i]))
            prof = None
            if self.j_max is not None:
                prof, v_peak, t_acc, t_total = _ruckig_leg(length, self.v_max, self.a_max, self.j_max)
            else:
                v_peak, t_acc, t_total = _time_leg(length, self.v_max, self.a_max)
            self.legs.append(Leg(t, tuple(wp[i]), tuple(u), length, v_peak, t_acc, t_total, i, k, prof))  # type: ignore[arg-type]
            t += t_total
            i = k
        self.duration_s = t
        self._starts = [leg.t0 for leg in self.legs]
        self._end = tuple(float(v) for v in wp[-1])

    @property
    def length_m(self) -> float:
        return sum(leg.length for leg in self.legs)

    def pose_at(self, t: float, out: list[float] | np.ndarray | None = None):
        """Desired pose at ``t`` s from the start (holds the first / last waypoint outside)."""
        if out is None:
            out = [0.0, 0.0, 0.0]
        if not self.legs or t >= self.duration_s:
            out[0], out[1], out[2] = self._end
            return out
        k = bisect.bisect_right(self._starts, t) - 1
        if k < 0:
            k = 0
        leg = self.legs[k]
        s = leg.distance(t - leg.t0)
        p0, u = leg.p0, leg.u
        out[0] = p0[0] + s * u[0]
        out[1] = p0[1] + s * u[1]
        out[2] = p0[2] + s * u[2]
        return out

    def accel_at(self, t: float, out: list[float] | np.ndarray | None = None):
        """Planned acceleration at ``t`` s from the start, m/s^2, frame {A} (0 outside the motion)."""
        if out is None:
            out = [0.0, 0.0, 0.0]
        if not self.legs or t <= 0.0 or t >= self.duration_s:
            out[0] = out[1] = out[2] = 0.0
            return out
        k = bisect.bisect_right(self._starts, t) - 1
        if k < 0:
            k = 0
        leg = self.legs[k]
        a = leg.path_accel(t - leg.t0)
        u = leg.u
        out[0], out[1], out[2] = a * u[0], a * u[1], a * u[2]
        return out

    def velocity_at(self, t: float, out: list[float] | np.ndarray | None = None):
        """Planned velocity at ``t`` s from the start, m/s, frame {A} (0 outside the motion)."""
        if out is None:
            out = [0.0, 0.0, 0.0]
        v = self.speed_at(t)
        if v == 0.0:
            out[0] = out[1] = out[2] = 0.0
            return out
        k = max(0, bisect.bisect_right(self._starts, t) - 1)
        u = self.legs[k].u
        out[0], out[1], out[2] = v * u[0], v * u[1], v * u[2]
        return out

    def speed_at(self, t: float) -> float:
        """Path speed at ``t``, m/s (for tests and reports)."""
        if not self.legs or t <= 0 or t >= self.duration_s:
            return 0.0
        k = max(0, bisect.bisect_right(self._starts, t) - 1)
        leg = self.legs[k]
        tau = t - leg.t0
        if leg.profile is not None:
            return max(0.0, leg.profile.at_time(tau)[1][0]) if tau < leg.t_total else 0.0
        a = leg.v_peak / leg.t_acc if leg.t_acc > 0 else 0.0
        if tau < leg.t_acc:
            return a * tau
        if tau <= leg.t_total - leg.t_acc:
            return leg.v_peak
        return max(0.0, a * (leg.t_total - tau))

    def with_start(self, start_pose: Sequence[float]) -> "Trajectory":
        """This path preceded by a move from ``start_pose`` (the estimated pose) to its first waypoint."""
        wp = np.vstack([np.asarray(start_pose, dtype=float)[None, :], self.waypoints])
        t = Trajectory(self.name, wp, self.v_max, self.a_max, self.source, self.j_max)
        t.start_move = True  # waypoint 0 is the start pose; the path's own waypoints are 1..N
        return t

    start_move = False

    def start_move_only(self, start_pose: Sequence[float]) -> "Trajectory":
        """Only the move from ``start_pose`` to this path's first waypoint (labelled as in
        :meth:`with_start`): what remains to check once the path itself has been checked."""
        wp = np.vstack([np.asarray(start_pose, dtype=float)[None, :], self.waypoints[:1]])
        t = Trajectory(self.name, wp, self.v_max, self.a_max, self.source, self.j_max)
        t.start_move = True
        return t

    def waypoint_label(self, i: int) -> str:
        """The waypoint's name as a user knows it (1-based, in the file or named path)."""
        if self.start_move:
            return "the start pose" if i == 0 else f"waypoint {i}"
        return f"waypoint {i + 1}"

    def samples(self, step_m: float = 0.25):
        """Poses along the path every ``step_m`` and at every waypoint: yields (pose, label)."""
        for w, p in enumerate(self.waypoints):
            yield p, f"{self.waypoint_label(w)} {tuple(round(float(v), 4) for v in p)}"
        for leg in self.legs:
            n = max(1, int(math.ceil(leg.length / step_m)))
            for m in range(1, n):
                s = leg.length * m / n
                p = np.asarray(leg.p0) + s * np.asarray(leg.u)
                yield p, (f"the segment from {self.waypoint_label(leg.first_waypoint)} to "
                          f"{self.waypoint_label(leg.last_waypoint)} at {tuple(round(float(v), 3) for v in p)}")


def _parse_csv(path: Path) -> list[tuple[float, float, float]]:
    out: list[tuple[float, float, float]] = []
    with open(path, newline="") as f:
        for lineno, row in enumerate(csv.reader(f), start=1):
            cells = [c.strip() for c in row]
            if not cells or all(c == "" for c in cells) or cells[0].startswith("#"):
                continue
            if lineno == 1 and [c.lower() for c in cells[:3]] == ["x", "y", "z"]:
                continue  # header
            if len(cells) != 3:
                raise InputError(f"trajectory {path}: line {lineno}: expected 3 values x,y,z, got {len(cells)}")
            try:
                vals = tuple(float(c) for c in cells)
            except ValueError:
                raise InputError(f"trajectory {path}: line {lineno}: not a number in {','.join(cells)!r}") from None
            if not all(math.isfinite(v) for v in vals):
                raise InputError(f"trajectory {path}: line {lineno}: coordinates must be finite")
            out.append(vals)  # type: ignore[arg-type]
    return out


def _parse_toml(path: Path) -> tuple[list[tuple[float, float, float]], dict[str, float]]:
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"trajectory {path}: invalid TOML: {exc}") from None
    unknown = set(data) - {"waypoint", "max_speed_m_s", "max_accel_m_s2", "name"}
    if unknown:
        raise InputError(f"trajectory {path}: unknown key {sorted(unknown)[0]!r}")
    wps = data.get("waypoint")
    if not isinstance(wps, list):
        raise InputError(f"trajectory {path}: needs [[waypoint]] tables with pose_m = [x, y, z]")
    out = []
    for i, w in enumerate(wps, start=1):
        p = w.get("pose_m") if isinstance(w, dict) else None
        if (not isinstance(p, list) or len(p) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)):
            raise InputError(f"trajectory {path}: waypoint {i}: pose_m must be [x, y, z] numbers")
        if not all(math.isfinite(float(v)) for v in p):
            raise InputError(f"trajectory {path}: waypoint {i}: coordinates must be finite")
        out.append(tuple(float(v) for v in p))
    limits = {}
    for k in ("max_speed_m_s", "max_accel_m_s2"):
        if k in data:
            v = data[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0 and math.isfinite(v)):
                raise InputError(f"trajectory {path}: {k} must be a positive number")
            limits[k] = float(v)
    return out, limits  # type: ignore[return-value]


def load_trajectory(spec: str, v_max: float = DEFAULT_V_MAX, a_max: float = DEFAULT_A_MAX,
                    j_max: float | None = None) -> Trajectory:
    """A named path (``thesis``, ``sweep``) or a waypoint file (``.csv`` or ``.toml``); ``j_max``
    (m/s^3, None or inf: none) times its legs jerk-limited with ruckig."""
    if spec in NAMED:
        return Trajectory(spec, NAMED[spec], v_max, a_max, j_max=j_max)
    path = Path(spec)
    if not path.is_file():
        raise InputError(f"--trajectory {spec}: neither a named path ({', '.join(NAMED)}) nor a readable file")
    limits: dict[str, float] = {}
    try:
        if path.suffix.lower() == ".toml":
            wps, limits = _parse_toml(path)
        else:
            wps = _parse_csv(path)
    except OSError as exc:
        raise InputError(f"trajectory {path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise InputError(f"trajectory {path}: not a text file") from None
    if not wps:
        raise InputError(f"trajectory {path}: has no waypoints")
    return Trajectory(path.stem, wps, limits.get("max_speed_m_s", v_max), limits.get("max_accel_m_s2", a_max),
                      source=str(path), j_max=j_max)


PoseCheck = Callable[[np.ndarray], "str | None"]


def ipk_pose_check(ipk: Any, model: Any, tol_N: float = 1e-3) -> PoseCheck:
    """A pose check from the IPK: geometry (workspace box, anchor hull), convergence, tension bounds.

    ``ipk.solve(pose, warm)`` returns a result with ``converged``, ``status``, ``tensions_N`` (the
    largest tension along each cable) and ``lengths_m``. Returns None for a feasible pose, else why not.
    """
    box = getattr(model, "workspace", None)
    tmin, tmax = float(model.Tmin), float(model.Tmax)
    state: dict[str, Any] = {"warm": None}

    def check(pose: np.ndarray) -> str | None:
        if box is not None:
            for axis, v, (lo, hi) in zip("xyz", pose, box):
                if not lo <= v <= hi:
                    return f"{axis} = {v:.3f} m lies outside the workspace [{lo}, {hi}]"
        why = model.pose_problem(pose)
        if why:
            return why
        try:
            res = ipk.solve(np.asarray(pose, dtype=float), state["warm"])
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            return f"the IPK fails: {exc}"
        if not res.converged:
            return f"the IPK does not converge (status {res.status})"
        T = np.asarray(res.tensions_N, dtype=float)
        if not np.all(np.isfinite(T)):
            return "the IPK gives non-finite tensions"
        lo_i = int(np.argmin(T))
        hi_i = int(np.argmax(T))
        if T[lo_i] < tmin - tol_N:
            return f"cable {lo_i + 1} tension {T[lo_i]:.1f} N is below tension.min_N {tmin:.1f} N"
        if T[hi_i] > tmax + tol_N:
            return f"cable {hi_i + 1} tension {T[hi_i]:.1f} N exceeds tension.max_N {tmax:.1f} N"
        state["warm"] = res
        return None

    return check


def check_feasible(traj: Trajectory, pose_check: PoseCheck, step_m: float = 0.25) -> int:
    """Refuse (InputError naming the waypoint and the reason) a path with an infeasible sample.

    Returns the number of poses checked.
    """
    n = 0
    for pose, label in traj.samples(step_m):
        why = pose_check(np.asarray(pose, dtype=float))
        n += 1
        if why:
            raise InputError(f"trajectory {traj.source}: {label} is infeasible: {why}")
    return n
