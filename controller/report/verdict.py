"""The report's verdict: one line per question a reader opens a run report with, each judged against a
bound where the run records one.

The rows (:func:`verdict`), in order: outcome, tracking error, estimate error, cycle compute against the
period, overruns and skipped periods, the worst stage against its budget, faults and safety counters,
CAN, payload, plant, machine, real-time grant: twelve at most. Each row's mark is ``pass``, ``warn`` or
``fail`` when there is a bound, ``""`` (information) when there is none or the run cannot show it (a
lockstep run has no lateness; a deployment has no plant truth). The overall mark is the worst row's,
and at least ``warn`` when a part of the run folder is missing or damaged (the headline names it).

The bounds come from the run folder: the period and the stage budgets of run.json, the robot
description recorded in it (``safety.encoder_tolerance_m``, ``drive.following_error_window_m``,
``bus.max_load``), or, for a run folder recorded before a table existed, the defaults the controller
gives a description without it (:data:`protocol.robot.SAFETY_DEFAULTS`), said so in the row.
docs/reports.md explains every row and mark.

Everything here reads a loaded run folder (:class:`controller.report.load.RunData`) and tolerates any
part of it missing: older run folders lack keys that newer ones have; a killed run has no summary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import budget, canbus
from .document import Verdict, VerdictRow
from .load import RunData
from .numbers import human

PASS, WARN, FAIL, INFO = "pass", "warn", "fail", ""
_SEVERITY = {INFO: 0, PASS: 1, WARN: 2, FAIL: 3}
#: Share of the periods that may be skipped before the overruns row fails (below it: warn).
SKIPPED_FAIL_SHARE = 0.01
#: The loop's phase code of the motion in cycles.csv ``phase`` (controller/loop/runner.py PHASE_CODES).
RUNNING_PHASE = 1
#: Stop reasons that are the operator's, not the run's (controller/loop/runner.py).
OPERATOR_STOPS = ("interrupted", "terminated")


def worst(marks: list[str]) -> str:
    """The most severe of the marks (``""`` for none)."""
    return max(marks, key=lambda m: _SEVERITY.get(m, 0), default=INFO)


def summary_of(data: RunData) -> dict[str, Any]:
    """run.json's ``summary`` (empty when the run did not write one: killed, or run.json damaged)."""
    s = data.run.get("summary")
    return s if isinstance(s, dict) else {}


def _robot(data: RunData) -> dict[str, Any]:
    r = data.run.get("robot")
    return r if isinstance(r, dict) else {}


def _num(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return math.nan
    return float(v)


@dataclass
class PoseBounds:
    """Bounds of a pose error, mm: within ``pass_mm`` passes, beyond ``fail_mm`` fails, warn between."""

    pass_mm: float      # safety.encoder_tolerance_m, mm
    fail_mm: float      # drive.following_error_window_m, mm
    source: str         # "" when both are the recorded robot's, else a note

    def mark(self, max_mm: float) -> str:
        if not math.isfinite(max_mm):
            return INFO
        if math.isfinite(self.pass_mm) and max_mm <= self.pass_mm:
            return PASS
        if math.isfinite(self.fail_mm) and max_mm > self.fail_mm:
            return FAIL
        return WARN if (math.isfinite(self.pass_mm) or math.isfinite(self.fail_mm)) else INFO

    def text(self) -> str:
        if not (math.isfinite(self.pass_mm) and math.isfinite(self.fail_mm)):
            return "-"
        return f"max: pass <= {human(self.pass_mm)} mm{self.source}, fail > {human(self.fail_mm)} mm"


def pose_bounds(data: RunData) -> PoseBounds:
    """The tolerances a pose error is judged by: the safety supervision's encoder tolerance (a length
    error it lets through) and the drive's following-error window (an axis error the drive itself
    faults at), both of the recorded robot description, in mm."""
    robot = _robot(data)
    safety = robot.get("safety") if isinstance(robot.get("safety"), dict) else None
    drive = robot.get("drive") if isinstance(robot.get("drive"), dict) else {}
    tol = _num(safety.get("encoder_tolerance_m")) if safety else math.nan
    source = ""
    if not math.isfinite(tol):
        # a run folder recorded before the safety table: the default the controller gives it now
        from protocol.robot import SAFETY_DEFAULTS

        tol = _num(SAFETY_DEFAULTS.get("encoder_tolerance_m"))
        source = " (default: not recorded)"
    win = _num(drive.get("following_error_window_m"))
    return PoseBounds(tol * 1e3, win * 1e3, source)


def _rms_max(data: RunData, key: str, column: str, a: str, b: str) -> tuple[float, float]:
    """(rms, max) of a pose error, mm: run.json's summary (over the motion), else cycles.csv."""
    s = summary_of(data).get(key)
    if isinstance(s, dict) and math.isfinite(_num(s.get("rms"))):
        return _num(s.get("rms")), _num(s.get("max"))
    e = data.col(column)
    if not np.isfinite(e).any():
        d = np.stack([data.col(f"{a}_{x}") - data.col(f"{b}_{x}") for x in "xyz"])
        e = np.sqrt((d ** 2).sum(axis=0)) * 1e3
    phase = data.col("phase")
    if np.isfinite(phase).any() and np.any(phase == RUNNING_PHASE):
        e = e[phase == RUNNING_PHASE]
    e = e[np.isfinite(e)]
    if e.size == 0:
        return math.nan, math.nan
    return float(np.sqrt(np.mean(e ** 2))), float(e.max())


def tracking_mm(data: RunData) -> tuple[float, float]:
    """Tracking error (the plant's true pose against the desired one), rms and max, mm."""
    return _rms_max(data, "tracking_error_mm", "tracking_error_mm", "true", "desired")


def estimate_mm(data: RunData) -> tuple[float, float]:
    """Estimate error (the estimated pose against the plant's truth), rms and max, mm."""
    return _rms_max(data, "pose_error_mm", "pose_error_mm", "est", "true")


# ---- the rows ------------------------------------------------------------------------------------------

def _faults(data: RunData) -> list[dict[str, Any]]:
    """The faults: run.json's summary, else the fault events (a run killed before its summary)."""
    f = summary_of(data).get("faults")
    if isinstance(f, list):
        return [x for x in f if isinstance(x, dict)]
    out = []
    for e in data.events:
        if e.get("kind") == "fault":
            d = e.get("detail") if isinstance(e.get("detail"), dict) else {}
            out.append({"cycle": e.get("cycle"), "node": e.get("node"), "kind": d.get("kind"),
                        "reason": d.get("reason", e.get("detail"))})
    return out


def stop_reason(data: RunData) -> str | None:
    """Why the run ended: run.json's summary, else the last ``stop`` event; None when neither says."""
    r = summary_of(data).get("stop_reason")
    if isinstance(r, str) and r:
        return r
    for e in reversed(data.events):
        if e.get("kind") == "stop":
            d = e.get("detail")
            return str(d.get("reason")) if isinstance(d, dict) and d.get("reason") else "stopped"
    return None


def _fault_text(f: dict[str, Any]) -> str:
    kind = f.get("kind")
    node = f.get("node")
    where = f" of drive {node}" if node not in (None, 0) else ""
    head = f"`{kind}` fault" if kind else "fault (kind not recorded)"
    cyc = f" at cycle {f.get('cycle')}" if f.get("cycle") is not None else ""
    reason = str(f.get("reason") or "").strip()
    return f"{head}{where}{cyc}" + (f": {reason}" if reason else "")


def _motion_s(data: RunData) -> float:
    """Time of the motion, s: the cycles in the running phase times the period, else the last t_s."""
    phase = data.col("phase")
    period = budget.period_us(data)
    if np.isfinite(phase).any() and math.isfinite(period):
        return float(np.sum(phase == RUNNING_PHASE)) * period * 1e-6
    t = data.col("t_s")
    return float(np.nanmax(t)) if np.isfinite(t).any() else math.nan


def _n(count: int, word: str) -> str:
    return f"{count} {word}{'' if count == 1 else 's'}"


def outcome(data: RunData) -> tuple[str, str, str]:
    """(mark, a short phrase for the headline, the row's text) of how the run ended."""
    reason = stop_reason(data)
    faults = _faults(data)
    run_s = _motion_s(data)
    asked = data.number("duration_s")
    n = data.n_cycles
    recorded = _num(summary_of(data).get("cycles"))
    if n == 0 and math.isfinite(recorded):
        n = int(recorded)  # cycles.csv missing or damaged: the count the recorder wrote
    span = _n(n, "cycle") + (f", {human(run_s)} s of motion" if math.isfinite(run_s) else "")
    if math.isfinite(asked):
        span += f"; {human(asked)} s asked"
    if faults:
        f = faults[0]
        kind = f"`{f['kind']}` fault" if f.get("kind") else "fault"
        node = f.get("node")
        who = f" of drive {node}" if node not in (None, 0) else ""
        at = f" at cycle {f['cycle']}" if f.get("cycle") is not None else ""
        more = f" (+{_n(len(faults) - 1, 'more fault')})" if len(faults) > 1 else ""
        return FAIL, f"Stopped: {kind}{who}{at}", f"**stopped**: {_fault_text(f)}{more}; {span}"
    if reason == "finished":
        return PASS, f"Finished ({span})", f"**finished**: {span}"
    if reason is None:
        return (WARN, "Outcome unknown (no stop recorded)",
                f"**unknown**: no stop recorded (run.json has no summary, events.jsonl no `stop`: the run was "
                f"cut short?); {span}")
    if reason in OPERATOR_STOPS:
        return WARN, f"{reason.capitalize()} by the operator", f"**{reason}** by the operator (a signal), no fault; {span}"
    return FAIL, f"Stopped: {reason}", f"**stopped**: `{reason}`; {span}"


def outcome_row(data: RunData) -> VerdictRow:
    mark, _short, text = outcome(data)
    return VerdictRow(mark, "Outcome", text, "stop `finished`, no fault")


def _pose_row(item: str, what: str, rms: float, mx: float, bounds: PoseBounds, has_truth: bool) -> VerdictRow:
    if not math.isfinite(mx):
        why = "no plant truth in this run (a deployment)" if not has_truth else "no motion recorded"
        return VerdictRow(INFO, item, f"unknown: {why}", bounds.text())
    return VerdictRow(bounds.mark(mx), item, f"rms {human(rms)} mm, max {human(mx)} mm ({what})", bounds.text())


def tracking_row(data: RunData, bounds: PoseBounds) -> VerdictRow:
    rms, mx = tracking_mm(data)
    return _pose_row("Tracking error", "true - desired pose", rms, mx, bounds, data.has("true_x"))


def estimate_row(data: RunData, bounds: PoseBounds) -> VerdictRow:
    rms, mx = estimate_mm(data)
    return _pose_row("Estimate error", "estimated - true pose", rms, mx, bounds, data.has("true_x"))


def cycle_row(data: RunData) -> VerdictRow:
    row = next(r for r in budget.budget_table(data) if r.name == "cycle")
    period = budget.period_us(data)
    cap = row.budget_us
    cap_name = "the period" if not math.isfinite(cap) or cap == period else "the cycle budget"
    if row.stats is None:
        return VerdictRow(INFO, "Cycle compute", "no cycle times recorded", "")
    s = row.stats
    share = (f" (p99 {100 * s.p99 / period:.0f} %, max {100 * s.max / period:.0f} % of it)"
             if math.isfinite(period) and period > 0 else "")
    value = (f"p50 {human(s.p50)}, p99 {human(s.p99)}, max {human(s.max)} us of a {human(period)} us period"
             + share)
    if not math.isfinite(cap):
        return VerdictRow(INFO, "Cycle compute", value, "no period recorded")
    mark = PASS if s.max <= cap else (WARN if s.p99 <= cap else FAIL)
    return VerdictRow(mark, "Cycle compute", value,
                      f"{cap_name} ({human(cap)} us): pass max within, warn p99 within, fail p99 beyond")


def overruns_row(data: RunData) -> VerdictRow:
    ov = budget.overruns(data)
    s = summary_of(data)
    n_over = int(_num(s.get("overruns"))) if math.isfinite(_num(s.get("overruns"))) else ov.cycles_with_skip
    skipped = int(_num(s.get("skipped_periods"))) if math.isfinite(_num(s.get("skipped_periods"))) \
        else ov.skipped_periods
    compute_over = ov.over_period
    late = budget.lateness(data).stats
    value = (f"{_n(n_over, 'overrun')}, {_n(skipped, 'period')} skipped; {_n(compute_over, 'cycle')} "
             "computed longer than the period")
    bound = f"pass none, warn at most {100 * SKIPPED_FAIL_SHARE:.0f} % of the periods skipped, fail more"
    if data.paced is False:
        # no deadlines to miss: a cycle computed longer than the period is the Cycle compute row's
        return VerdictRow(INFO, "Overruns", value + "; **lockstep**: not paced, no lateness (0 by construction)",
                          "paced runs only")
    if late is not None:
        value += f"; start lateness p99 {human(late.p99)} us, max {human(late.max)} us"
    periods = data.n_cycles + skipped
    if n_over == 0 and skipped == 0 and compute_over == 0:
        mark = PASS
    elif periods > 0 and skipped <= SKIPPED_FAIL_SHARE * periods:
        mark = WARN
    else:
        mark = FAIL
    return VerdictRow(mark, "Overruns", value, bound)


def worst_stage_row(data: RunData) -> VerdictRow:
    """The stage nearest (or furthest beyond) its budget. A stage's budget is the share of the period
    planned for it: beyond it is a warning (the cycle row says whether the whole fits the period)."""
    rows = [r for r in budget.budget_table(data) if r.name != "cycle" and r.stats is not None
            and math.isfinite(r.budget_us) and r.budget_us > 0]
    if not rows:
        return VerdictRow(INFO, "Worst stage", "no stage times or budgets recorded", "")
    r = max(rows, key=lambda r: (r.stats.max > r.budget_us, r.stats.p99 / r.budget_us))
    s = r.stats
    over = f", {_n(r.over_budget, 'cycle')} over" if r.over_budget else ""
    return VerdictRow(PASS if s.max <= r.budget_us else WARN, "Worst stage",
                      f"`{r.name}`: p99 {human(s.p99)} us of its {human(r.budget_us)} us budget "
                      f"({100 * s.p99 / r.budget_us:.0f} %), max {human(s.max)} us{over}",
                      "its budget (run.json `budgets_us`): pass max within, warn beyond")


def safety_counts(data: RunData) -> dict[str, int] | None:
    """The safety supervision's counters summed over the drives, None when the run predates them."""
    safety = summary_of(data).get("safety")
    if not isinstance(safety, dict):
        return None
    out: dict[str, int] = {}
    for key in ("tpdo_rejected", "tpdo_bad_length"):
        v = safety.get(key)
        out[key] = int(sum(_num(x) for x in v.values() if math.isfinite(_num(x)))) if isinstance(v, dict) else 0
    for key in ("bad_frames", "targets_clamped_cycles"):
        out[key] = int(_num(safety.get(key))) if math.isfinite(_num(safety.get(key))) else 0
    return out


def safety_row(data: RunData) -> VerdictRow:
    faults = _faults(data)
    kinds = ", ".join(sorted({str(f.get("kind") or "kind not recorded") for f in faults}))
    head = f"**{_n(len(faults), 'fault')}** ({kinds})" if faults else "no fault"
    counts = safety_counts(data)
    bound = "fail on a fault, warn on any counter above 0"
    if counts is None:
        return VerdictRow(FAIL if faults else INFO, "Faults and safety",
                          f"{head}; safety counters not recorded (the run predates them)", bound)
    text = (f"{counts['tpdo_rejected']} TPDOs rejected, {counts['tpdo_bad_length']} of a wrong length, "
            f"{_n(counts['bad_frames'], 'bad frame')}, targets clamped in {_n(counts['targets_clamped_cycles'], 'cycle')}")
    mark = FAIL if faults else (WARN if any(counts.values()) else PASS)
    return VerdictRow(mark, "Faults and safety", f"{head}; {text}", bound)


def can_row(data: RunData) -> VerdictRow:
    bl = canbus.bus_load(data)
    limit = _num((_robot(data).get("bus") or {}).get("max_load")) if isinstance(_robot(data).get("bus"), dict) \
        else math.nan
    traffic = canbus.drive_traffic(data)
    lost = sum(d.tpdos_lost + d.rpdos_lost for d in traffic)
    late = sum(d.tpdo_periods_missing for d in traffic) - sum(d.tpdos_lost for d in traffic)
    drops = int(np.nansum(data.col("tx_drops"))) if data.has("tx_drops") else 0
    if bl is None:
        return VerdictRow(INFO, "CAN", "no frames in can.log: bus load and lost frames unknown", "")
    load = bl.load_exact[np.isfinite(bl.load_exact)]
    p99 = float(np.percentile(load, 99)) if load.size else math.nan
    mx = float(load.max()) if load.size else math.nan
    value = (f"bus load p99 {human(100 * p99)} %, max {human(100 * mx)} %; {_n(lost, 'PDO')} lost, "
             f"{_n(max(0, late), 'TPDO')} late" + (f", {_n(drops, 'frame')} refused at send" if drops else ""))
    if math.isfinite(limit):
        bound = (f"`bus.max_load` {human(100 * limit)} %: fail p99 beyond, warn max beyond or a PDO lost, "
                 "late or refused")
        if p99 > limit:
            mark = FAIL
        elif mx > limit or lost or late > 0 or drops:
            mark = WARN
        else:
            mark = PASS
    else:
        bound = "warn on a PDO lost, late or refused (no `bus.max_load` recorded)"
        mark = WARN if (lost or late > 0 or drops) else PASS
    return VerdictRow(mark, "CAN", value, bound)


def payload_row(data: RunData) -> VerdictRow:
    s = summary_of(data)
    model = _num((_robot(data).get("effector") or {}).get("mass_kg")) \
        if isinstance(_robot(data).get("effector"), dict) else math.nan
    est = s.get("mass_estimate_kg")
    parts = []
    if isinstance(est, dict) and math.isfinite(_num(est.get("final"))):
        parts.append(f"estimated {human(_num(est['final']), 4)} kg at the end (max {human(_num(est.get('max')), 4)})")
    elif "mass_estimate_kg" in s and est is None:
        parts.append("mass estimation off")
    elif data.has("mass_est_kg"):
        m = data.col("mass_est_kg")
        parts.append(f"estimated {human(m[np.isfinite(m)][-1], 4)} kg at the end")
    true = s.get("mass_true_kg")
    t_final = _num(true.get("final")) if isinstance(true, dict) else math.nan
    if not math.isfinite(t_final) and data.has("mass_true_kg"):
        m = data.col("mass_true_kg")
        t_final = float(m[np.isfinite(m)][-1])
    if math.isfinite(t_final):
        parts.append(f"true {human(t_final, 4)} kg")
    if math.isfinite(model):
        parts.append(f"model {human(model, 4)} kg")
    return VerdictRow(INFO, "Payload", "; ".join(parts) or "not recorded", "")


def plant_row(data: RunData) -> VerdictRow:
    r = data.run
    iface = str(r.get("interface") or "")
    if iface and not iface.startswith("virtual"):
        ch = f" {r.get('channel')}" if r.get("channel") else ""
        return VerdictRow(INFO, "Plant", f"real drives on {iface}{ch}: no plant, no truth", "")
    kind = r.get("plant")
    text = {"dynamic": "dynamic (MoorDyn ropes, platform inertia)",
            "static": "static (equilibrium at every SYNC)"}.get(kind, "embedded rig (plant kind not recorded)")
    if isinstance(r.get("plant_robot"), dict) and isinstance(r.get("robot"), dict):
        from .sections import _description_differences

        diff = _description_differences(r["robot"], r["plant_robot"])
        if diff:
            shown = ", ".join(f"`{k}` = {p}" if m == "-" else f"`{k}` {m} -> {p}" for k, m, p in diff[:3])
            text += f"; differs from the model in {shown}" + (f" (+{len(diff) - 3})" if len(diff) > 3 else "")
        else:
            text += "; the model's twin"
    sc = r.get("scenario")
    if isinstance(sc, dict):
        n = len(sc.get("events") or [])
        text += f"; scenario {sc.get('source', '')} ({n} event{'s' if n != 1 else ''})"
    return VerdictRow(INFO, "Plant", text, "")


def preempt_rt(data: RunData) -> bool | None:
    """Whether the kernel was PREEMPT_RT: run.json's ``machine`` or ``realtime``; None when neither says."""
    for d in (data.run.get("machine"), data.run.get("realtime")):
        if isinstance(d, dict) and isinstance(d.get("preempt_rt"), bool):
            return d["preempt_rt"]
    return None


def machine_row(data: RunData) -> VerdictRow:
    m = data.run.get("machine") if isinstance(data.run.get("machine"), dict) else {}
    rt = data.run.get("realtime") if isinstance(data.run.get("realtime"), dict) else {}
    parts = []
    if m.get("cpu"):
        parts.append(str(m["cpu"]) + (f", {m['cores']} cores" if m.get("cores") else ""))
    kernel = m.get("kernel") or m.get("release") or rt.get("kernel")
    if kernel:
        parts.append(f"{m.get('system', 'Linux') if not str(kernel).startswith('Linux') else ''} {kernel}".strip())
    is_rt = preempt_rt(data)
    parts.append({True: "**PREEMPT_RT**", False: "not PREEMPT_RT", None: "PREEMPT_RT not recorded"}[is_rt])
    if m.get("python"):
        parts.append(f"Python {m['python']}")
    if not m and not rt:
        return VerdictRow(INFO, "Machine", "not recorded in run.json", "")
    if data.paced is False or is_rt is None:
        return VerdictRow(INFO, "Machine", ", ".join(parts), "PREEMPT_RT, for paced runs")
    return VerdictRow(PASS if is_rt else WARN, "Machine", ", ".join(parts),
                      "a paced run: pass PREEMPT_RT, warn without")


def realtime_row(data: RunData) -> VerdictRow:
    rt = data.run.get("realtime")
    if not isinstance(rt, dict) or not rt:
        return VerdictRow(INFO, "Real-time grant", "not recorded in run.json", "")
    fifo = bool(rt.get("sched_fifo"))
    parts = [f"SCHED_FIFO priority {rt.get('priority', '-')}" if fifo
             else f"{rt.get('policy', 'SCHED_OTHER')} (SCHED_FIFO not granted)"]
    if "mlockall" in rt:
        parts.append("memory locked" if rt.get("mlockall") else "memory not locked")
    if rt.get("affinity"):
        parts.append(f"CPUs {','.join(str(c) for c in rt['affinity'])}")
    granted = rt.get("granted_by")
    if isinstance(granted, dict) and granted:
        parts.append("granted by " + ", ".join(f"{k}: {v}" for k, v in granted.items()))
    refused = rt.get("refused")
    if isinstance(refused, list) and refused:
        parts.append("refused: " + ", ".join(str(x) for x in refused))
    if data.paced is False:
        return VerdictRow(INFO, "Real-time grant", "; ".join(parts), "SCHED_FIFO and mlockall, for paced runs")
    ok = fifo and rt.get("mlockall", True) is not False
    return VerdictRow(PASS if ok else WARN, "Real-time grant", "; ".join(parts),
                      "a paced run: pass SCHED_FIFO and memory locked, warn without")


def verdict(data: RunData) -> Verdict:
    """The verdict of a run folder: at most 12 rows and a headline naming the outcome and what to look at."""
    bounds = pose_bounds(data)
    rows = [outcome_row(data), tracking_row(data, bounds), estimate_row(data, bounds), cycle_row(data),
            overruns_row(data), worst_stage_row(data), safety_row(data), can_row(data), payload_row(data),
            plant_row(data), machine_row(data), realtime_row(data)]
    overall = worst([r.mark for r in rows])
    _mark, short, _text = outcome(data)
    name = lambda r: r.item if r.item.isupper() else r.item.lower()  # noqa: E731
    fails = [name(r) for r in rows[1:] if r.mark == FAIL]
    warns = [name(r) for r in rows[1:] if r.mark == WARN]
    if fails or warns:
        tail = "; ".join(x for x in (f"fail: {', '.join(fails)}" if fails else "",
                                     f"warn: {', '.join(warns)}" if warns else "") if x)
    else:
        tail = "every bound met" if overall == PASS else "nothing to judge"
    if data.problems:
        # a verdict on part of the records is no pass: at least a warning, and it says why
        overall = worst([overall, WARN])
        tail += f"; records incomplete: {'; '.join(data.problems)}"
    return Verdict(overall, f"{short} - {tail}.", rows)


def to_dict(v: Verdict) -> dict[str, Any]:
    """The verdict JSON-ready (for ``cablebot report --json``)."""
    return {"overall": v.overall, "headline": v.headline,
            "rows": [{"item": r.item, "mark": r.mark, "value": r.value.replace("**", "").replace("`", ""),
                      "bound": r.bound.replace("`", "")} for r in v.rows]}


__all__ = ["verdict", "to_dict", "pose_bounds", "PoseBounds", "tracking_mm", "estimate_mm", "stop_reason",
           "safety_counts", "worst", "PASS", "WARN", "FAIL", "INFO"]
