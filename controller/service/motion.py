"""Online, jerk-limited motion from the current state (ruckig), as the cycle's trajectory.

:class:`OnlineMotion` is what the service hands the running cycle in place of a fixed path: it has
the trajectory interface the cycle reads (``pose_at``, ``velocity_at``, ``accel_at`` at trajectory
time t, s, frame {A}) and is changed once per cycle at most, by the loop thread, through
:meth:`goto_path`, :meth:`jog`, :meth:`pause`, :meth:`resume`, :meth:`stop` and :meth:`hold`. Each
change computes a new ruckig profile from the motion's own state *now* (position, velocity,
acceleration at the cycle's t), as ruckig's online mode does, so the commanded pose stays continuous
in position, velocity and acceleration whatever the command and whenever it comes.

- a path (``goto`` is a path of one leg from where the robot is): its legs (straight pieces, rest at
  each corner, :class:`controller.loop.trajectory.Trajectory`'s legs) are followed by a 1-DOF path
  parameter s along each leg, position control to the leg's length;
- ``pause`` / ``stop``: velocity control of s to 0 (jerk-limited, on the path); ``resume``: position
  control from there to the leg's end;
- ``jog``: 3-DOF velocity control of the pose to the operator's velocity; it holds for
  :data:`JOG_HOLD_S` after the last request, then velocity control to 0. A jog whose stopping point
  (at the acceleration limit) would leave the workspace box is brought to rest.

Limits: ``v_max`` (m/s), ``a_max`` (m/s^2), ``j_max`` (m/s^3; the description's
``motion.max_jerk_m_s3``, which keeps the platform's soft vertical mode quiet). Computing a profile
costs ~5-20 us (ruckig), sampling it ~1 us: nothing here allocates arrays or blocks.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

from ruckig import ControlInterface, InputParameter, Result, Ruckig, Trajectory as RTrajectory

from controller.loop.ruckig_result import calculate

#: A jog holds its velocity this long after its last request, s (cli.md).
JOG_HOLD_S = 0.3
#: The jerk limit when the description has none, m/s^3.
DEFAULT_J_MAX = 0.5

HOLD, PATH, PAUSING, PAUSED, STOPPING, JOG, JOG_STOPPING = (
    "hold", "path", "pausing", "paused", "stopping", "jog", "jog-stopping")

_OK = (Result.Working, Result.Finished)


class MotionError(RuntimeError):
    """ruckig could not compute a profile (its Result in the message)."""


class _Axis1:
    """A 1-DOF ruckig profile of the path parameter s (m along a leg), from time t0."""

    def __init__(self) -> None:
        self.inp = InputParameter(1)
        self.traj = RTrajectory(1)
        self.otg = Ruckig(1)
        self.t0 = 0.0

    def plan(self, t0: float, s: float, ds: float, dds: float, v: float, a: float, j: float,
             target: float | None) -> None:
        inp = self.inp
        inp.current_position, inp.current_velocity, inp.current_acceleration = [s], [ds], [dds]
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v], [a], [j]
        if target is None:  # velocity control to rest
            inp.control_interface = ControlInterface.Velocity
            inp.target_velocity, inp.target_acceleration = [0.0], [0.0]
        else:
            inp.control_interface = ControlInterface.Position
            inp.target_position, inp.target_velocity, inp.target_acceleration = [target], [0.0], [0.0]
        res = calculate(self.otg, inp, self.traj)
        if res not in _OK:
            raise MotionError(f"ruckig: {res}")
        self.t0 = t0

    def at(self, t: float) -> tuple[float, float, float]:
        tau = t - self.t0
        d = self.traj.duration
        if tau >= d:
            p, v, a = self.traj.at_time(d)
            if self.inp.control_interface == ControlInterface.Velocity or v[0] == 0.0:
                return p[0], 0.0, 0.0
            return p[0], v[0], a[0]
        p, v, a = self.traj.at_time(max(tau, 0.0))
        return p[0], v[0], a[0]

    def done(self, t: float) -> bool:
        return t - self.t0 >= self.traj.duration


class OnlineMotion:
    """The service's motion, as the cycle's trajectory (see the module docstring)."""

    source = "online (cablebot serve)"
    start_move = False
    duration_s = math.inf      # the cycle's run never ends on its own: the service ends it
    legs: list = []            # (CapacityTable: the pose held now is the one sample)

    def __init__(self, pose: Sequence[float], v_max: float, a_max: float, j_max: float | None,
                 workspace: Sequence[Sequence[float]] | None = None) -> None:
        self.v_max = float(v_max)
        self.a_max = float(a_max)
        self.j_max = float(j_max) if j_max is not None and math.isfinite(j_max) else DEFAULT_J_MAX
        self.box = [tuple(map(float, b)) for b in workspace] if workspace is not None else None
        self.mode = HOLD
        self.hold_pose = [float(v) for v in pose]
        self.s1 = _Axis1()
        self.leg = 0
        self.legs_xyz: list[tuple[tuple[float, float, float], tuple[float, float, float], float]] = []
        self.total_m = 0.0
        self.done_m = 0.0          # length of the legs finished, m
        self.speed = self.v_max
        # jog: 3 DOF
        self.inp3 = InputParameter(3)
        self.traj3 = RTrajectory(3)
        self.otg3 = Ruckig(3)
        self.t3 = 0.0
        self.jog_until = -math.inf
        self._jog_v = [0.0, 0.0, 0.0]
        self.t_last = 0.0
        self._p = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._a = [0.0, 0.0, 0.0]

    # ---- the trajectory interface of the cycle --------------------------------------------------------
    def _state(self, t: float, p: list, v: list, a: list) -> None:
        m = self.mode
        if m == HOLD:
            hp = self.hold_pose
            p[0], p[1], p[2] = hp
            v[0] = v[1] = v[2] = a[0] = a[1] = a[2] = 0.0
        elif m in (JOG, JOG_STOPPING):
            tau = t - self.t3
            d = self.traj3.duration
            if tau >= d and m == JOG_STOPPING:
                pp, _vv, _aa = self.traj3.at_time(d)
                p[0], p[1], p[2] = pp
                v[0] = v[1] = v[2] = a[0] = a[1] = a[2] = 0.0
                return
            pp, vv, aa = self.traj3.at_time(max(tau, 0.0))  # (beyond: at the jog's velocity)
            p[0], p[1], p[2] = pp
            v[0], v[1], v[2] = vv
            if tau >= d:
                a[0] = a[1] = a[2] = 0.0
            else:
                a[0], a[1], a[2] = aa
        else:
            s, ds, dds = self.s1.at(t)
            p0, u, _L = self.legs_xyz[self.leg]
            for k in range(3):
                p[k] = p0[k] + s * u[k]
                v[k] = ds * u[k]
                a[k] = dds * u[k]

    def pose_at(self, t: float, out: Any = None):
        out = [0.0, 0.0, 0.0] if out is None else out
        self._state(t, out, self._v, self._a)
        return out

    def velocity_at(self, t: float, out: Any = None):
        out = [0.0, 0.0, 0.0] if out is None else out
        self._state(t, self._p, out, self._a)
        return out

    def accel_at(self, t: float, out: Any = None):
        out = [0.0, 0.0, 0.0] if out is None else out
        self._state(t, self._p, self._v, out)
        return out

    # (what the runner asks of a trajectory before the run)
    def waypoint_label(self, i: int) -> str:
        return "the pose held at the start"

    def samples(self, step_m: float = 0.25):
        yield list(self.hold_pose), f"the pose held {tuple(round(v, 4) for v in self.hold_pose)}"

    def with_start(self, start_pose: Sequence[float]) -> "OnlineMotion":
        self.hold(start_pose)
        return self

    def start_move_only(self, start_pose: Sequence[float]) -> "OnlineMotion":
        return self.with_start(start_pose)

    # ---- changes (the loop thread, once per cycle at most) ----------------------------------------------
    def state_at(self, t: float) -> tuple[list[float], list[float], list[float]]:
        p, v, a = [0.0] * 3, [0.0] * 3, [0.0] * 3
        self._state(t, p, v, a)
        return p, v, a

    def hold(self, pose: Sequence[float]) -> None:
        """Hold ``pose`` (at rest there: after a reference, a reset, a finished job)."""
        self.hold_pose = [float(v) for v in pose]
        self.mode = HOLD

    def goto_path(self, t: float, legs: Sequence[Any], speed: float | None = None) -> None:
        """Follow ``legs`` (objects with ``p0``, ``u``, ``length``, m) from rest at the first one's start."""
        if self.mode != HOLD:
            raise MotionError(f"a path starts from rest, the motion is {self.mode}")
        self.legs_xyz = [(tuple(map(float, lg.p0)), tuple(map(float, lg.u)), float(lg.length)) for lg in legs
                         if lg.length > 0.0]
        if not self.legs_xyz:
            return  # already there
        self.speed = min(self.v_max, float(speed)) if speed else self.v_max
        self.total_m = sum(L for _p, _u, L in self.legs_xyz)
        self.done_m = 0.0
        self.leg = 0
        self.s1.plan(t, 0.0, 0.0, 0.0, self.speed, self.a_max, self.j_max, self.legs_xyz[0][2])
        self.mode = PATH

    def _to_rest(self, t: float) -> None:
        """s to rest from its state now: velocity control to 0; should that end past the leg's end
        (the corner: beyond it the line leaves the path; the time-optimal stop of a state on the
        position profile does not, so this only guards the rounding), position control to the end."""
        s, ds, dds = self.s1.at(t)
        self.s1.plan(t, s, ds, dds, self.speed, self.a_max, self.j_max, None)
        L = self.legs_xyz[self.leg][2]
        if self.s1.at(t + self.s1.traj.duration)[0] > L:
            self.s1.plan(t, s, ds, dds, self.speed, self.a_max, self.j_max, L)

    def pause(self, t: float) -> bool:
        """Come to rest on the path (velocity control of s to 0); False when not on a path."""
        if self.mode != PATH:
            return False
        self._to_rest(t)
        self.mode = PAUSING
        return True

    def resume(self, t: float) -> bool:
        """From the rest on the path, on to the leg's end; False when not paused."""
        if self.mode not in (PAUSING, PAUSED):
            return False
        s, ds, dds = self.s1.at(t)
        self.s1.plan(t, s, ds, dds, self.speed, self.a_max, self.j_max, self.legs_xyz[self.leg][2])
        self.mode = PATH
        return True

    def stop(self, t: float) -> None:
        """Come to rest (on the path, or from a jog), then :meth:`update` reports the rest."""
        if self.mode in (PATH, PAUSING, PAUSED):
            self._to_rest(t)
            self.mode = STOPPING
        elif self.mode in (JOG, JOG_STOPPING):
            self._jog_plan(t, (0.0, 0.0, 0.0))
            self.mode = JOG_STOPPING

    def jog(self, t: float, velocity: Sequence[float]) -> None:
        """Move at ``velocity`` (m/s, its norm at most v_max) until ``t + JOG_HOLD_S`` unless renewed."""
        if self.mode not in (HOLD, JOG, JOG_STOPPING):
            raise MotionError(f"a jog starts from rest or a jog, the motion is {self.mode}")
        v = [float(x) for x in velocity]
        n = math.sqrt(sum(x * x for x in v))
        if n > self.v_max:
            v = [x * self.v_max / n for x in v]
        if self.mode == HOLD:
            self.t3 = t
        self._limit_to_box(t, v)
        self._jog_plan(t, v)
        self.mode = JOG
        self.jog_until = t + JOG_HOLD_S
        self._jog_v = v

    def _jog_plan(self, t: float, v: Sequence[float]) -> None:
        if self.mode == HOLD:
            p, vv, aa = list(self.hold_pose), [0.0] * 3, [0.0] * 3
        else:
            p, vv, aa = self.state_at(t)
        inp = self.inp3
        inp.control_interface = ControlInterface.Velocity
        inp.current_position, inp.current_velocity, inp.current_acceleration = p, vv, aa
        inp.target_velocity, inp.target_acceleration = list(v), [0.0, 0.0, 0.0]
        inp.max_velocity = [self.v_max] * 3
        inp.max_acceleration = [self.a_max] * 3
        inp.max_jerk = [self.j_max] * 3
        res = calculate(self.otg3, inp, self.traj3)
        if res not in _OK:
            raise MotionError(f"ruckig: {res}")
        self.t3 = t

    def update(self, t: float) -> str | None:
        """Advance the modes at trajectory time ``t`` (once per cycle); returns ``"arrived"`` (the path's
        end reached), ``"paused"`` (come to rest on the path), ``"stopped"`` (come to rest after
        :meth:`stop`, or a jog's end), or None."""
        self.t_last = t
        m = self.mode
        if m == PATH and self.s1.done(t):
            p0, u, L = self.legs_xyz[self.leg]
            self.done_m += L
            if self.leg + 1 < len(self.legs_xyz):
                self.leg += 1
                self.s1.plan(t, 0.0, 0.0, 0.0, self.speed, self.a_max, self.j_max, self.legs_xyz[self.leg][2])
                return None
            self.hold([p0[k] + L * u[k] for k in range(3)])
            return "arrived"
        if m == PAUSING and self.s1.done(t):
            self.mode = PAUSED
            return "paused"
        if m == STOPPING and self.s1.done(t):
            self.hold(self.state_at(t)[0])
            return "stopped"
        if m == JOG:
            if t >= self.jog_until:
                self._jog_plan(t, (0.0, 0.0, 0.0))
                self.mode = JOG_STOPPING
            elif self._limit_to_box(t, self._jog_v):
                self._jog_plan(t, self._jog_v)  # the axes that would leave the box come to rest
        elif m == JOG_STOPPING and t - self.t3 >= self.traj3.duration:
            self.hold(self.state_at(t)[0])
            return "stopped"
        return None

    def _limit_to_box(self, t: float, v: list) -> bool:
        """Zero the components of the jog velocity ``v`` (in place) that head out of the workspace box
        when their axis could not stop inside it any more; True when one was zeroed."""
        if self.box is None:
            return False
        if self.mode == HOLD:
            p, vn = self.hold_pose, (0.0, 0.0, 0.0)
        else:
            p, vn, _a = self.state_at(t)
        changed = False
        for k in range(3):
            if v[k] == 0.0:
                continue
            # where this axis would stop from the larger of its speed now and the one asked for: the
            # rest at the acceleration limit plus the jerk's ramp (a bound of the jerk-limited stop),
            # plus one more period at that speed
            w = max(abs(vn[k]), abs(v[k]))
            reach = w * w / (2.0 * self.a_max) + w * self.a_max / self.j_max + 0.02 * w
            lo, hi = self.box[k]
            if (v[k] > 0 and p[k] + reach >= hi) or (v[k] < 0 and p[k] - reach <= lo):
                v[k] = 0.0
                changed = True
        return changed

    @property
    def at_rest(self) -> bool:
        return self.mode in (HOLD, PAUSED)

    def progress(self, t: float) -> float:
        """Share of the path done (0..1); a jog: 0."""
        if self.mode in (PATH, PAUSING, PAUSED, STOPPING) and self.total_m > 0:
            s = self.s1.at(t)[0]
            return min(1.0, max(0.0, (self.done_m + s) / self.total_m))
        return 1.0 if self.mode == HOLD and self.total_m > 0 else 0.0


def plan_legs(start: Sequence[float], waypoints: Sequence[Sequence[float]], v_max: float, a_max: float):
    """The legs (straight pieces between corners) of the path from ``start`` through ``waypoints``:
    a :class:`controller.loop.trajectory.Trajectory` whose ``legs`` the motion follows and whose
    ``samples`` the feasibility check reads (its own timing is not used)."""
    from controller.loop.trajectory import Trajectory

    t = Trajectory("job", [list(map(float, start))] + [list(map(float, w)) for w in waypoints], v_max, a_max)
    t.start_move = True  # waypoint 0 is where the robot is; the job's own are 1..N
    return t


def check_path(traj: Any, pose_check: Any, step_m: float = 0.25) -> str | None:
    """Why the path is infeasible (workspace, IPK, tension bounds at every sample), or None."""
    import numpy as np

    for pose, label in traj.samples(step_m):
        why = pose_check(np.asarray(pose, dtype=float))
        if why:
            return f"{label} is infeasible: {why}"
    return None
