"""After a cable break: catch the platform on the remaining cables and bring it to rest above the pond.

The strategy (issue 25), and where it comes from. A point mass on n cables that loses one keeps n - 1;
inside their static workspace (:mod:`controller.mechanics.remaining`: every remaining tension inside the
band [tension.min_N, tension.max_N] with a margin, no cable in the pond) it can be held, elsewhere it
swings toward that workspace and falls as it goes unless the winches act. Boumann and Bruckmann
(CableCon 2019; Actuators 11(2):56, 2022) guide the under-constrained platform into the remaining
workspace by energy-minimising or potential-field motions, in simulation. What is done here is
simpler, and bounded in every cycle:

1. **At the break** (the cycle that names it) only the broken cable's drive is quick-stopped; the others
   stay in OPERATION ENABLED and follow this module's targets (:meth:`CableBreakRecovery.begin`).
   Meanwhile their lengths brake to rest with a jerk-limited profile from the motion's own state
   (ruckig, velocity interface), so the path's motion does not go on without the platform.
2. **The recovery target** is searched over the next few cycles, at most ``holds_per_cycle`` static
   holds (:meth:`~controller.mechanics.remaining.RemainingWorkspace.hold`, ~0.3 ms each) per cycle,
   so that no cycle overruns: the platform's estimated pose raised to the height floor
   ``h_min_m`` (``[safety] recovery_height_m``) if that is holdable, else the point nearest to it on
   the segment toward a pose known to be holdable (the centroid of the remaining towers, seen from
   above, at the same height: checked when the run starts), found by bisection, then ``inset_m``
   further along it (the edge of the band is no place to end a swing). The remaining cables' hold
   lengths there (the consistent model's unstretched lengths, for the mass estimated at the break)
   are the target of the drives. A target is taken only if it pays out no remaining cable by more
   than ``payout_m`` (at some level: the start's height, then higher); where every one would, the
   lengths are **held** where the brake leaves them instead, and the platform swings to wherever they
   hold it (paying a cable out while the platform falls through the sag lets it fall further: at
   (0, 0, 1) m with cable 3 broken that took it into the pond, where holding keeps it 0.54 m above).
3. **The motion** to those lengths is ruckig's time-synchronised, jerk-limited profile from the
   lengths' commanded state (position, rate, acceleration) of the cycle the target is found, within
   ``v_share`` / ``a_share`` of the drives' speed and acceleration limits (the runner's clamp holds
   the limits themselves), and taking at least the pose's distance at ``platform_speed_m_s``. Reeling the cables in to the hold lengths while the platform swings is
   what keeps it from falling: the remaining cables pull it up and toward the target at the drives'
   pace instead of letting it drop through their sag.
   Meanwhile the collocated damper of the remaining cables (damping.py's :class:`CableDamping`, the
   description's ``[damping] cable_*`` gains) pays each cable out as its load cell rises: with the
   lengths held the platform would bounce on them, ~2 % damped, for minutes.
4. **Rest**: the pose is estimated on the remaining cables alone (the consistent FPK of the
   remaining cables' model from their lengths and load cells, warm-started); once the motion has
   ended, the estimate's speed stays under 0.05 m/s for 1 s (:class:`RestCriterion`, the
   post-fault recording's criterion) and the load cells, low-passed, are steady over the last 5 s
   (``rest_tension_window_s``: the quasi-static FPK hardly moves while the lengths are held, whatever
   the platform does, and the swing on three cables, 0.2-0.6 Hz, moves the load cells little; a window
   shorter than its period was fooled by it every time), the platform is *recovered*: the runner stops every drive at those
   lengths (their holding brakes keep them) and the run ends faulted (``cable-break``, recovered at
   the pose).
5. **Redundant remaining cables** (more than 3: the 8-cable robot keeps 7): the target is the pose
   itself, so that the job comes to rest on its path; once at rest there, the platform is flown to
   the dock (the description's start pose) on the remaining cables (:meth:`_park_from`: their holds
   along the straight line, computed over cycles, the lengths interpolated between them along a
   jerk-limited profile of the distance), rests there and is *parked at the dock*.

Fallbacks, each ending in today's quick stop of every drive (the runner's ``quick_stop_all``): no
recovery target (the search found none), the estimate lost (the FPK fails ``lost_cycles`` cycles in a
row, or puts the platform outside the towers' box widened by 10 m or under the pond's bottom), a remaining cable overloaded (above ``tension.max_N`` for the safety supervision's overload
debounce), no rest within ``settle_limit_s`` after the motion, ruckig failing; and any fault of a
remaining drive (the CiA 402 master's supervision goes on for them).

What is *not* here: the motion is planned in the cables' lengths from their commanded state, not
re-planned each cycle from the estimated swing; the target is chosen once. Whether a break can be
caught at all within the drives' limits is the break-safe map's question (issue 25, item 5).

Real-time: everything is built in ``__init__`` (per cable the remaining workspace, the FPK of its
model, the safe pose); a cycle runs at most ``holds_per_cycle`` holds (search) or one warm FPK and one
ruckig sample (motion, rest). No file I/O, no logging; the events go back to the runner as tuples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Trajectory
from scipy.spatial import ConvexHull

from controller.loop.damping import CableDamping
from controller.loop.post_fault import REST_HOLD_S, REST_SPEED_M_S, RestCriterion
from controller.loop.ruckig_result import calculate
from controller.mechanics.fpk import ConsistentFPK
from controller.mechanics.model import RobotModel
from controller.mechanics.remaining import DEFAULT_MARGIN, RemainingWorkspace

#: ``[safety] cable_break_response``: what a cable break starts.
RECOVER, QUICK_STOP = "recover", "quick-stop"
CABLE_BREAK_RESPONSES = (RECOVER, QUICK_STOP)

IDLE, SEARCH, MOVING, SETTLING, RECOVERED, FAILED = "idle", "search", "moving", "settling", "recovered", "failed"
# Redundant remaining cables only (more than 3 for a point mass): the way to the dock planned, then flown.
PARK_PLAN, PARKING = "park-plan", "parking"

_OK = (Result.Working, Result.Finished)


@dataclass
class RecoveryParams:
    """The recovery's settings (m, s; shares of the drives' limits)."""

    h_min_m: float = 1.0            # the target's least height above the pond surface z = 0
    margin: float = DEFAULT_MARGIN  # the tension band's margin of the remaining workspace
    inset_m: float = 4.0            # the target this far past the workspace's edge, toward the safe pose
    v_share: float = 0.9            # of drive.max_speed_m_s
    a_share: float = 0.9            # of drive.max_accel_m_s2
    jerk_m_s3: float = 20.0         # the profile's jerk limit (an emergency motion: not the path's)
    holds_per_cycle: int = 6        # static holds evaluated per cycle while searching (~0.3 ms each)
    ipk_holds_per_cycle: int = 1    # the same with more than 3 remaining cables (an IPK each: ~1.5 ms)
    lift_levels_m: tuple = (0.0, 1.0, 2.0, 3.0)  # the target's heights tried above the start's (floored)
    payout_m: float = 0.05          # the most a remaining cable may be paid out toward the target
    across_m: float = 12.0          # the way across the nearest hull edge ends this far inside it
    damper_lowpass_s: float = 0.0   # the damper's tensions low-passed (s; 0: not). A 0.02 s low-pass
                                    # (at 100 Hz) made the collocated damper pump the platform (load
                                    # cells' std 2-4 kN for 30 s on the 8-cable break, unfiltered 0.1-0.8
                                    # kN): its lag turns the damping force's phase
    bisect_steps: int = 12          # bisection steps on the segment (12: 1/4096 of its length)
    settle_limit_s: float = 30.0    # at rest within this after the motion has ended, or the fallback
    lost_s: float = 0.2             # the FPK failing this long: the estimate is lost
    speed_filter_s: float = 0.2     # time constant of the estimated pose's low-pass for its speed
    speed_window_s: float = 0.5     # the speed: the low-passed pose's change over this
    rest_tension_std_N: float = 100.0  # at rest: every remaining load cell's standard deviation over
                                      # rest_tension_window_s below this, the load cells low-passed
                                      # first (rest_tension_filter_s): the swing, not the ropes' own
                                      # modes (8-50 Hz, undamped in the plant)
    rest_tension_std_redundant_N: float = 200.0  # the same with more than 3 remaining cables, over 1 s
                                      # (REST_HOLD_S): measured on the 8-cable break, 50-170 N once the
                                      # plant's speed is under 0.05 m/s, 30-110 N on the thesis path's
                                      # motion; 116 N over 5 s windows at rest (and those rests are
                                      # real by the plant's truth: tests/test_recovery_rig.py)
    rest_tension_window_s: float = 5.0  # ... over this (3 remaining cables): at least the longest swing period on three
                                      # cables. Measured (lockstep, dynamic plant, issue 25's twelve
                                      # cases): the swing is 0.2-0.6 Hz; over 1 s windows the load cells'
                                      # std (low-passed) was 100-200 N while the platform swung at
                                      # 0.12-0.46 m/s (every "recovered" of a 200 N / 1 s rule was
                                      # declared so); over 5 s windows it stays above 100 N whenever the
                                      # plant moves faster than 0.1 m/s (least 106 N)
    rest_tension_filter_s: float = 0.2  # the low-pass (0.8 Hz) of the rest criterion's load cells
    platform_speed_m_s: float = 0.5  # the motion to the target takes at least its distance at this
    park_spacing_m: float = 0.25    # redundant remaining cables: the way to the dock's holds this far apart
    park_speed_m_s: float = 0.25    # the platform's speed on the way to the dock (and its cables' at most
    park_accel_m_s2: float = 0.25   # this, and this acceleration, times the lengths' slope along it)


class CableBreakRecovery:
    """The recovery mode of one run (see the module docstring). Build once, before the cyclic phase.

    ``model``: the controller's robot model; ``period_s`` the cycle; ``v_max`` / ``a_max`` the drives'
    limits (m/s, m/s^2); ``max_N`` and ``overload_cycles`` the safety supervision's overload check.
    After :meth:`begin`, each :meth:`step` fills ``lengths_cmd`` (m, per cable of the robot; the broken
    one's entry is not used) and returns None, or the reason for the fallback (kind, reason).
    """

    def __init__(self, model: RobotModel, period_s: float, v_max: float, a_max: float, max_N: float,
                 overload_cycles: int, params: RecoveryParams | None = None,
                 damper: CableDamping | None = None, dock: Sequence[float] | None = None) -> None:
        self.model = model
        # The collocated damper of the remaining cables (damping.py's, the description's [damping]
        # cable_* gains): with the lengths held the platform bounces on them, ~2 % damped, for minutes.
        self.damper = damper
        self.n = n = model.n
        self.p = p = params or RecoveryParams()
        self.period_s = float(period_s)
        self.v_max, self.a_max = float(v_max), float(a_max)
        self.max_N = float(max_N)
        self.overload_cycles = int(overload_cycles)
        self.lost_cycles = max(1, int(math.ceil(p.lost_s / self.period_s)))
        # Per broken cable: the remaining workspace, the FPK on the remaining cables, the safe pose's (x, y).
        self.ws: list[RemainingWorkspace] = []
        self.fpk: list[ConsistentFPK] = []
        self.safe_xy: list[tuple[float, float]] = []
        self.hull: list[list[tuple[float, float, float]]] = []
        for i in range(n):
            ws = RemainingWorkspace(model, i + 1, margin=p.margin)
            anchors = model.anchors[list(ws.remaining)]
            cx, cy = (float(v) for v in anchors[:, :2].mean(axis=0))
            h = ws.hold((cx, cy, max(p.h_min_m, 1.0)))
            if not h.holdable:
                raise ValueError(f"recovery: the remaining towers' centroid ({cx:.2f}, {cy:.2f}) with cable "
                                 f"{i + 1} broken cannot be held ({h.status}): no safe pose to recover toward")
            self.ws.append(ws)
            # the remaining towers' hull seen from above: its edges' inward unit normals and offsets
            # (n . q + c >= 0 inside), for the shortest way in from a pose outside it
            hull = ConvexHull(anchors[:, :2])
            self.hull.append([(-float(e[0]), -float(e[1]), -float(e[2])) for e in hull.equations])
            # (lengths and load cells, the equilibrium weighted as in the loop's estimator: a quasi-static
            # pose. Dropping the equilibrium rows for the swing was tried: the lengths and tensions of
            # three cables then admit a second pose ~11 m higher, which the iteration found.)
            self.fpk.append(ConsistentFPK(ws.sub, max_iter=6))
            self.safe_xy.append((cx, cy))
        # where an estimate can be at all: the towers' box 10 m wider, above the pond's bottom (0.5 m
        # below it: the FPK's scatter; 10 m below the surface without a bottom)
        self.pose_lo = model.anchors.min(axis=0) - 10.0
        self.pose_lo[2] = (model.ground_z if math.isfinite(model.ground_z) else -10.0) - 0.5
        self.pose_hi = model.anchors.max(axis=0) + 10.0
        top = float(model.anchors[:, 2].min()) - 1.0
        self.z_max = min(top, model.workspace[2][1]) if model.workspace is not None else top
        # the way to the dock's holds (allocated once: the longest way, the anchors' box diagonal)
        diag = float(np.linalg.norm(model.anchors.max(axis=0) - model.anchors.min(axis=0)))
        n_wp = int(math.ceil(diag / p.park_spacing_m)) + 2
        self.park_L = np.full((n_wp, n), math.nan)
        self.park_T = np.full((n_wp, n), math.nan)
        m = n - 1
        self.otg = Ruckig(m, self.period_s)
        self.inp = InputParameter(m)
        self.out_traj = Trajectory(m)
        self.lengths_cmd = np.zeros(n)
        self.ring = np.zeros((max(1, int(round(p.speed_window_s / self.period_s))), 3))
        self.pose_f = np.zeros(3)
        self.rest = RestCriterion(REST_SPEED_M_S, REST_HOLD_S)
        # The dock (the robot's start pose): where redundant remaining cables park the platform.
        self.dock = None if dock is None else np.array([float(v) for v in dock])
        self.park_otg = Ruckig(1, self.period_s)
        self.park_inp = InputParameter(1)
        self.park_traj = Trajectory(1)
        self.tring = np.zeros((max(2, int(round(max(REST_HOLD_S, p.rest_tension_window_s) / self.period_s)) + 1), n))
        self.t_window, self.t_limit_N = self.tring.shape[0], p.rest_tension_std_N
        self.tsum = np.zeros(n)
        self.tsq = np.zeros(n)
        self.T_rest = np.zeros(n)
        self.reset()

    # ---- state ----------------------------------------------------------------------------------------
    def reset(self) -> None:
        self.phase = IDLE
        self.broken = -1                     # 0-based index of the broken cable
        self.remaining: tuple[int, ...] = ()
        self.k0 = -1
        self.t0 = 0.0                        # plant time of the break, s
        self.t_plan = 0.0                    # time the current profile starts
        self.start_pose = np.full(3, math.nan)
        self.target = np.full(3, math.nan)
        self.target_lengths = np.full(self.n, math.nan)
        self.target_T = [0.0] * self.n         # the target's tower tensions (the damper's reference), N
        self.T_meas = [0.0] * self.n           # the damper's low-passed load cells, N
        self._lp_started = False
        if self.damper is not None:
            self.damper.reset()
        self.target_detail = ""
        self.holds = 0
        self.mass_kg = math.nan
        self.pose = np.full(3, math.nan)
        self.velocity = np.zeros(3)
        self.speed = math.nan
        self.fpk_res = None
        self.fpk_fail = 0
        self.samples = 0
        self.tsamples = 0
        self.tension_std = math.inf
        self.high = [0] * self.n
        self.peak_N = [0.0] * self.n
        self.t_moved = math.nan              # when the motion to the target ended
        self.t_recovered = math.nan
        self.parked = False                  # at the dock's lengths (redundant remaining cables)
        self.park_n = 0                      # the way to the dock: segments; holds computed so far
        self.park_next = 0
        self.park_unit = np.zeros(3)
        self.t_park = math.nan
        self.outcome = ""
        self._search = None
        self.events: list[tuple[str, dict[str, Any]]] = []

    @property
    def active(self) -> bool:
        return self.phase in (SEARCH, MOVING, SETTLING, PARK_PLAN, PARKING)

    # ---- the break ------------------------------------------------------------------------------------
    def begin(self, k: int, t_s: float, broken_index: int, pose: Sequence[float], lengths_m: Sequence[float],
              rates_m_s: Sequence[float], mass_kg: float) -> None:
        """Start recovering in cycle ``k`` (time ``t_s``, s) after cable ``broken_index`` (0-based) broke,
        the platform estimated at ``pose`` (m, {A}), the drives' commanded lengths ``lengths_m`` (m)
        moving at ``rates_m_s`` (m/s), the platform's mass ``mass_kg`` (estimated)."""
        self.reset()
        self.phase = SEARCH
        self.broken = int(broken_index)
        self.remaining = self.ws[self.broken].remaining
        # the load cells' rest window and limit: three cables' swing needs the long window (RecoveryParams)
        three = len(self.remaining) == 3
        self.t_window = self.tring.shape[0] if three else max(2, int(round(REST_HOLD_S / self.period_s)) + 1)
        self.t_limit_N = self.p.rest_tension_std_N if three else self.p.rest_tension_std_redundant_N
        self.k0, self.t0 = int(k), float(t_s)
        self.start_pose = np.array([float(v) for v in pose])
        self.pose = self.start_pose.copy()
        self.lengths_cmd[:] = [float(v) for v in lengths_m]
        self.mass_kg = float(mass_kg)
        ws = self.ws[self.broken]
        if math.isfinite(self.mass_kg) and abs(self.mass_kg - ws.mass) > 1.0:
            # the payload changes the workspace: one rebuild (3 remaining cables: no solver to set up)
            ws = RemainingWorkspace(self.model, self.broken + 1, margin=self.p.margin, mass_kg=self.mass_kg)
            self.ws[self.broken] = ws
        # Brake the lengths to rest from their state now (the path's motion is over).
        rates = [float(rates_m_s[i]) for i in self.remaining]
        pos = [self.lengths_cmd[i] for i in self.remaining]
        self._plan(t_s, pos, rates, [0.0] * len(pos), None)
        self._search = self._target_search(ws)
        self.events.append(("start", {"cable": self.broken + 1, "pose_m": _r(self.start_pose),
                                      "mass_kg": round(self.mass_kg, 2)}))

    def _target_search(self, ws: RemainingWorkspace):
        """A generator: yields after each hold evaluated; returns (target, hold result, detail) or None.

        Level by level (the start's height raised to the floor, then ``lift_levels_m`` higher): the
        point of the segment toward the safe pose where the remaining workspace begins (bisection),
        ``inset_m`` further in. The first level whose target pays out no remaining cable by more than
        ``payout_m`` is taken (paying out a cable while the platform falls through the sag lets it fall
        further; reeling them all in lifts it). None such: the lengths are held where the brake leaves
        them (hold result None), the least pay-out named in the detail; nothing holdable at all: None."""
        p = self.p
        sp = self.start_pose
        L0 = self.lengths_cmd.copy()
        rem = list(ws.remaining)
        cx, cy = self.safe_xy[self.broken]
        first = None
        z0 = max(float(sp[2]), p.h_min_m)
        # The ways in, seen from above: across the hull's edge the pose is furthest outside of (the
        # shortest way into the remaining workspace), and toward the remaining towers' centroid.
        ways = []
        out = min(self.hull[self.broken], key=lambda e: e[0] * sp[0] + e[1] * sp[1] + e[2])
        d_out = out[0] * sp[0] + out[1] * sp[1] + out[2]
        if d_out < 0.0:
            reach = -d_out + p.across_m
            ways.append(((float(sp[0] + out[0] * reach), float(sp[1] + out[1] * reach)), "across the nearest edge"))
        ways.append(((cx, cy), "toward the remaining towers' centroid"))
        for dz, ((bx, by), way) in [(dz, w) for dz in p.lift_levels_m for w in ways]:
            z = z0 + dz
            if z > self.z_max:
                break
            a = np.array([sp[0], sp[1], z])
            b = np.array([bx, by, z])
            r = ws.hold(tuple(a))
            yield
            itself = r.holdable and z == sp[2]
            if r.holdable:
                cand = (a, r, "the pose itself" if itself else f"straight up to z = {z:.2f} m")
            else:
                rb = ws.hold(tuple(b))
                yield
                if not rb.holdable:
                    continue
                lo, hi, r_hi = a, b, rb
                for _ in range(p.bisect_steps):
                    mid = 0.5 * (lo + hi)
                    rm = ws.hold(tuple(mid))
                    yield
                    if rm.holdable:
                        hi, r_hi = mid, rm
                    else:
                        lo = mid
                cand = (hi, r_hi, f"the remaining workspace's edge {way} at z = {z:.2f} m")
                seg = b - hi
                d = float(np.linalg.norm(seg))
                if d > 1e-9:
                    q = hi + seg * min(1.0, p.inset_m / d)
                    rq = ws.hold(tuple(q))
                    yield
                    if rq.holdable:
                        cand = (q, rq, f"{min(p.inset_m, d):.2f} m inside the remaining workspace's edge "
                                       f"{way} at z = {z:.2f} m")
            payout = max(float(cand[1].lengths_m[i] - L0[i]) for i in rem)
            # (more than three remaining cables: still redundant, the pose itself whatever it pays out)
            if payout <= p.payout_m or (itself and len(rem) > 3):
                return cand[0], cand[1], cand[2] + f" (largest pay-out {payout:+.3f} m)"
            if first is None or payout < first[0]:
                first = (payout, cand[2])
        if first is None:
            return None
        # Every target pays out: hold instead. Measured (lockstep, dynamic plant, issue 25's 12 poses at
        # rest): the three cases that came here paid out 3.5-12 m; at (0, 0, 1) with cable 3 that took
        # the platform to z = -0.09 m, where holding keeps it at 0.54 m; holding was above the surface,
        # and higher, in the other two as well.
        return (np.full(3, math.nan), None,
                f"holding the lengths: every target pays out (the least, {first[0]:.3f} m: {first[1]})")

    def _plan(self, t_s: float, pos, vel, acc, target, min_duration_s: float = 0.0) -> None:
        """A ruckig profile from (pos, vel, acc) of the remaining cables: to rest (target None) or to the
        target lengths, time-synchronised, taking at least ``min_duration_s``."""
        inp = self.inp
        inp.minimum_duration = float(min_duration_s) if min_duration_s > 0.0 else None
        m = len(pos)
        inp.current_position, inp.current_velocity, inp.current_acceleration = list(pos), list(vel), list(acc)
        inp.max_velocity = [self.p.v_share * self.v_max] * m
        inp.max_acceleration = [self.p.a_share * self.a_max] * m
        inp.max_jerk = [self.p.jerk_m_s3] * m
        if target is None:
            inp.control_interface = ControlInterface.Velocity
            inp.target_velocity, inp.target_acceleration = [0.0] * m, [0.0] * m
        else:
            inp.control_interface = ControlInterface.Position
            inp.target_position = list(target)
            inp.target_velocity, inp.target_acceleration = [0.0] * m, [0.0] * m
        res = calculate(self.otg, inp, self.out_traj)
        if res not in _OK:
            raise RuntimeError(f"ruckig: {res}")
        self.t_plan = float(t_s)

    def _sample(self, t_s: float):
        tau = min(max(t_s - self.t_plan, 0.0), self.out_traj.duration)
        return self.out_traj.at_time(tau)

    # ---- one cycle ------------------------------------------------------------------------------------
    def step(self, k: int, t_s: float, lengths_m: Sequence[float], tensions_N: Sequence[float],
             fresh: bool = True) -> tuple[str, str] | None:
        """Cycle ``k`` at ``t_s`` (s) of an active recovery: the measured lengths (m) and load-cell
        tensions (N) of every cable. Fills ``lengths_cmd``; returns (fault kind, reason) for the fallback."""
        if not self.active:
            return None
        # (self.events: the caller drains them after each cycle; begin()'s "start" is among them)
        rem = self.remaining
        # the estimate on the remaining cables
        L = [float(lengths_m[i]) for i in rem]
        T = [float(tensions_N[i]) for i in rem]
        res = self.fpk[self.broken].solve(L, T, warm=self.fpk_res)
        # Gauss-Newton on lengths and tensions that the ropes' own dynamics keep from fitting exactly
        # (their waves after the break) reaches its cap still creeping: its pose is then kept (each
        # step lowered the residual); a step that failed (non-finite, no admissible step) is not.
        # A pose outside the towers' box (with a margin) or under the pond's bottom is no estimate at
        # all: a creeping iteration has been seen to reach 1e99 m 0.17 s after a break (large damper
        # gains, issue 25's (0, 0, 1)), and while a platform falls into the pond the three cables'
        # lengths and tensions fit a pose 12 m under the surface (issue 25's (20, 10, 2), cable 3).
        usable = (res.converged or res.status.startswith("not converged after")) and bool(
            np.all(np.isfinite(res.pose_m)) and np.all(res.pose_m >= self.pose_lo) and np.all(res.pose_m <= self.pose_hi))
        if usable:
            # The speed: the pose low-passed (speed_filter_s), differenced over speed_window_s. The FPK's
            # pose scatters by centimetres with the load cells' noise and the ropes' waves; a
            # one-period difference of it would never be "at rest".
            if self.fpk_res is None:
                self.pose_f[:] = res.pose_m
                self.ring[:] = res.pose_m
            elif fresh:
                a = min(1.0, self.period_s / self.p.speed_filter_s)
                self.pose_f += a * (res.pose_m - self.pose_f)
            j = self.samples % self.ring.shape[0]
            old = self.ring[j].copy() if self.samples >= self.ring.shape[0] else None
            self.ring[j] = self.pose_f
            self.samples += 1
            if old is not None:
                self.velocity[:] = (self.pose_f - old) / (self.ring.shape[0] * self.period_s)
                self.speed = float(np.linalg.norm(self.velocity))
            self.pose = res.pose_m.copy()
            self.fpk_res = res
            self.fpk_fail = 0
        else:
            self.fpk_fail += 1
            if self.fpk_fail >= self.lost_cycles:
                return self._fail("estimator", f"cable-break recovery: the estimate on the remaining cables is lost "
                                               f"({self.fpk_fail} cycles: {res.status})")
        # a remaining cable overloaded
        for i in rem:
            ten = float(tensions_N[i])
            if ten > self.peak_N[i]:
                self.peak_N[i] = ten
            self.high[i] = self.high[i] + 1 if ten > self.max_N else 0
            if self.high[i] >= self.overload_cycles:
                return self._fail("overload", f"cable-break recovery: cable {i + 1} overloaded: load cell {ten:.0f} N "
                                              f"above tension.max_N {self.max_N:.0f} N for {self.high[i]} samples")
        try:
            if self.phase == SEARCH:
                for _ in range(self.p.holds_per_cycle if len(rem) == 3 else self.p.ipk_holds_per_cycle):
                    try:
                        next(self._search)
                        self.holds += 1
                    except StopIteration as stop:
                        found = stop.value
                        if found is None:
                            return self._fail("cable-break", "cable-break recovery: no pose the remaining cables "
                                                             "can hold on the way to the safe pose")
                        if found[1] is None:
                            self._hold_lengths(t_s, found[2], tensions_N)
                        else:
                            self._found(t_s, *found)
                        break
            if self.phase == PARK_PLAN:
                why = self._park_plan(t_s)
                if why is not None:
                    return why
            pos, vel, acc = self._sample(t_s)
            for j, i in enumerate(rem):
                self.lengths_cmd[i] = pos[j]
            if self.phase == PARKING or (self.parked and self.park_n):
                self._park_lengths(t_s)
            if self.damper is not None and self.phase in (MOVING, SETTLING, PARK_PLAN, PARKING):
                Tm = self.T_meas
                a_lp = min(1.0, self.period_s / self.p.damper_lowpass_s) if self.p.damper_lowpass_s > 0 else 1.0
                for i in rem:
                    ten = float(tensions_N[i])
                    Tm[i] = ten if not self._lp_started else Tm[i] + a_lp * (ten - Tm[i])
                self._lp_started = True
                Tm[self.broken] = self.target_T[self.broken]
                self.damper.update(Tm, self.target_T, fresh)
                self.damper.apply(self.lengths_cmd)
            if self.phase == MOVING and t_s - self.t_plan >= self.out_traj.duration:
                self._settle(t_s, "at target lengths")
        except RuntimeError as e:
            return self._fail("cable-break", f"cable-break recovery: {e}")
        if self.phase == SETTLING:
            # The tension's steadiness over the hold (running sums over a ring): the quasi-static FPK's
            # pose hardly moves while the lengths are held, whatever the platform does; the load
            # cells see its swing and bounce.
            w = self.t_window
            j = self.tsamples % w
            row = self.tring[j]
            if self.tsamples >= w:
                self.tsum -= row
                self.tsq -= row * row
            tl = self.T_rest
            a_r = min(1.0, self.period_s / self.p.rest_tension_filter_s) if self.p.rest_tension_filter_s > 0 else 1.0
            for i in rem:
                ten = float(tensions_N[i])
                tl[i] = ten if self.tsamples == 0 else tl[i] + a_r * (ten - tl[i])
                row[i] = tl[i]
            self.tsum += row
            self.tsq += row * row
            self.tsamples += 1
            if self.tsamples >= w:
                var = self.tsq / w - (self.tsum / w) ** 2
                self.tension_std = float(math.sqrt(max(0.0, max(var[i] for i in rem))))
            steady = self.tension_std < self.t_limit_N
            if self.rest.update(t_s, self.speed) and steady:
                if self._park_from(t_s):
                    return None
                self.phase = RECOVERED
                self.t_recovered = t_s
                self.outcome = self.outcome or "recovered"
                self.events.append(("recovered", self._figures()))
            elif t_s - self.t_moved > self.p.settle_limit_s:
                return self._fail("cable-break", f"cable-break recovery: not at rest {self.p.settle_limit_s:g} s "
                                                 f"after the motion (speed {self.speed:.2f} m/s, load cells' "
                                                 f"standard deviation up to {self.tension_std:.0f} N)")
        return None

    # ---- redundant remaining cables: to the dock ------------------------------------------------------
    def _park_from(self, t_s: float) -> bool:
        """At rest at the target: with more than 3 remaining cables (still redundant for a point mass)
        and a dock, start the way there (returns True: the rest is not the end yet). The way is the
        straight line from the target to the dock, its holds ``park_spacing_m`` apart computed over the
        next cycles (``ipk_holds_per_cycle`` each), then flown with a jerk-limited profile of the
        distance along it, the lengths interpolated between the holds."""
        if self.dock is None or len(self.remaining) <= 3 or self.parked or self.park_n:
            return False
        if not np.all(np.isfinite(self.target)):   # the lengths were held (no target): from where it rests
            self.target = self.pose.copy()
        d = self.dock - self.target
        dist = float(np.linalg.norm(d))
        if dist < 0.01:
            self.parked = True
            self.outcome = "parked at the dock"
            return False
        nseg = int(math.ceil(dist / self.p.park_spacing_m))
        if nseg + 1 > self.park_L.shape[0]:
            self.outcome = f"recovered; not parked: the way to the dock is longer than the anchors' box ({dist:.1f} m)"
            return False
        self.park_n, self.park_next = nseg, 1
        self.park_unit[:] = d / dist
        self.park_dist = dist
        self.park_L[0] = self.target_lengths
        self.park_T[0] = self.target_T
        self.phase = PARK_PLAN
        self.events.append(("to the dock", {"after_s": round(t_s - self.t0, 3), "from_m": _r(self.target),
                                            "dock_m": _r(self.dock), "distance_m": round(dist, 3),
                                            "holds": nseg}))
        return True

    def _park_plan(self, t_s: float) -> tuple[str, str] | None:
        """One cycle of the way to the dock's holds; once all are known, its profile (phase PARKING)."""
        ws = self.ws[self.broken]
        nseg = self.park_n
        for _ in range(self.p.ipk_holds_per_cycle):
            j = self.park_next
            q = self.target + self.park_unit * min(self.park_dist, j * self.park_dist / nseg)
            r = ws.hold(tuple(q))
            self.holds += 1
            if not r.holdable:
                # the platform stays where it rests: recovered there, not parked
                self.phase = RECOVERED
                self.t_recovered = t_s
                self.outcome = (f"recovered; not parked: the remaining cables cannot hold the way to the dock at "
                                f"{', '.join(f'{v:.2f}' for v in q)} m ({r.status})")
                self.events.append(("recovered", self._figures()))
                return None
            self.park_L[j] = r.lengths_m
            self.park_T[j] = [float(v) if math.isfinite(v) else 0.0 for v in r.tensions_tower_N]
            self.park_next += 1
            if self.park_next > nseg:
                rem = list(self.remaining)
                dL = np.abs(np.diff(self.park_L[:nseg + 1][:, rem], axis=0)).max() / (self.park_dist / nseg)
                slope = max(float(dL), 1e-6)
                inp = self.park_inp
                inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
                inp.target_position, inp.target_velocity, inp.target_acceleration = [self.park_dist], [0.0], [0.0]
                inp.max_velocity = [min(self.p.park_speed_m_s, self.p.v_share * self.v_max / slope)]
                inp.max_acceleration = [min(self.p.park_accel_m_s2, self.p.a_share * self.a_max / slope)]
                inp.max_jerk = [self.p.jerk_m_s3]
                res = calculate(self.park_otg, inp, self.park_traj)
                if res not in _OK:
                    return self._fail("cable-break", f"cable-break recovery: ruckig on the way to the dock: {res}")
                self.t_park = float(t_s)
                self.phase = PARKING
                self.events.append(("parking", {"after_s": round(t_s - self.t0, 3),
                                                "motion_s": round(float(self.park_traj.duration), 3)}))
                break
        return None

    def _park_lengths(self, t_s: float) -> None:
        """The lengths (and the damper's reference tensions) on the way to the dock at ``t_s``."""
        nseg = self.park_n
        if self.phase == PARKING:
            tau = min(max(t_s - self.t_park, 0.0), self.park_traj.duration)
            s = self.park_traj.at_time(tau)[0][0]
            x = min(max(s / self.park_dist * nseg, 0.0), float(nseg))
        else:
            x = float(nseg)
        j = min(int(x), nseg - 1)
        f = x - j
        La, Lb, Ta, Tb = self.park_L[j], self.park_L[j + 1], self.park_T[j], self.park_T[j + 1]
        for i in self.remaining:
            self.lengths_cmd[i] = La[i] + f * (Lb[i] - La[i])
            self.target_T[i] = Ta[i] + f * (Tb[i] - Ta[i])
        if self.phase == PARKING and t_s - self.t_park >= self.park_traj.duration:
            self.phase = SETTLING
            self.parked = True
            self.outcome = "parked at the dock"
            self.target = self.dock.copy()
            self.target_lengths[:] = self.park_L[nseg]
            self._settle(t_s, "at the dock's lengths")

    def _settle(self, t_s: float, step: str) -> None:
        """The motion has ended at ``t_s``: phase SETTLING, the rest criterion and its load cells' ring
        started afresh; the event ``step``."""
        self.phase = SETTLING
        self.t_moved = t_s
        self.rest.reset()
        self.tsamples = 0
        self.tsum[:] = 0.0
        self.tsq[:] = 0.0
        self.tension_std = math.inf          # (the window fills afresh: no verdict from the last rest)
        self.events.append((step, {"after_s": round(t_s - self.t0, 3), "pose_m": _r(self.pose)}))

    def _found(self, t_s: float, target, hold, detail: str) -> None:
        self.target = np.array(target, dtype=float)
        self.target_lengths[:] = hold.lengths_m
        self.target_T = [float(v) if math.isfinite(v) else 0.0 for v in hold.tensions_tower_N]
        self.target_detail = detail
        rem = self.remaining
        pos, vel, acc = self._sample(t_s)
        # The lengths' limits do not bound the platform's motion: three cables shortened by 0.08 m lift it
        # 2 m (the pose is that sensitive to them near the remaining workspace's edge). So the motion
        # takes at least the pose's distance at platform_speed_m_s.
        dist = float(np.linalg.norm(self.target - self.pose)) if np.all(np.isfinite(self.pose)) else 0.0
        self._plan(t_s, pos, vel, acc, [float(hold.lengths_m[i]) for i in rem],
                   dist / self.p.platform_speed_m_s if self.p.platform_speed_m_s > 0.0 else 0.0)
        self.phase = MOVING
        self.events.append(("target", {"target_m": _r(self.target), "detail": detail, "holds": self.holds,
                                       "after_s": round(t_s - self.t0, 3),
                                       "motion_s": round(float(self.out_traj.duration), 3),
                                       "tensions_N": [round(float(hold.tensions_N[i]), 1) for i in rem]}))

    def _hold_lengths(self, t_s: float, detail: str, tensions_N: Sequence[float]) -> None:
        """No target without paying out: the lengths brake to rest (the profile of :meth:`begin`, not
        re-planned) and are held there; the platform swings to wherever they hold it (the target pose
        is not known: NaN). The damper's reference is the load cells now (its high-pass takes the
        static difference out)."""
        self.target = np.full(3, math.nan)
        end = self.out_traj.at_time(self.out_traj.duration)[0]
        for j, i in enumerate(self.remaining):
            self.target_lengths[i] = end[j]
            self.target_T[i] = float(tensions_N[i])
        self.target_detail = detail
        self.phase = MOVING
        self.events.append(("target", {"target_m": None, "detail": detail, "holds": self.holds,
                                       "after_s": round(t_s - self.t0, 3),
                                       "motion_s": round(float(self.out_traj.duration - (t_s - self.t_plan)), 3)}))

    def _fail(self, kind: str, reason: str) -> tuple[str, str]:
        self.phase = FAILED
        self.outcome = "fallback: " + reason
        self.events.append(("fallback", {"kind": kind, "reason": reason, **self._figures()}))
        return kind, reason

    def cancel(self, reason: str) -> None:
        """The recovery ends without its outcome (a second fault quick-stopped every drive)."""
        if self.active:
            self.phase = FAILED
            self.outcome = "fallback: " + reason
            self.events.append(("fallback", {"kind": "fault", "reason": reason, **self._figures()}))

    def _figures(self) -> dict[str, Any]:
        return {"pose_m": _r(self.pose), "target_m": _r(self.target),
                "distance_m": _f(float(np.linalg.norm(self.pose - self.target))),
                "speed_m_s": _f(self.speed),
                "peak_tensions_N": [round(self.peak_N[i], 1) for i in self.remaining]}

    def summary(self) -> dict[str, Any] | None:
        """run.json's ``recovery`` (null when no recovery began)."""
        if self.phase == IDLE:
            return None
        return {"cable": self.broken + 1, "outcome": self.outcome or self.phase, "start_pose_m": _r(self.start_pose),
                "target_m": _r(self.target), "target_detail": self.target_detail, "pose_m": _r(self.pose),
                "mass_kg": _f(self.mass_kg), "holds_evaluated": self.holds,
                "motion_end_after_s": _f(self.t_moved - self.t0), "recovered_after_s": _f(self.t_recovered - self.t0),
                "peak_tensions_N": {str(i + 1): round(self.peak_N[i], 1) for i in self.remaining}}


def _f(v: float) -> float | None:
    return round(float(v), 4) if math.isfinite(v) else None


def _r(a) -> list | None:
    a = np.asarray(a, dtype=float)
    return [round(float(v), 4) for v in a] if np.all(np.isfinite(a)) else None
