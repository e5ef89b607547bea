"""The joint-space jog: each cable's length at a rate the operator gives, without a reference.

A Cartesian jog needs the pose, hence the counts-to-lengths reference; an operator who must bring a
robot of unknown pose to the dock (``needs-reference``) jogs the cables themselves, as with a
winch's pendant, and then gives ``reference X Y Z`` there. :class:`CableJog` is that motion: n-DOF
velocity control (ruckig) of each cable's length change since the jog began, m (positive: paid
out, the cable longer; the encoder counts grow with the paid-out length, protocol/units.py), and
the drive targets ``base + change * counts_per_metre`` that the runner sends while the service
holds the targets (``ServiceLoop.holding``), in place of the IPK's.

Bounds:

- speed and acceleration: the drive's (``drive.max_speed_m_s``, ``drive.max_accel_m_s2``) and the
  service's motion limits, the smaller of each, with the motion's jerk limit; the runner's target
  clamp (the drives' speed and acceleration) stays the last line;
- tension: a cable whose load cell reads at or below ``tension.min_N`` is not paid out further,
  and at or above ``high_share * tension.max_N`` not reeled in further; while any load cell reads
  at or above that, no cable is reeled in (reeling in a cable of a hanging platform raises every
  tension). The rates so refused come to rest, jerk-limited, the others go on. In
  ``needs-reference`` the runner's own tension supervision is off (the pose it compares with is not
  known), so this is the jog's guard.

Only in ``needs-reference``: with the reference known the Cartesian jog is the tool. A cable jog
changes the internal tension of the redundant cables as well as the pose, and handing the targets
back to the IPK at its end (at the pose the lengths give, once the estimate had settled) moved the
platform ~50 mm on the rig to the IPK's own tension distribution and tripped the encoder
supervision; in ``needs-reference`` the ``reference X Y Z`` that follows maps the counts where they
are to the lengths at the pose given, and nothing moves.
- renewal: like the Cartesian jog, the rates hold for :data:`~controller.service.motion.JOG_HOLD_S`
  after the last request, then every cable comes to rest.

Units: m, m/s, m/s^2, m/s^3, N, s (trajectory time of the service's loop). Changed and read by the
loop thread only; computing a profile costs tens of microseconds (ruckig), sampling it ~1 us.
"""

from __future__ import annotations

import math
from typing import Sequence

from ruckig import ControlInterface, InputParameter, Result, Ruckig, Trajectory as RTrajectory

from controller.loop.ruckig_result import calculate
from controller.service.motion import JOG_HOLD_S, MotionError

_OK = (Result.Working, Result.Finished)

#: Share of ``tension.max_N`` at which a cable is no longer reeled in by a jog.
HIGH_SHARE = 0.9


class CableJog:
    """One service's joint-space jog (see the module docstring)."""

    def __init__(self, n: int, v_max: float, a_max: float, j_max: float, counts_per_metre: float,
                 low_N: float, high_N: float) -> None:
        self.n = int(n)
        self.v_max = float(v_max)
        self.a_max = float(a_max)
        self.j_max = float(j_max)
        self.cpm = float(counts_per_metre)
        self.low_N = float(low_N)
        self.high_N = float(high_N)
        self.inp = InputParameter(self.n)
        self.traj = RTrajectory(self.n)
        self.otg = Ruckig(self.n)
        self.active = False          # a jog's motion runs (until it has come to rest)
        self.stopping = False        # coming to rest: not renewed, or stopped
        self.t0 = 0.0
        self.until = -math.inf
        self.rates = [0.0] * self.n  # the rates asked for, m/s, after the bounds
        self.asked = [0.0] * self.n  # the operator's rates, m/s (clipped to the speed limit)
        self.base: list[int] | None = None   # the targets held when the jog began, counts
        self.out = [0] * self.n
        self.limited: list[str] = []  # why rates were refused in the last update (for the records)
        self.rest = [0.0] * self.n   # each cable's change where the last jog came to rest, m

    @classmethod
    def from_robot(cls, robot, v_max: float, a_max: float, j_max: float) -> "CableJog":
        from protocol.units import scaling_from_robot

        d, t = robot.section("drive"), robot.section("tension")
        return cls(len(robot.node_ids), min(float(d["max_speed_m_s"]), v_max), min(float(d["max_accel_m_s2"]), a_max),
                   j_max, scaling_from_robot(robot).counts_per_metre, float(t["min_N"]), HIGH_SHARE * float(t["max_N"]))

    # ---- the profile ------------------------------------------------------------------------------------
    def state_at(self, t: float) -> tuple[list[float], list[float], list[float]]:
        """Each cable's length change since the jog began, its rate and acceleration at ``t``."""
        if not self.active:
            z = [0.0] * self.n
            return list(self.rest), list(z), list(z)
        tau = t - self.t0
        d = self.traj.duration
        p, v, a = self.traj.at_time(min(max(tau, 0.0), d) if self.stopping else max(tau, 0.0))
        if tau >= d:
            a = [0.0] * self.n
            if self.stopping:
                v = [0.0] * self.n
        return list(p), list(v), list(a)

    def _plan(self, t: float, rates: Sequence[float]) -> None:
        p, v, a = self.state_at(t)
        inp = self.inp
        inp.control_interface = ControlInterface.Velocity
        inp.current_position, inp.current_velocity, inp.current_acceleration = p, v, a
        inp.target_velocity, inp.target_acceleration = list(rates), [0.0] * self.n
        inp.max_velocity = [self.v_max] * self.n
        inp.max_acceleration = [self.a_max] * self.n
        inp.max_jerk = [self.j_max] * self.n
        res = calculate(self.otg, inp, self.traj)
        if res not in _OK:
            raise MotionError(f"ruckig: {res}")
        self.t0 = t

    # ---- changes (the loop thread) ----------------------------------------------------------------------
    def command(self, t: float, rates: Sequence[float], tensions: Sequence[float]) -> None:
        """Jog at ``rates`` (m/s per cable) until ``t + JOG_HOLD_S`` unless renewed; starts the jog or
        renews it. ValueError when ``rates`` has not one entry per cable."""
        if len(rates) != self.n:
            raise ValueError(f"{len(rates)} cable rates for {self.n} cables")
        asked = [max(-self.v_max, min(self.v_max, float(r))) for r in rates]
        if not self.active:
            self.base = None   # (taken from the targets held at the next send)
            self.rest = [0.0] * self.n
            self.t0 = t
        self.asked = asked
        self.rates = self._bounded(asked, tensions)
        self._plan(t, self.rates)
        self.active, self.stopping = True, False
        self.until = t + JOG_HOLD_S

    def stop(self, t: float) -> None:
        """Every cable to rest now (jerk-limited)."""
        if self.active and not self.stopping:
            self.rates = [0.0] * self.n
            self._plan(t, self.rates)
            self.stopping = True

    def cancel(self) -> None:
        """The jog is over without a motion (a fault: the drives stop on their own)."""
        self.active = self.stopping = False
        self.base = None

    def update(self, t: float, tensions: Sequence[float]) -> str | None:
        """Once per cycle: the hold's end, the tension bounds; ``"stopped"`` once the jog is at rest."""
        if not self.active:
            return None
        if self.stopping:
            if t - self.t0 >= self.traj.duration:
                self.rest = list(self.traj.at_time(self.traj.duration)[0])
                self.active = self.stopping = False
                return "stopped"
            return None
        if t >= self.until:
            self.stop(t)
            return None
        bounded = self._bounded(self.asked, tensions)
        if bounded != self.rates:
            self.rates = bounded
            self._plan(t, bounded)
        return None

    def _bounded(self, rates: Sequence[float], tensions: Sequence[float]) -> list[float]:
        """``rates`` with those refused by the tension bounds set to 0 (see the module docstring)."""
        out = list(rates)
        why = []
        high_any = any(float(T) >= self.high_N for T in tensions)
        for i, r in enumerate(out):
            T = float(tensions[i]) if i < len(tensions) else math.nan
            if r > 0.0 and not T > self.low_N:
                out[i] = 0.0
                why.append(f"cable {i + 1}: load cell {T:.0f} N at or below tension.min_N {self.low_N:.0f} N: not paid out")
            elif r < 0.0 and (high_any or not T == T):
                out[i] = 0.0
                why.append(f"cable {i + 1}: a load cell at or above {self.high_N:.0f} N: not reeled in")
        self.limited = why
        return out

    def targets(self, t: float, hold: Sequence[int]) -> list[int]:
        """The drive targets at ``t`` while the jog runs, counts: the held ones at its start plus each
        cable's change (after its rest the runner holds the last ones it sent)."""
        if self.base is None:
            self.base = [int(v) for v in hold]
        p, _v, _a = self.state_at(t)
        base, cpm, out = self.base, self.cpm, self.out
        for i in range(self.n):
            out[i] = int(round(base[i] + p[i] * cpm))
        return out
