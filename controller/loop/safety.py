"""Safety supervision: what the cables and sensors do, checked every cycle; a detection stops in control.

The CiA 402 master (:mod:`controller.loop.supervision`) watches the drives' own states. This module
watches what the drives cannot see: the load cells, the encoders against what the servos must have
done, the estimator's innovations, the mass the robot carries against what the remaining path can
hold, and the plausibility of the TPDOs the controller reads. Every detection ends in the group's
coordinated stop (every drive quick-stopped in the cycle of the detection) with a fault entry of a
``kind`` (cli.md), the drive's ``node`` (0 = run-wide) and a one-line ``reason``:

``cable-break``  drive i's load cell fell below ``tension.slack_N`` from above the midpoint of slack_N
                 and ``tension.min_N`` (the allocation's lower bound) within
                 ``safety.break_window_ms`` (a collapse), or is below slack_N while the estimator's
                 window is over its bound (the lengths and tensions disagree), for ``break_debounce_ms``;
``slack``        below ``tension.slack_N`` for ``slack_debounce_ms`` (without the collapse);
``overload``     above ``tension.max_N`` for ``overload_debounce_ms``;
``encoder``      the drive follows its target (statusword bit 12, no following error) while its
                 count stands still for ``encoder_debounce_ms`` as its targets move by more than
                 ``encoder_freeze_m`` (frozen), or while its measured motion over ``encoder_window_ms``
                 differs from the motion of its targets (what the servo must have done,
                 ``CSP_DELAY_CYCLES`` later) by more than ``encoder_tolerance_m`` plus two cycles of the
                 targets' motion at each end of the window (a reading may come a period or two late),
                 for ``encoder_debounce_ms`` (slipping);
``estimator``    the mean of the Kalman filter's normalised innovation squared over
                 ``estimator_window_ms`` above its chi-square bound (3 dof x samples, false-alarm
                 probability ``estimator_false_alarm``) times ``estimator_nis_scale`` (the filter's
                 known inconsistency on the real robot) for ``estimator_debounce_ms``, when no single
                 drive can be blamed (a drive with a tension or encoder symptom is named instead);
``capacity``     the mass the load cells show (the static vertical balance of the measured tensions, or
                 the estimator's ``mass_estimate`` when that is larger), averaged over
                 ``capacity_window_ms`` and raised by ``capacity_margin``, exceeds what the remaining
                 path can carry under the tension bounds (:class:`CapacityTable`, computed before
                 motion), for ``capacity_debounce_ms``; before motion the run is refused;
``tpdo``         more than ``tpdo_reject_limit`` TPDOs of one drive rejected as implausible
                 (:meth:`controller.loop.can_io.CanIO.set_plausibility`) within ``tpdo_reject_window_ms``.

Only fresh samples count (a TPDO that did not arrive this cycle neither advances nor resets a
debounce counter). The last line of defence, :meth:`SafetyMonitor.clamp`, limits every commanded
target's step to the drive's speed and acceleration limits, whatever was read.

Real-time: every buffer is allocated in the constructor; :meth:`SafetyMonitor.step` does a fixed
amount of arithmetic per drive (ring buffers, counters), no allocation, no I/O. The capacity table
is computed before motion (IPK solves along the path), never in the loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from protocol import cia402

#: The CSP pipeline: a target sent after SYNC_k is reached at SYNC_{k+2} (can-protocol.md 1.7).
CSP_DELAY_CYCLES = 2
#: Cycles after one with a missing TPDO whose NIS is not counted: the filter updated on a stale
#: length there, and its innovations take a few updates to settle (115, 52, 19, 5 on the rig).
ESTIMATOR_RECOVERY_CYCLES = 5


def cycles_for(ms: float, period_s: float) -> int:
    """A time in ms as whole cycles, rounded up, at least 1."""
    return max(1, int(math.ceil(float(ms) / 1000.0 / period_s - 1e-9)))


@dataclass(frozen=True)
class SafetyLimits:
    """The thresholds of the robot description in cycles, counts and N (:meth:`from_robot`)."""

    period_s: float
    slack_N: float
    max_N: float
    taut_N: float                   # a reading above this is "taut" (the collapse of a break starts above it)
    slack_cycles: int
    overload_cycles: int
    break_cycles: int
    break_window_cycles: int
    encoder_window_cycles: int
    encoder_tolerance_counts: float
    freeze_counts: float            # targets' motion under a standing count that means frozen
    encoder_cycles: int
    estimator_window_cycles: int
    estimator_bound: float          # bound on the window's mean NIS
    estimator_cycles: int
    capacity_margin: float
    capacity_window_cycles: int
    capacity_cycles: int
    reject_limit: int
    reject_window_cycles: int
    max_step_counts: float          # TPDO plausibility: counts per cycle
    max_rise_N: float               # TPDO plausibility: N per cycle
    clamp_step_counts: float        # commanded target: counts per cycle (drive.max_speed_m_s)
    clamp_accel_counts: float       # commanded target: change of the step per cycle (drive.max_accel_m_s2)

    @classmethod
    def from_robot(cls, robot: Any, period_s: float) -> "SafetyLimits":
        from scipy.stats import chi2

        from protocol.units import scaling_from_robot

        s = robot.section("safety")
        t = robot.section("tension")
        d = robot.section("drive")
        cpm = scaling_from_robot(robot).counts_per_metre
        c = lambda key: cycles_for(float(s[key]), period_s)  # noqa: E731
        nw = c("estimator_window_ms")
        # The chi-square bound of the window mean, times the filter's known inconsistency on a real
        # (swinging) robot: its measurement noise is the static FPK's, the dynamic plant's scatter is larger.
        bound = float(s["estimator_nis_scale"]) * float(chi2.isf(float(s["estimator_false_alarm"]), 3 * nw)) / nw
        v, a = float(d["max_speed_m_s"]), float(d["max_accel_m_s2"])
        return cls(
            period_s=period_s, slack_N=float(t["slack_N"]), max_N=float(t["max_N"]),
            taut_N=0.5 * (float(t["slack_N"]) + float(t["min_N"])),
            slack_cycles=c("slack_debounce_ms"), overload_cycles=c("overload_debounce_ms"),
            break_cycles=c("break_debounce_ms"), break_window_cycles=c("break_window_ms"),
            encoder_window_cycles=c("encoder_window_ms"),
            encoder_tolerance_counts=float(s["encoder_tolerance_m"]) * cpm,
            freeze_counts=float(s["encoder_freeze_m"]) * cpm, encoder_cycles=c("encoder_debounce_ms"),
            estimator_window_cycles=nw, estimator_bound=bound, estimator_cycles=c("estimator_debounce_ms"),
            capacity_margin=float(s["capacity_margin"]), capacity_window_cycles=c("capacity_window_ms"),
            capacity_cycles=c("capacity_debounce_ms"),
            reject_limit=int(s["tpdo_reject_limit"]), reject_window_cycles=c("tpdo_reject_window_ms"),
            max_step_counts=float(s["tpdo_speed_factor"]) * v * period_s * cpm,
            max_rise_N=float(s["tpdo_tension_rate_N_s"]) * period_s,
            clamp_step_counts=v * period_s * cpm, clamp_accel_counts=a * period_s * period_s * cpm,
        )


# ---- capacity ---------------------------------------------------------------------------------------

class CapacityTable:
    """The largest end-effector mass each sample of the path can carry under the tension bounds.

    Samples every ``step_s`` of trajectory time and at every leg's ends; each sample's capacity is
    found by bisection on the mass with the controller's IPK and the trajectory's feasibility check
    (workspace, convergence, ``tension.min_N`` <= tensions <= ``tension.max_N``). ``remaining(t)`` is
    then O(1) amortised: the suffix minimum from the sample at or after ``t``.
    """

    def __init__(self, model: Any, method: str, traj: Any, step_s: float = 4.0, rel_tol: float = 0.01,
                 max_factor: float = 20.0) -> None:
        from controller.mechanics.ipk import make_ipk

        self.mass0 = float(model.mass)
        self.bounded = math.isfinite(float(model.Tmax))
        times: list[float] = []
        labels: list[str] = []
        for leg in traj.legs:
            times.append(leg.t0)
            labels.append(traj.waypoint_label(leg.first_waypoint))
            n = max(1, int(math.ceil(leg.t_total / step_s)))
            for m in range(1, n):
                times.append(leg.t0 + leg.t_total * m / n)
                labels.append(f"the segment from {traj.waypoint_label(leg.first_waypoint)} to "
                              f"{traj.waypoint_label(leg.last_waypoint)}")
        if traj.legs:
            times.append(traj.duration_s)
            labels.append(traj.waypoint_label(traj.legs[-1].last_waypoint))
        else:
            times.append(0.0)
            labels.append(traj.waypoint_label(0))
        self.times = np.array(times)
        self.labels = labels
        self.poses = np.array([traj.pose_at(t) for t in times], dtype=float)
        self.capacity_kg = np.full(len(times), math.inf)
        if self.bounded:
            cache: dict[float, Any] = {}
            tmin, tmax = float(model.Tmin), float(model.Tmax)

            def feasible(mass: float, pose: np.ndarray) -> bool:
                # Only the tension bounds decide (the path's geometry was checked before): a solve that
                # stops short of the offline tolerance but holds the equilibrium within 1 N counts.
                ipk = cache.get(mass)
                if ipk is None:
                    ipk = cache[mass] = make_ipk(model.replace(mass=mass), method, max_iter=40)
                try:
                    res = ipk.solve(pose)
                except (ValueError, ArithmeticError, np.linalg.LinAlgError):
                    return False
                T = np.asarray(res.tensions_N, dtype=float)
                if not np.all(np.isfinite(T)) or not (res.converged or res.equilibrium_residual_N < 1.0):
                    return False
                return bool(T.min() >= tmin - 1e-3 and T.max() <= tmax + 1e-3)

            grid = rel_tol * self.mass0   # masses on a grid, so the per-mass IPK checkers are reused
            for j, p in enumerate(self.poses):
                lo = self.mass0
                if not feasible(lo, p):
                    self.capacity_kg[j] = 0.0
                    continue
                hi = 2.0 * lo
                while hi <= max_factor * self.mass0 and feasible(hi, p):
                    lo, hi = hi, 2.0 * hi
                if hi > max_factor * self.mass0:
                    self.capacity_kg[j] = lo     # carries at least this much: enough for any payload here
                    continue
                while hi - lo > grid:
                    mid = round(0.5 * (lo + hi) / grid) * grid
                    if mid <= lo or mid >= hi:
                        break
                    if feasible(mid, p):
                        lo = mid
                    else:
                        hi = mid
                self.capacity_kg[j] = lo
        # suffix minimum and where it is
        n = len(times)
        self.suffix_min = np.empty(n)
        self.suffix_arg = np.empty(n, dtype=int)
        best, arg = math.inf, n - 1
        for j in range(n - 1, -1, -1):
            if self.capacity_kg[j] <= best:
                best, arg = float(self.capacity_kg[j]), j
            self.suffix_min[j] = best
            self.suffix_arg[j] = arg
        self._ptr = 0

    def remaining(self, t: float) -> tuple[float, int]:
        """(capacity kg, sample index of the bound) of the path from trajectory time ``t`` on."""
        times = self.times
        n = len(times)
        # the sample the effector last passed still bounds the part of the path it is on
        while self._ptr + 1 < n and times[self._ptr + 1] <= t:
            self._ptr += 1
        return float(self.suffix_min[self._ptr]), int(self.suffix_arg[self._ptr])

    def describe(self, j: int) -> str:
        p = self.poses[j]
        return f"{self.labels[j]} ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f})"


def _floats(v) -> list:
    """The values of an ndarray or sequence as a list of Python floats (cheap to index)."""
    return v.tolist() if hasattr(v, "tolist") else list(v)


def static_mass_kg(res: Any, tensions: Sequence[float], model: Any) -> float:
    """The end-effector mass (kg) the measured tower tensions hold in static vertical balance.

    ``res`` is the controller's IPK result near the current pose (its catenaries give each cable's
    direction at the tower: horizontal ``H_N``, vertical ``V_N`` at the end-effector end, and the
    tower tension). Each measured tower tension is split in the model cable's proportions; the
    towers' vertical loads minus the cables' own weights (w x unstretched length) hold the
    end-effector's weight against the external force's z component. NaN when it cannot be formed.
    """
    if res is None:
        return math.nan
    V, L, Tt, T = _floats(res.V_N), _floats(res.lengths_m), _floats(res.tensions_tower_N), _floats(tensions)
    w = float(model.w)
    total = 0.0
    for i in range(len(T)):
        t_model = Tt[i]
        if not (t_model > 0.0) or not math.isfinite(t_model):
            return math.nan
        Li = L[i]
        total += float(T[i]) * ((V[i] + w * Li) / t_model) - w * Li
    return (total + float(model.external_force[2])) / float(model.g)


# ---- the monitor --------------------------------------------------------------------------------------

class SafetyMonitor:
    """The per-cycle checks (see the module docstring). Build once per run, before the cyclic phase."""

    def __init__(self, node_ids: Sequence[int], limits: SafetyLimits, model: Any = None,
                 capacity: CapacityTable | None = None) -> None:
        self.node_ids = list(node_ids)
        self.n = n = len(self.node_ids)
        self.lim = lim = limits
        self.model = model
        self.capacity = capacity
        # tension
        self.low = [0] * n
        self.high = [0] * n
        self.taut_cycle = [-(10**9)] * n     # last fresh sample above taut_N
        # encoder: rings of the targets sent (counts, float) and the positions read (NaN: not fresh).
        # (The rings are lists of per-cycle lists: indexing a float from Python costs a third of numpy's.)
        self._tw = lim.encoder_window_cycles + CSP_DELAY_CYCLES + 1
        self._pw = lim.encoder_window_cycles + 1
        self.tgt_ring = [[math.nan] * n for _ in range(self._tw)]
        self.pos_ring = [[math.nan] * n for _ in range(self._pw)]
        self.follow_ring = [[False] * n for _ in range(self._tw)]
        self.enc = [0] * n
        self.enc_drift = [0.0] * n           # last drift, counts
        # frozen encoder: fresh samples in a row with the same count, and the targets' motion meanwhile
        self.same = [0] * n
        self.moved = [0.0] * n
        self._last_pos = [0] * n
        # estimator
        self.nis_ring = [math.nan] * lim.estimator_window_cycles
        self.nis_sum = 0.0
        self.nis_valid = 0
        self.est = 0
        self.blind = 0
        self.nis_mean = math.nan
        self._stale_k = -(10**9)             # last cycle with a TPDO missing
        # capacity
        self.mass_ring = [math.nan] * lim.capacity_window_cycles
        self.mass_sum = 0.0
        self.mass_valid = 0
        self.cap = 0
        self.mass_kg = math.nan              # window mean
        # tpdo rejections: ring of each drive's cumulative count per cycle
        self.rej_ring = [[0] * n for _ in range(lim.reject_window_cycles + 1)]
        # commanded-target clamp
        self.safe_targets = [0] * n
        self._prev_t = [0.0] * n
        self._prev_step = [0.0] * n
        self._clamp_valid = False
        self.clamped = 0                     # cycles in which a target was clamped
        self.k = -1

    # ---- the last line: commanded targets within the drives' limits ---------------------------------
    def rearm(self) -> None:
        """Every window and debounce counter back to its start (the service's ``reset`` after a fault)."""
        self.__init__(self.node_ids, self.lim, self.model, self.capacity)  # type: ignore[misc]

    def clamp(self, targets: Sequence[int], active: bool) -> list[int]:
        """``targets`` with each step limited to the drive's speed and acceleration (counts per cycle);
        returns the preallocated list that must be sent. ``active`` False (stop phases, whose drives
        ramp down on their own) passes the targets through and restarts the limiter."""
        out = self.safe_targets
        if not active or not self._clamp_valid:
            for i in range(self.n):
                out[i] = int(targets[i])
                self._prev_t[i] = float(targets[i])
                self._prev_step[i] = 0.0
            self._clamp_valid = active
            return out
        vmax, amax = self.lim.clamp_step_counts, self.lim.clamp_accel_counts
        hit = False
        for i in range(self.n):
            prev = self._prev_t[i]
            step = float(targets[i]) - prev
            ps = self._prev_step[i]
            # +1 count: the targets are rounded to whole counts, a smooth motion's steps jitter by one
            lo, hi = ps - amax - 1.0, ps + amax + 1.0
            if lo < -vmax:
                lo = -vmax
            if hi > vmax:
                hi = vmax
            if step < lo or step > hi:
                step = lo if step < lo else hi
                hit = True
                t = int(round(prev + step))
                step = t - prev
            else:
                t = int(targets[i])
            out[i] = t
            self._prev_t[i] = float(t)
            self._prev_step[i] = step
        self.clamped += hit
        return out

    @property
    def last_steps(self) -> list[float]:
        """Each drive's last target step through the clamp, counts per cycle (the commanded rate)."""
        return list(self._prev_step)

    # ---- one cycle ----------------------------------------------------------------------------------------
    def step(self, k: int, running: bool, io: Any, cyc: Any, t_traj: float) -> tuple[str, int, str] | None:
        """The checks of cycle ``k`` after the compute; returns the first detection as
        (kind, node id or 0, reason), else None. ``running``: the drives are in the motion phase
        (OPERATION ENABLED, following); ``t_traj``: trajectory time, s (capacity's remaining path)."""
        lim = self.lim
        n = self.n
        self.k = k
        ids = self.node_ids
        T = cyc.tensions
        found: tuple[str, int, str] | None = None
        # -- estimator window (every cycle, so the other checks can consult it) -----------------------
        j = k % lim.estimator_window_cycles
        old = self.nis_ring[j]
        if old == old:  # not NaN
            self.nis_sum -= old
            self.nis_valid -= 1
        nis = float(cyc.estimator.nis)
        # Only cycles whose every TPDO is fresh: with a lost or late TPDO the estimator measured a
        # stale length (the drive moved meanwhile), which is the bus's fault, not a disagreement.
        for i in range(n):
            if io.tpdo_cycle[i] != k:
                self._stale_k = k
        # ... and the filter's few cycles of recovery after one (it updated on the stale pose)
        usable = k - self._stale_k > ESTIMATOR_RECOVERY_CYCLES
        # The payload estimator predicts with the measured cable forces; in a cycle whose load cells
        # it gated out (they disagree with the lengths: an unmodelled force such as wind, or a bad
        # cell) its innovation measures that force, not the pose: such cycles are not counted
        # (a lasting disagreement is its latch, checked below).
        gated = not getattr(cyc.estimator, "load_cells_consistent", True)
        if running and usable and not gated and nis == nis and math.isfinite(nis):
            self.nis_ring[j] = nis
            self.nis_sum += nis
            self.nis_valid += 1
        else:
            self.nis_ring[j] = math.nan
        full = self.nis_valid >= (lim.estimator_window_cycles + 1) // 2
        self.nis_mean = self.nis_sum / self.nis_valid if self.nis_valid else math.nan
        est_over = full and self.nis_mean > lim.estimator_bound
        # -- per drive: tension, encoder -----------------------------------------------------------------
        pj = k % self._pw
        tj = k % self._tw
        pj0 = (k - lim.encoder_window_cycles) % self._pw
        d = CSP_DELAY_CYCLES
        tj1 = (k - d) % self._tw
        tj0 = (k - d - lim.encoder_window_cycles) % self._tw
        fe_bit = cia402.SW_FOLLOWING_ERROR
        follows_bit = cia402.SW_FOLLOWS_COMMAND
        rj = k % len(self.rej_ring)
        rj0 = (k + 1) % len(self.rej_ring)
        # this cycle's rows of the rings
        rej_k, rej_0 = self.rej_ring[rj], self.rej_ring[rj0]
        fol_k, fol_1, fol_0 = self.follow_ring[tj], self.follow_ring[tj1], self.follow_ring[tj0]
        pos_k, pos_0 = self.pos_ring[pj], self.pos_ring[pj0]
        tgt_1, tgt_0, tgt_p = self.tgt_ring[tj1], self.tgt_ring[tj0], self.tgt_ring[(k - d - 1) % self._tw]
        tgt_0p = self.tgt_ring[(k - d - lim.encoder_window_cycles - 1) % self._tw]
        # (locals: the loop below runs for every drive every cycle)
        low, high, taut, same, moved = self.low, self.high, self.taut_cycle, self.same, self.moved
        last_pos, enc, enc_drift = self._last_pos, self.enc, self.enc_drift
        slack_N, taut_N, max_N = lim.slack_N, lim.taut_N, lim.max_N
        tpr, tpc, sws, poss = io.tpdo_rejected, io.tpdo_cycle, io.statusword, io.position
        Tl = T.tolist() if hasattr(T, "tolist") else T
        for i in range(n):
            nid = ids[i]
            # TPDO rejections within the window
            rej_k[i] = tpr[i]
            if found is None and rej_k[i] - rej_0[i] >= lim.reject_limit and k >= 0:
                found = ("tpdo", nid, f"drive {nid}: {int(rej_k[i] - rej_0[i])} TPDOs rejected "
                                      f"as implausible within {lim.reject_window_cycles} cycles")
            fresh = tpc[i] == k
            sw = sws[i]
            follows = running and bool(sw & follows_bit) and not (sw & fe_bit)
            fol_k[i] = follows
            pos_k[i] = float(poss[i]) if fresh else math.nan
            if not fresh:
                continue
            ten = float(Tl[i])
            if not running:
                if ten >= taut_N:
                    taut[i] = k
                continue
            # tension: slack / break / overload
            if ten < slack_N:
                low[i] += 1
                collapse = k - taut[i] <= lim.break_window_cycles + low[i]
                if low[i] >= lim.break_cycles and (collapse or est_over):
                    why = (f"fell from above {lim.taut_N:.0f} N within {lim.break_window_cycles} cycles"
                           if collapse else f"estimator NIS window mean {self.nis_mean:.1f} > bound {lim.estimator_bound:.2f}")
                    det = ("cable-break", nid, f"drive {nid}: cable break: load cell {ten:.0f} N, below tension.slack_N "
                                              f"{lim.slack_N:.0f} N for {low[i]} samples; it {why}")
                    if found is None or found[0] in ("slack", "tpdo"):
                        found = det
                elif low[i] >= lim.slack_cycles and found is None:
                    found = ("slack", nid, f"drive {nid}: slack cable: load cell {ten:.0f} N below tension.slack_N "
                                           f"{lim.slack_N:.0f} N for {low[i]} samples")
            else:
                low[i] = 0
                if ten >= taut_N:
                    taut[i] = k
            if ten > max_N:
                high[i] += 1
                if high[i] >= lim.overload_cycles and found is None:
                    found = ("overload", nid, f"drive {nid}: overload: load cell {ten:.0f} N above tension.max_N "
                                              f"{lim.max_N:.0f} N for {high[i]} samples")
            else:
                high[i] = 0
            # frozen encoder: the count stands still while the targets (what the servo follows) move
            pos = poss[i]
            g1, g0 = tgt_1[i], tgt_0[i]
            gp = tgt_p[i]
            if pos == last_pos[i] and follows and g1 == g1 and gp == gp:
                same[i] += 1
                moved[i] += abs(g1 - gp)
                if (same[i] >= lim.encoder_cycles and moved[i] > lim.freeze_counts
                        and found is None):
                    found = ("encoder", nid, f"drive {nid}: encoder frozen: the same count {pos} for {same[i]} "
                                             f"samples while its targets moved {moved[i]:.0f} counts (drive following, "
                                             f"no following error)")
            else:
                same[i] = 0
                moved[i] = 0.0
            last_pos[i] = pos
            # slipping encoder: measured motion over the window against the targets' (CSP delay later)
            p1, p0 = pos_k[i], pos_0[i]
            ok = (p0 == p0 and g1 == g1 and g0 == g0 and fol_1[i] and fol_0[i]
                  and follows)
            if ok:
                drift = (g1 - g0) - (p1 - p0)
                enc_drift[i] = drift
                # A reading may come a period or two late (a TPDO delayed across the next SYNC counts
                # as fresh there): allow two cycles of the targets' motion at either end of the window.
                g0p = tgt_0p[i]
                allow = lim.encoder_tolerance_counts + 2.0 * (abs(g1 - gp) + abs(g0 - g0p)) if (
                    gp == gp and g0p == g0p) else math.inf
                if abs(drift) > allow:
                    enc[i] += 1
                    if enc[i] >= lim.encoder_cycles and found is None:
                        found = ("encoder", nid, f"drive {nid}: encoder disagrees with the servo: it moved "
                                                 f"{p1 - p0:+.0f} counts in {lim.encoder_window_cycles} cycles while "
                                                 f"its targets moved {g1 - g0:+.0f} (drive following, no following error)")
                else:
                    enc[i] = 0
        # -- estimator: run-wide, when no drive is to blame --------------------------------------------
        if est_over and running:
            self.est += 1
            if self.est >= lim.estimator_cycles and found is None:
                blame = -1
                for i in range(n):
                    if self.low[i] > 0 or self.high[i] > 0 or self.enc[i] > 0:
                        blame = i
                        break
                if blame < 0:
                    found = ("estimator", 0, f"estimator: normalised innovation squared, mean {self.nis_mean:.1f} over "
                                             f"{lim.estimator_window_cycles} cycles, above its chi-square bound "
                                             f"{lim.estimator_bound:.2f} for {self.est} cycles")
        else:
            self.est = 0
        # -- estimator: blind, or its load cells ruled out ---------------------------------------------
        # A pose the FPK cannot find at all (no measurement while every TPDO is fresh) leaves the
        # NIS window empty, so the window above never fills: count those cycles on their own.
        est = cyc.estimator
        measured = bool(getattr(est, "measured", getattr(est, "fpk_converged", True)))
        if running and usable and not measured:
            self.blind += 1
            # (the window plus the estimator's debounce). A platform the load cells weigh well above
            # the model's mass makes the FPK at the model's mass fail too: that is the capacity
            # check's to name (it weighs from the tensions alone), not an estimator fault.
            model_m = float(getattr(self.model, "mass", math.nan))
            heavy = self.mass_kg == self.mass_kg and model_m == model_m and self.mass_kg > model_m * (1.0 + lim.capacity_margin)
            if self.blind >= lim.estimator_window_cycles + lim.estimator_cycles and found is None and not heavy:
                found = ("estimator", 0, f"estimator: no pose measurement for {self.blind} cycles with every TPDO "
                                         f"fresh (the FPK finds no pose of the model for the measured lengths)")
        else:
            self.blind = 0
        # The payload estimator latches the load cells out when they disagree with the lengths for
        # its hold time: no pose of the model explains both. It then runs on the lengths alone, which
        # cannot show that disagreement any more, and the mass and capacity checks lose their input:
        # the robot stops rather than going on without its load cells.
        if running and getattr(est, "load_cells_latched", False) and found is None:
            found = ("estimator", 0, f"estimator: the load cells disagree with the lengths (consistency "
                                     f"{getattr(est, 'load_cell_stat', math.nan):.1f} sd over its gate for "
                                     f"{getattr(est, '_hold_cycles', 0)} cycles): no pose of the model explains both")
        # -- capacity -------------------------------------------------------------------------------------
        if running and self.capacity is not None and self.capacity.bounded:
            m = self.mass_now(cyc)
            cj = k % lim.capacity_window_cycles
            old = self.mass_ring[cj]
            if old == old:
                self.mass_sum -= old
                self.mass_valid -= 1
            if m == m and math.isfinite(m):
                self.mass_ring[cj] = m
                self.mass_sum += m
                self.mass_valid += 1
            else:
                self.mass_ring[cj] = math.nan
            if self.mass_valid >= (lim.capacity_window_cycles + 1) // 2:
                self.mass_kg = self.mass_sum / self.mass_valid
                cap, where = self.capacity.remaining(t_traj)
                if self.mass_kg * (1.0 + lim.capacity_margin) > cap:
                    self.cap += 1
                    if self.cap >= lim.capacity_cycles and found is None:
                        found = ("capacity", 0, self.capacity_reason(self.mass_kg, cap, where))
                else:
                    self.cap = 0
        return found

    def record_targets(self, k: int, targets: Sequence[int]) -> None:
        """The targets actually sent in cycle ``k`` (after :meth:`clamp`), for the encoder check."""
        row = self.tgt_ring[k % self._tw]
        for i in range(self.n):
            row[i] = float(targets[i])

    def mass_now(self, cyc: Any) -> float:
        """The mass the load cells show this cycle, kg: the static vertical balance of the measured
        tensions (:func:`static_mass_kg`), or the estimator's ``mass_estimate`` (the payload estimation)
        when that is larger. The larger of the two: with ``--mass-estimation off`` the estimator's
        value is the model's constant, which must not hide a payload from the capacity check."""
        m_static = static_mass_kg(getattr(cyc, "last_res", None), cyc.tensions, self.model)
        m = getattr(cyc.estimator, "mass_estimate", None)
        try:
            m = float(m) if m is not None else math.nan
        except (TypeError, ValueError):
            m = math.nan
        if math.isfinite(m) and not m_static >= m:  # (a NaN static balance gives the estimate)
            return m
        return m_static

    def capacity_reason(self, mass_kg: float, cap_kg: float, where: int) -> str:
        lim = self.lim
        model = self.model
        return (f"capacity: the load cells show {mass_kg:.0f} kg (+{100 * lim.capacity_margin:.0f} % margin), the "
                f"remaining path carries at most {cap_kg:.0f} kg under tension.max_N {float(model.Tmax):.0f} N "
                f"(tension.min_N {float(model.Tmin):.0f} N): {self.capacity.describe(where)}")

    def summary(self, io: Any) -> dict[str, Any]:
        """Counts for run.json: TPDOs rejected / of the wrong length per node, clamped cycles."""
        return {
            "tpdo_rejected": {str(nid): int(io.tpdo_rejected[i]) for i, nid in enumerate(self.node_ids)},
            "tpdo_bad_length": {str(nid): int(io.tpdo_bad_length[i]) for i, nid in enumerate(self.node_ids)},
            "bad_frames": int(io.bad_frames),
            "targets_clamped_cycles": int(self.clamped),
            "estimator_bound": self.lim.estimator_bound,
            "mass_from_load_cells_kg": None if not math.isfinite(self.mass_kg) else round(self.mass_kg, 1),
        }
