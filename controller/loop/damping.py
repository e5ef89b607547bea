"""Active damping of the platform's modes through the cables: a correction of the commanded pose.

The platform hangs on cables whose vertical stiffness is soft (0.81 Hz quasi-static at the nominal
pose, ~0.61 Hz with the ropes' inertia; ``python -m winch_emulator modes X Y Z``) and only ~2 %
damped. Feed-forward of the planned motion cannot remove a free oscillation (a payload's arrival, a
gust); feedback can. Each cycle, before the IPK, the pose the lengths are computed for is shifted by

    dp = -K_d (v_est - v_ref) - K_i integral(p_est - p_ref) dt          (m, frame {A}, per axis)

with v_est, p_est the estimator's velocity and pose at t_k and v_ref, p_ref the planned ones at t_k.
Through the cables' stiffness K (3 x 3, N/m) the shift is a force K dp on the platform: the velocity
term a damper of c = K K_d (N s/m), i.e. an added damping ratio zeta = K_d omega / 2 for a mode of
angular frequency omega (independent of the pose's stiffness for a given frequency); the integral a
slow position correction of what the quasi-static feed-forward leaves (a mass not yet in the wrench,
a force not modelled), with time constant ~1 / K_i.

Safety (the correction is a feedback through a sensor chain that can fail):

- bounded: each axis' shift is clamped to ``max_shift_m``, the integral's share to ``integral_max_m``,
  and the shift's rate and its change per cycle (``max_rate_m_s``, ``max_accel_m_s2``) are limited so
  that the lengths it adds stay far inside the drives' speed and acceleration limits (the safety
  monitor's target clamp must never fire);
- the shifted pose stays inside the workspace (its box, shrunk by ``workspace_margin_m``);
- off when the estimator is not trusted: load cells latched out, no measured pose this cycle
  (the Newton model's velocity is then a prediction), a non-finite estimate; the correction then
  decays to zero at the rate limit (no jump) and the integral is released the same way;
- only while the path is moving or holding (not before the motion starts).

Two mechanisms, both here:

- :class:`CableDamping` (on by default): collocated, each winch yields to its own load cell. Measured
  on the dynamic plant it is the one that works (see its docstring and the description's comments);
- :class:`ActiveDamping` (the pose correction above; gains 0 by default): the textbook Cartesian form,
  limited today by the estimator's velocity, which echoes the commanded lengths (the FPK is
  quasi-static): unstable at K_d = 0.05 s, while with the plant's true velocity 0.3 s damps well.

Nothing here allocates on the cycle path: the state is a few floats in lists made once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Sequence


@dataclass
class DampingParams:
    """The robot description's optional ``[damping]`` table (defaults here; units in the names).

    gain_s: K_d per axis (x, y, z), s: the pose shift per m/s of velocity error. zeta_added =
        K_d omega / 2 for a mode at omega (rad/s).
    integral_per_s: K_i per axis, 1/s: the integral's rate per m of pose error.
    max_shift_m: bound of each axis' total shift, m.
    integral_max_m: bound of each axis' integral share, m.
    max_rate_m_s: bound of the shift's rate per axis, m/s.
    max_accel_m_s2: bound of the shift's change of rate per axis, m/s^2.
    workspace_margin_m: the shifted pose stays this far inside the workspace box, m.
    velocity_filter_s: time constant of a first-order low-pass on the velocity error, s (0: none).
        It bounds the loop gain at high frequency, where the estimator's velocity echoes the
        correction itself (see :meth:`ActiveDamping.update`).
    cable_gain_m_s_N: the collocated damper's gain b, m/s of pay-out per N of tension error (0: off).
    cable_highpass_s: time constant of its high-pass of the tension error, s.
    cable_leak_s: time constant of its offset's return to 0, s.
    cable_max_offset_m: bound of each cable's offset, m.
    cable_vertical_inertia_N_s2_m: the tower tension per m/s^2 of planned vertical acceleration that
        the ropes' own inertia adds (N s^2/m, each cable; identified from a run), part of the
        reference so that the damper does not yield to the path's own accelerations.
    """

    gain_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    integral_per_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_shift_m: float = 0.05
    integral_max_m: float = 0.03
    max_rate_m_s: float = 0.1
    max_accel_m_s2: float = 1.0
    workspace_margin_m: float = 0.0
    velocity_filter_s: float = 0.0
    cable_gain_m_s_N: float = 2e-5
    cable_highpass_s: float = 0.3
    cable_leak_s: float = 1.0
    cable_max_offset_m: float = 0.02
    cable_vertical_inertia_N_s2_m: float = 450.0

    @classmethod
    def from_robot(cls, robot: Any) -> "DampingParams":
        raw = getattr(robot, "raw", {}) or {}
        tab = raw.get("damping", {}) or {}
        kw: dict[str, Any] = {}
        for f in fields(cls):
            if f.name in tab:
                v = tab[f.name]
                kw[f.name] = tuple(float(x) for x in v) if isinstance(v, (list, tuple)) else float(v)
        return cls(**kw)


class ActiveDamping:
    """The pose correction of the module docstring; :meth:`update` once per cycle, then :attr:`shift`.

    ``bounds``: the workspace box ((x0, x1), (y0, y1), (z0, z1)), m, frame {A}."""

    def __init__(self, params: DampingParams, period_s: float, bounds: Sequence[Sequence[float]],
                 enabled: bool = True) -> None:
        self.p = params
        self.dt = float(period_s)
        self.kd = [float(v) for v in params.gain_s]
        self.ki = [float(v) for v in params.integral_per_s]
        self.enabled = bool(enabled) and any(v > 0.0 for v in self.kd + self.ki)
        mg = float(params.workspace_margin_m)
        self.lo = [float(b[0]) + mg for b in bounds]
        self.hi = [float(b[1]) - mg for b in bounds]
        self.shift = [0.0, 0.0, 0.0]       # the correction added to the commanded pose, m
        self.rate = [0.0, 0.0, 0.0]        # its rate, m/s
        self.integral = [0.0, 0.0, 0.0]    # the integral's share of it, m
        self._target = [0.0, 0.0, 0.0]
        self.vel_err = [0.0, 0.0, 0.0]     # the low-passed velocity error fed back, m/s
        tau = float(params.velocity_filter_s)
        self._alpha = 1.0 - math.exp(-self.dt / tau) if tau > 0.0 else 1.0
        self.active = False                # the feedback ran this cycle (trusted estimate)
        self.untrusted_cycles = 0          # cycles with the feedback held off while moving

    def reset(self) -> None:
        for k in range(3):
            self.shift[k] = self.rate[k] = self.integral[k] = self.vel_err[k] = 0.0
        self.active = False

    def update(self, pose: Sequence[float], velocity: Sequence[float], pose_ref: Sequence[float],
               vel_ref: Sequence[float], trusted: bool) -> None:
        """This cycle's correction from the estimate (``pose``, ``velocity``: m, m/s, {A}) against the
        plan at the same instant; ``trusted``: the estimator's state may be fed back."""
        if not self.enabled:
            return
        tgt = self._target
        ok = trusted
        if ok:
            s = 0.0
            for k in range(3):
                s += float(pose[k]) + float(velocity[k])
            ok = math.isfinite(s)
        self.active = ok
        dt = self.dt
        imax = self.p.integral_max_m
        smax = self.p.max_shift_m
        if ok:
            for k in range(3):
                e = float(pose[k]) - float(pose_ref[k])
                i = self.integral[k] - self.ki[k] * e * dt
                self.integral[k] = imax if i > imax else (-imax if i < -imax else i)
                ve = self.vel_err[k]
                ve += self._alpha * (float(velocity[k]) - float(vel_ref[k]) - ve)
                self.vel_err[k] = ve
                t = -self.kd[k] * ve + self.integral[k]
                tgt[k] = smax if t > smax else (-smax if t < -smax else t)
        else:
            self.untrusted_cycles += 1
            for k in range(3):
                tgt[k] = 0.0
                self.integral[k] = 0.0
                self.vel_err[k] = 0.0
        # Second-order rate limiter toward the target: the shift's rate and its change bounded.
        vmax = self.p.max_rate_m_s
        dv = self.p.max_accel_m_s2 * dt
        for k in range(3):
            want = (tgt[k] - self.shift[k]) / dt
            r0 = self.rate[k]
            r = want
            if r > r0 + dv:
                r = r0 + dv
            elif r < r0 - dv:
                r = r0 - dv
            if r > vmax:
                r = vmax
            elif r < -vmax:
                r = -vmax
            self.rate[k] = r
            self.shift[k] += r * dt

    def apply(self, pose: list[float]) -> None:
        """``pose`` (the commanded pose, m, {A}) += the shift, kept inside the workspace, in place."""
        if not self.enabled:
            return
        for k in range(3):
            v = pose[k] + self.shift[k]
            lo, hi = self.lo[k], self.hi[k]
            pose[k] = lo if v < lo else (hi if v > hi else v)


class CableDamping:
    """Collocated damping per cable: each winch yields to its own load cell's tension error.

    Per cable i, an offset dL_i (m, paid out positive) is added to the commanded length, with

        d(dL_i)/dt = b (T_i - T_ref,i - T_extra)_hp - dL_i / tau_leak

    T_i the tower tension the load cell reads, T_ref,i the allocation's tower tension for the same
    instant, T_extra what the ropes' inertia adds at the planned acceleration (the caller's), ``_hp`` a
    first-order high-pass (``highpass_s``) so that a static disagreement (a mass not yet in the
    wrench, the model's error) does not pay out the cable for ever. Sensor and actuator sit at the
    same place (the winch), and paying out while the tension rises absorbs power (dT d(dL)/dt >= 0):
    a passive damper for every mode that moves the tower tensions (the platform's and the ropes'),
    independent of the FPK's quasi-static reading of the lengths."""

    def __init__(self, n: int, gain_m_s_N: float, highpass_s: float, leak_s: float, max_offset_m: float,
                 max_rate_m_s: float, max_accel_m_s2: float, period_s: float, enabled: bool = True) -> None:
        self.n = n
        self.b = float(gain_m_s_N)
        self.enabled = bool(enabled) and self.b > 0.0
        self.dt = float(period_s)
        self._ahp = 1.0 - math.exp(-self.dt / highpass_s) if highpass_s > 0.0 else 0.0
        self._leak = 1.0 / leak_s if leak_s > 0.0 else 0.0
        self.max_off = float(max_offset_m)
        self.max_rate = float(max_rate_m_s)
        self.max_dv = float(max_accel_m_s2) * self.dt   # the most the rate changes per cycle, m/s
        self.max_accel = float(max_accel_m_s2)
        self.offset = [0.0] * n            # each cable's offset, m (paid out positive)
        self.rate = [0.0] * n              # its rate, m/s
        self._lp = [math.nan] * n          # the tension error's low-pass (the high-pass is e - lp), N
        self.active = False                # fed back this cycle
        self.untrusted_cycles = 0
        self._err = [0.0] * n              # this cycle's tension errors, N
        # room to the bound (m) beyond which the braking rate exceeds max_rate (no need to compute it)
        self._far = self.max_rate * self.max_rate / (2.0 * self.max_accel) + 2.0 * self.max_rate * self.dt

    @classmethod
    def from_params(cls, n: int, params: Any, period_s: float, enabled: bool = True) -> "CableDamping":
        """The damper of ``n`` cables with the description's ``[damping] cable_*`` gains and limits
        (:class:`DampingParams`), at ``period_s``."""
        dp = params
        return cls(n, dp.cable_gain_m_s_N, dp.cable_highpass_s, dp.cable_leak_s, dp.cable_max_offset_m,
                   dp.max_rate_m_s, dp.max_accel_m_s2, period_s, enabled=enabled)

    def reset(self) -> None:
        for i in range(self.n):
            self.offset[i] = self.rate[i] = 0.0
            self._lp[i] = math.nan
        self.active = False

    def update(self, T_meas: Sequence[float], T_ref: Sequence[float], trusted: bool, T_extra: float = 0.0) -> None:
        """This cycle's offsets from the load cells' tower tensions ``T_meas`` (N) against the
        allocation's ``T_ref`` (N, computed for this instant); ``trusted``: the load cells may be fed
        back (else the offsets return to 0 within the rate and acceleration limits)."""
        if not self.enabled:
            return
        err = self._err
        ok = trusted
        if ok:
            for i in range(self.n):
                e = float(T_meas[i]) - float(T_ref[i]) - T_extra
                if e - e != 0.0:  # NaN or inf: not fed back
                    ok = False
                    break
                err[i] = e
        self.active = ok
        if not ok:
            self.untrusted_cycles += 1
        dt, vmax, omax, dv, amax = self.dt, self.max_rate, self.max_off, self.max_dv, self.max_accel
        far = self._far
        for i in range(self.n):
            o = self.offset[i]
            if ok:
                e = err[i]
                lp = self._lp[i]
                lp = e if lp != lp else lp + self._ahp * (e - lp)
                self._lp[i] = lp
                want = self.b * (e - lp) - o * self._leak
            else:
                self._lp[i] = math.nan
                want = -o / dt                      # back to 0 (within the limits below)
            # Limits: the rate's change per cycle, the rate, and a braking rate near the bound, so the
            # offset never stops at its bound with a jump of its rate (the target clamp would see it).
            r0 = self.rate[i]
            r = r0 + dv if want > r0 + dv else (r0 - dv if want < r0 - dv else want)
            r = vmax if r > vmax else (-vmax if r < -vmax else r)
            # (the largest rate from which the offset, after this step, still stops at the bound
            # decelerating at amax: room - r dt >= r^2 / (2 amax); only near the bound, where it is
            # below vmax)
            if r > 0.0 and omax - o < far:
                room = omax - o
                br = amax * (math.sqrt(dt * dt + 2.0 * room / amax) - dt) if room > 0.0 else 0.0
                r = br if r > br else r
            elif r < 0.0 and omax + o < far:
                room = omax + o
                br = amax * (math.sqrt(dt * dt + 2.0 * room / amax) - dt) if room > 0.0 else 0.0
                r = -br if r < -br else r
            self.rate[i] = r
            o += r * dt
            self.offset[i] = omax if o > omax else (-omax if o < -omax else o)

    def apply(self, lengths: Any) -> None:
        """``lengths`` (the commanded unstretched lengths, m) += the offsets, in place."""
        if not self.enabled:
            return
        for i in range(self.n):
            lengths[i] += self.offset[i]
