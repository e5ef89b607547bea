"""After a fault stop: keep recording until the platform is at rest, so that a stop's outcome is on record.

A fault quick-stops every drive (:meth:`controller.loop.supervision.DriveGroup.quick_stop_all`); the
drives then hold their lengths (the power stage off, the holding brakes closed). What matters next is
what the *platform* does: after a cable break it swings on the remaining cables and may fall into the
pond (issue 25). The run therefore goes on cycling after the drives have stopped (SYNC, reads, records;
no new motion command: the drives keep the controlwords and targets of the stop) for as long as the
plant's truth (the embedded rig's :class:`winch_emulator.plant_truth.PlantTruth`, read through the
runner's ``truth`` callable) shows the platform moving:

- until it is **at rest**: its speed under :data:`REST_SPEED_M_S` held for :data:`REST_HOLD_S` of
  plant time (:class:`RestCriterion`), or
- :data:`LIMIT_S` of plant time after the fault, whichever comes first, or
- at once on SIGINT / SIGTERM (the records so far are kept), or when the truth stops coming
  (:data:`TRUTH_LOST_S` without one).

Without truth (real drives, an emulator in another process) nothing is known about the platform and
the run ends when the drives have stopped, as before. Times are plant time: on the embedded rig the
plant advances one period per SYNC, so the runner passes the SYNC count times the period.

:class:`PostFaultRecording` also keeps the figures of the stop's outcome (lowest z after the fault,
each tower's peak tension, the pose where it ends, ...) for events.jsonl and run.json's summary
(``post_fault``). Its per-cycle :meth:`~PostFaultRecording.step` allocates nothing of note and does no
I/O: it returns the event to record when the recording starts or ends.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: The platform is at rest once its speed stays under this (m/s) ...
REST_SPEED_M_S = 0.05
#: ... for this long (s of plant time).
REST_HOLD_S = 1.0
#: The recording ends at the latest this long after the fault (s of plant time).
LIMIT_S = 60.0
#: A recording whose truth has not come for this long (s) ends (nothing more can be known).
TRUTH_LOST_S = 1.0

IDLE, RECORDING, ENDED = "idle", "recording", "ended"


class RestCriterion:
    """At rest: the speed under ``speed_m_s`` (m/s) in every sample for the last ``hold_s`` (s).

    :meth:`update` takes one sample (time s, speed m/s); a sample at or above the threshold restarts
    the hold. ``at_rest_since_s`` is the time of the first slow sample of the current hold (None when
    the last sample was fast), ``rest_t_s`` the time at which the hold was complete (None before).
    """

    def __init__(self, speed_m_s: float = REST_SPEED_M_S, hold_s: float = REST_HOLD_S) -> None:
        if not (speed_m_s > 0.0 and hold_s >= 0.0):
            raise ValueError(f"rest criterion: speed {speed_m_s} m/s must be > 0 and hold {hold_s} s >= 0")
        self.speed_m_s = float(speed_m_s)
        self.hold_s = float(hold_s)
        self.reset()

    def reset(self) -> None:
        self.at_rest_since_s: float | None = None
        self.rest_t_s: float | None = None

    def update(self, t_s: float, speed_m_s: float) -> bool:
        """One sample; True once the speed has stayed under the threshold for ``hold_s``."""
        if not (speed_m_s < self.speed_m_s):  # (a NaN speed is not slow)
            self.at_rest_since_s = None
            return False
        if self.at_rest_since_s is None:
            self.at_rest_since_s = t_s
        # (a small tolerance on the hold: the samples come on a grid of periods)
        if t_s - self.at_rest_since_s >= self.hold_s - 1e-9:
            if self.rest_t_s is None:
                self.rest_t_s = t_s
            return True
        return False

    def to_dict(self) -> dict[str, float]:
        return {"speed_m_s": self.speed_m_s, "hold_s": self.hold_s}


def _fin(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _vec(a: np.ndarray) -> list[float | None] | None:
    return None if not np.all(np.isfinite(a)) else [float(x) for x in a]


class PostFaultRecording:
    """The runner's post-fault recording and its figures (see the module docstring).

    Each cycle the runner calls :meth:`step` with whether the group is in a fault stop, the plant's
    truth of this SYNC (or None) and the stop request; :attr:`active` then says whether the run must
    go on once the drives have stopped. The figures are of the first fault stop (the run's cause, as
    ``faults[0]``); a later one (the service re-arms and faults again) is recorded as events only.
    """

    def __init__(self, n_cables: int, limit_s: float = LIMIT_S, rest: RestCriterion | None = None,
                 truth_lost_s: float = TRUTH_LOST_S) -> None:
        if not limit_s >= 0.0:
            raise ValueError(f"post-fault recording: limit {limit_s} s must be >= 0")
        self.n = int(n_cables)
        self.limit_s = float(limit_s)
        self.truth_lost_s = float(truth_lost_s)
        self.rest = rest or RestCriterion()
        self.state = IDLE
        self.first: dict[str, Any] | None = None  # the first recording's figures, once it ended
        self.t_last_s = math.nan                  # the last cycle's plant time, s
        self.recordings = 0
        # buffers of the current recording (allocated once)
        self._pose_fault = np.full(3, np.nan)
        self._pose_last = np.full(3, np.nan)
        self._pose_low = np.full(3, np.nan)
        self._peak_T = np.full(self.n, np.nan)
        self._reset_figures()

    def _reset_figures(self) -> None:
        self.t_fault_s = math.nan
        self.t_rec_fault_s = math.nan
        self.fault_cycle = -1
        self.t_last_truth_s = math.nan
        self.truth_cycles = 0
        self.low_z = math.inf
        self.t_low_s = math.nan
        self.peak_speed = 0.0
        self.speed_last = math.nan
        self._pose_fault[:] = np.nan
        self._pose_last[:] = np.nan
        self._pose_low[:] = np.nan
        self._peak_T[:] = np.nan
        self.rest.reset()

    @property
    def active(self) -> bool:
        """Whether the run keeps cycling after its drives have stopped."""
        return self.state == RECORDING

    # ---- per cycle --------------------------------------------------------------------------------------
    def step(self, t_s: float, t_rec_s: float, cycle: int, fault_stopped: bool, truth: Any,
             stop_request: str = "") -> tuple[str, dict[str, Any]] | None:
        """One cycle. ``t_s``: plant time (s); ``t_rec_s``: the records' clock (s); ``fault_stopped``:
        the group is in a quick stop or done after one for a fault; ``truth``: PlantTruth-like (pose_m,
        velocity_m_s, tensions_tower_N) or None; ``stop_request``: SIGINT / SIGTERM's reason or "".

        Returns ``("post_fault", detail)`` when the recording starts or ends (the event to record), else None.
        """
        self.t_last_s = t_s
        if self.state == IDLE:
            if not fault_stopped:
                return None
            self.state = RECORDING
            self._reset_figures()
            self.t_fault_s, self.t_rec_fault_s, self.fault_cycle = t_s, t_rec_s, cycle
            self.t_last_truth_s = t_s  # (the truth-lost time-out counts from the fault)
            self._observe(t_s, truth)
            p = self._pose_fault if np.all(np.isfinite(self._pose_fault)) else None
            return ("post_fault", {"step": "start", "pose_m": None if p is None else _vec(p),
                                   "limit_s": self.limit_s, "rest": self.rest.to_dict()})
        if self.state == ENDED:
            if not fault_stopped:  # re-armed (the service's reset): a later fault is recorded anew
                self.state = IDLE
            return None
        # recording
        if not fault_stopped:
            return self._end(t_s, "rearmed")
        at_rest = self._observe(t_s, truth)
        if stop_request:
            return self._end(t_s, stop_request)
        if at_rest:
            return self._end(t_s, "at rest")
        if t_s - self.t_fault_s >= self.limit_s - 1e-9:
            return self._end(t_s, "time limit")
        if t_s - self.t_last_truth_s > self.truth_lost_s:
            return self._end(t_s, "truth lost")
        return None

    def _observe(self, t_s: float, tr: Any) -> bool:
        if tr is None or not hasattr(tr, "velocity_m_s"):
            return False
        p, v, tt = tr.pose_m, tr.velocity_m_s, tr.tensions_tower_N
        self.t_last_truth_s = t_s
        self.truth_cycles += 1
        if self.truth_cycles == 1:
            self._pose_fault[:] = p[:3]
        self._pose_last[:] = p[:3]
        z = float(p[2])
        if z < self.low_z:
            self.low_z, self.t_low_s = z, t_s
            self._pose_low[:] = p[:3]
        s = math.sqrt(float(v[0]) ** 2 + float(v[1]) ** 2 + float(v[2]) ** 2)
        self.speed_last = s
        if s > self.peak_speed:
            self.peak_speed = s
        for i in range(self.n):
            ti = float(tt[i])
            if not ti <= self._peak_T[i]:  # (NaN at the start)
                self._peak_T[i] = ti
        return self.rest.update(t_s, s)

    def _end(self, t_s: float, outcome: str) -> tuple[str, dict[str, Any]]:
        self.state = ENDED
        self.recordings += 1
        fig = self.figures(t_s, outcome)
        if self.first is None:
            self.first = fig
        return ("post_fault", {"step": "end", "message": outcome_message(fig), **fig})

    def finish(self) -> tuple[str, dict[str, Any]] | None:
        """The run ends while recording (an exception, a second Ctrl-C): close the recording's figures
        at the last cycle seen."""
        if self.state != RECORDING:
            return None
        return self._end(self.t_last_s, "run ended")

    # ---- figures ----------------------------------------------------------------------------------------
    def figures(self, t_s: float, outcome: str) -> dict[str, Any]:
        """The recording's figures (SI units in the key names; times in s after the fault, plant time)."""
        d = self._pose_last - self._pose_fault
        peak = self._peak_T
        i_peak = int(np.nanargmax(peak)) if np.any(np.isfinite(peak)) else -1
        # at rest from the first sample of the completed hold (the speed stayed under the threshold from then on)
        rest = self.rest
        rest_after = None if rest.rest_t_s is None or rest.at_rest_since_s is None else rest.at_rest_since_s - self.t_fault_s
        return {
            "outcome": outcome,           # at rest, time limit, interrupted, terminated, truth lost, rearmed, run ended
            "fault_cycle": int(self.fault_cycle),
            "fault_t_s": _fin(self.t_rec_fault_s),  # on the records' clock (cycles.csv's t_s)
            "recorded_s": _fin(t_s - self.t_fault_s),  # the recording's length after the fault
            "at_rest_after_s": _fin(rest_after) if rest_after is not None else None,
            "rest": self.rest.to_dict(),
            "limit_s": self.limit_s,
            "truth_cycles": int(self.truth_cycles),
            "pose_at_fault_m": _vec(self._pose_fault),
            "pose_end_m": _vec(self._pose_last),
            "speed_end_m_s": _fin(self.speed_last),
            "displacement_m": _fin(float(np.sqrt(d @ d))),
            "lowest_z_m": _fin(self.low_z),
            "lowest_z_after_s": _fin(self.t_low_s - self.t_fault_s),
            "lowest_z_pose_m": _vec(self._pose_low),
            "peak_speed_m_s": _fin(self.peak_speed) if self.truth_cycles else None,
            "peak_tensions_tower_N": [_fin(x) for x in peak],
            "peak_tension_N": _fin(float(peak[i_peak])) if i_peak >= 0 else None,
            "peak_tension_cable": i_peak + 1 if i_peak >= 0 else None,
        }

    def summary(self) -> dict[str, Any] | None:
        """run.json's ``post_fault``: the first recording's figures (null when no fault stop was recorded)."""
        return self.first


def outcome_message(fig: dict[str, Any]) -> str:
    """One line for people: what the platform did after the fault."""
    def xyz(p):
        return "(?)" if p is None else "(" + ", ".join(f"{v:.2f}" for v in p) + ")"

    o = fig["outcome"]
    t = fig["recorded_s"]
    if o == "at rest" and fig["at_rest_after_s"] is not None:
        head = (f"at rest {fig['at_rest_after_s']:.2f} s after the fault (under {fig['rest']['speed_m_s']:g} m/s "
                f"for {fig['rest']['hold_s']:g} s from then)")
    elif o == "time limit":
        speed = fig["speed_end_m_s"]
        head = (f"post-fault recording ended at {fig['limit_s']:g} s"
                + ("" if speed is None else f", still moving at {speed:.2f} m/s"))
    else:
        head = f"post-fault recording ended after {t if t is not None else math.nan:.2f} s ({o})"
    low = "?" if fig["lowest_z_m"] is None else f"{fig['lowest_z_m']:.2f}"
    peak = ("?" if fig["peak_tension_N"] is None
            else f"{fig['peak_tension_N'] / 1000.0:.1f} kN (cable {fig['peak_tension_cable']})")
    moved = fig["displacement_m"]
    return (f"{head}, at {xyz(fig['pose_end_m'])} m"
            + ("" if moved is None else f" ({moved:.2f} m from the pose at the fault)")
            + f"; lowest z {low} m; peak tower tension {peak}")
