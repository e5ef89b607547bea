"""The report's content: one function per section, each turning the loaded run into blocks.

Section titles (:data:`SECTION_TITLES`) are fixed so that readers and tests can find them. Numbers
are rounded for people (controller/report/numbers.py): table columns with one resolution by
:func:`fmt` (times in us to 0.1 us), free-standing figures and the run's summary by :func:`human`
(3 significant figures). run.json and the CSVs beside the report keep full precision.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from . import budget, canbus, figures
from . import summary as summary_groups
from . import verdict as verdict_rows
from .cyclictest import CyclictestResult
from .document import Bullets, Code, Document, Figure, Heading, Para, Table
from .load import RunData
from .numbers import fmt, human, human_json

APPENDIX_TITLE = "Appendix: the summary as recorded"
SECTION_TITLES = (
    "Verdict", "Run", "Missing or damaged files", "Budget", "Lateness", "Iteration budgets", "CAN", "Motion", "Events",
    "Machine and software", APPENDIX_TITLE,
)
HISTOGRAM_TEXT_FILE = "lateness_histogram.txt"
MAX_EVENT_ROWS = 200
MAX_HISTOGRAM_LINES = 80


def _pct(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{100 * v:.1f} %"


def _fig(doc: Document, figs: dict[str, Path], name: str) -> None:
    path = figs.get(name)
    if path is None:
        return
    caption = next(c for n, c, _ in figures.FIGURES if n == name)
    doc.add(Figure(path, caption))


def _value_text(v: Any) -> str:
    """A summary value for people: numbers (also inside lists) rounded by :func:`human`."""
    return v if isinstance(v, str) else human_json(v)


def _flatten(obj: Any, prefix: str = "") -> list[tuple[str, str]]:
    """(dotted key, value text) pairs of a nested dict (lists of dicts numbered from 1), the values
    rounded for people."""
    if isinstance(obj, dict) and obj:
        out: list[tuple[str, str]] = []
        for k, v in obj.items():
            out += _flatten(v, f"{prefix}{k}.")
        return out
    if isinstance(obj, list) and obj and all(isinstance(x, dict) for x in obj):
        out = []
        for i, x in enumerate(obj, start=1):
            out += _flatten(x, f"{prefix}{i}.")
        return out
    return [(prefix.rstrip("."), _value_text(obj))]


def verdict_section(doc: Document, data: RunData, figs: dict[str, Path], extra_problems: list[str]) -> None:
    """The verdict (controller/report/verdict.py) and the figures that answer it, first in the report."""
    doc.add(Heading(1, "Verdict"), verdict_rows.verdict(data))
    problems = data.problems + extra_problems
    if problems:
        doc.add(Para(f"**{len(problems)} part(s) of the run folder are missing or damaged** (listed under "
                     "\"Missing or damaged files\"): the rows above are built from what could be read."))
    _fig(doc, figs, "fig_verdict.png")


def run_section(doc: Document, data: RunData) -> None:
    """run.json's configuration and summary grouped by topic, each key with a label and its unit."""
    doc.add(Heading(1, "Run"))
    summary = verdict_rows.summary_of(data)
    groups = summary_groups.grouped(summary, data.run)
    for group, rows in groups.items():
        if group == summary_groups.SAFETY:
            continue
        doc.add(Heading(2, group))
        if group == summary_groups.STARTUP:
            doc.add(Para("Seconds from the start of the command (run.json `wall_s`): where a run's start-up "
                         "time goes."))
        doc.add(Table(["", "value", "unit"], rows))
    doc.add(Heading(2, summary_groups.SAFETY))
    table = summary_groups.safety_table(summary)
    if table is not None:
        doc.add(Para("Per drive (controller/loop/safety.py and can_io.py count them; the faults are listed under "
                     "\"Events\"):"), Table(*table))
    rows = groups.get(summary_groups.SAFETY, [])
    if rows:
        doc.add(Table(["whole run", "value", "unit"], rows))
    if table is None and not rows:
        doc.add(Para("Not recorded: the run folder predates the safety supervision's counters."))
    if summary:
        doc.add(Para(f"Every key of run.json's summary, as the recorder wrote it, is in \"{APPENDIX_TITLE}\"."))
    else:
        doc.add(Para("run.json holds no summary (the run was cut short before it wrote one, or run.json is "
                     "damaged): the figures above come from cycles.csv and events.jsonl."))


def appendix_section(doc: Document, data: RunData) -> None:
    """run.json's summary as the recorder wrote it: raw dotted keys, in its order (numbers rounded)."""
    doc.add(Heading(1, APPENDIX_TITLE))
    summary = data.run.get("summary")
    if isinstance(summary, dict) and summary:
        doc.add(Para("run.json's `summary`, every key (dotted: nested objects; lists of objects numbered from 1), "
                     "in the recorder's order; run.json itself keeps the full precision:"),
                Table(["key", "value"], [[k, v] for k, v in _flatten(summary)]))
    else:
        doc.add(Para("run.json holds no summary."))


def problems_section(doc: Document, data: RunData, extra: list[str]) -> None:
    doc.add(Heading(1, "Missing or damaged files"))
    problems = data.problems + extra
    if problems:
        doc.add(Para("The report below is built from what could be read; these parts of the run folder are "
                     "missing or damaged:"), Bullets(problems))
    else:
        doc.add(Para("None: run.json, cycles.csv, events.jsonl and can.log were all read completely."))


def budget_section(doc: Document, data: RunData, figs: dict[str, Path]) -> None:
    doc.add(Heading(1, "Budget"))
    period = budget.period_us(data)
    rows = []
    for r in budget.budget_table(data):
        s = r.stats
        if s is None:
            rows.append([r.name, "0", "-", "-", "-", "-", "-", fmt(r.budget_us), "-", "-"])
            continue
        rows.append([r.name, str(s.n), fmt(s.min), fmt(s.p50), fmt(s.p99), fmt(s.p999), fmt(s.max),
                     fmt(r.budget_us), str(r.over_budget), _pct(r.share_of_period_p99)])
    n_ctl = int(budget.controlled(data).sum())
    doc.add(Para(f"Compute time per stage and for the whole cycle (read to the final targets: the safety stage included), us, over "
                 f"the {n_ctl} cycles that controlled the drives; period {fmt(period)} us. Percentiles are linear interpolations "
                 f"(numpy). \"over\" counts the cycles above the budget."))
    stopped = budget.stopped_cycles(data)
    if stopped is not None:
        # (after a fault stop on the embedded rig these are the post-fault recording: many, and costly)
        doc.add(Para(f"Not in the table: {stopped.n} cycles with every drive stopped (phase done: the run's last "
                     f"cycle, a service's faulted wait, the recording after a fault stop until the platform is "
                     f"at rest), which command nothing: cycle p50 {fmt(stopped.p50)}, p99 {fmt(stopped.p99)}, "
                     f"max {fmt(stopped.max)} us."))
    wait = budget.stats(data.col("t_wait_us")[budget.controlled(data)])
    if wait is not None:
        # waiting for the drives' TPDOs is not compute: shown apart, not part of t_cycle_us
        rows.append(["(wait for TPDOs)", str(wait.n), fmt(wait.min), fmt(wait.p50), fmt(wait.p99), fmt(wait.p999),
                     fmt(wait.max), "-", "-", _pct(wait.p99 / period if period > 0 else math.nan)])
    doc.add(Table(["stage", "n", "min", "p50", "p99", "p99.9", "max", "budget", "over", "p99 / period"], rows))
    if data.n_cycles == 0:
        doc.add(Para("No cycle rows: no budget figures."))
    _fig(doc, figs, "fig_stages.png")


def lateness_section(doc: Document, data: RunData, machine: CyclictestResult | None, figs: dict[str, Path]) -> None:
    doc.add(Heading(1, "Lateness"))
    late = budget.lateness(data)
    pid, prio = budget.loop_identity(data)
    period = budget.period_us(data)
    doc.add(Para("Cycle-start lateness as cyclictest defines it: wake-up time minus the absolute deadline, us. "
                 "Summary line in cyclictest's form (Act = last cycle):"),
            Code(late.summary_line(pid, prio, period)))
    if data.paced is False:
        doc.add(Para("**Lockstep run**: the loop was not paced in real time (its deadlines are virtual), so "
                     "lateness, overruns and skipped periods are 0 by construction; a paced run (without "
                     "`--lockstep`) measures them."))
    if late.stats is not None:
        s = late.stats
        doc.add(Table(["", "min", "p50", "p99", "p99.9", "max", "mean"],
                      [["loop lateness, us", fmt(s.min), fmt(s.p50), fmt(s.p99), fmt(s.p999), fmt(s.max), fmt(s.mean)]]))
        if late.negative:
            doc.add(Para(f"**{late.negative} cycles woke before their deadline** (counted in bucket 0)."))
    _fig(doc, figs, "fig_lateness.png")
    text = late.histogram_text()
    lines = text.splitlines()
    body = [ln for ln in lines if not ln.startswith("#")]
    if len(body) > MAX_HISTOGRAM_LINES:
        shown = body[:MAX_HISTOGRAM_LINES] + [f"... ({len(body) - MAX_HISTOGRAM_LINES} more buckets in "
                                               f"{HISTOGRAM_TEXT_FILE})"]
        text = "\n".join(shown + [ln for ln in lines if ln.startswith("#")])
    doc.add(Para(f"Histogram in 1 us buckets (cyclictest `-h` layout, empty buckets left out; the full one is "
                 f"{HISTOGRAM_TEXT_FILE}):"), Code(text))
    ov = budget.overruns(data)
    doc.add(Heading(2, "Overruns and skipped cycles"),
            Table(["", "count"], [
                ["cycles whose compute time exceeded the period", str(ov.over_period)],
                ["cycles after skipped periods", str(ov.cycles_with_skip)],
                ["periods skipped", str(ov.skipped_periods)],
                ["cycles that started more than a period late", str(ov.late_beyond_period)],
                ["overrun events", str(ov.overrun_events)],
            ]))
    doc.add(Heading(2, "The machine's own latency (cyclictest)"))
    ct_info = data.run.get("realtime", {}).get("cyclictest") if isinstance(data.run.get("realtime"), dict) else None
    if machine is None:
        reason = ct_info.get("reason") if isinstance(ct_info, dict) else None
        doc.add(Para("**Not available**: cyclictest was not run beside this loop"
                     + (f" ({reason})." if reason else " (no cyclictest.txt in the run folder).")
                     + " Install Debian's `rt-tests` to measure the machine's latency floor in the same run."))
        return
    rows = []
    loop = late.stats
    for name, m in (("min", machine.min_us), ("avg", machine.avg_us), ("p50", machine.percentile_us(50)),
                    ("p99", machine.percentile_us(99)), ("max", machine.max_us)):
        lv = {"min": loop.min, "avg": loop.mean, "p50": loop.p50, "p99": loop.p99, "max": loop.max}[name] if loop else math.nan
        ratio = lv / m if math.isfinite(lv) and math.isfinite(m) and m > 0 else math.nan
        rows.append([name, fmt(lv), fmt(m), fmt(ratio, 2)])
    cmd = ct_info.get("command") if isinstance(ct_info, dict) else None
    doc.add(Para(f"cyclictest ran beside the loop for the same duration ({machine.total} wake-ups, "
                 f"{machine.overflows} beyond its histogram)" + (f": `{cmd}`" if cmd else "") + "."),
            Table(["latency, us", "loop", "machine (cyclictest)", "loop / machine"], rows))


def iterations_section(doc: Document, data: RunData, figs: dict[str, Path]) -> None:
    doc.add(Heading(1, "Iteration budgets"))
    caps = figures.iteration_caps(data)
    rows = []
    for name, col, label in figures.ITERATION_COLUMNS:
        v = data.col(col)
        v = v[np.isfinite(v)]
        cap = caps.get(name, math.nan)
        if v.size == 0:
            rows.append([label, "-", "-", "-", fmt(cap, 0), "-"])
            continue
        at_cap = int(np.sum(v >= cap)) if math.isfinite(cap) else 0
        rows.append([label, fmt(v.mean(), 2), fmt(np.percentile(v, 99), 1), fmt(v.max(), 0), fmt(cap, 0), str(at_cap)])
    doc.add(Table(["solver", "mean", "p99", "max", "cap", "cycles at cap"], rows))
    status_rows = []
    for col, ok, label in (("ipk_status", 0, "IPK not converged (lengths held)"), ("qp_status", 1, "QP not solved")):
        v = data.col(col)
        v = v[np.isfinite(v)]
        if v.size:
            bad = Counter(int(x) for x in v if int(x) != ok)
            status_rows.append([label, str(sum(bad.values())),
                                ", ".join(f"{k}: {n}" for k, n in sorted(bad.items())) or "-"])
    if status_rows:
        doc.add(Table(["status", "cycles", "by status code"], status_rows))
    fb = data.col("qp_fallback")
    t = data.col("t_s")
    hit = np.flatnonzero(np.isfinite(fb) & (fb > 0))
    fb_events = [e for e in data.events if e.get("kind") == "fallback"]
    when = ", ".join(f"{fmt(t[i], 3)} s (cycle {int(data.col('cycle')[i]) if data.has('cycle') else i})"
                     for i in hit[:20]) + (" ..." if hit.size > 20 else "")
    doc.add(Para(f"QP fallbacks to the exact one-redundancy solution: **{hit.size}** cycles"
                 + (f", at {when}" if hit.size else "") + f"; {len(fb_events)} fallback events."))
    _fig(doc, figs, "fig_iterations.png")


def can_section(doc: Document, data: RunData, figs: dict[str, Path]) -> None:
    doc.add(Heading(1, "CAN"))
    bl = canbus.bus_load(data)
    rate, source = canbus.bitrate(data)
    if bl is None:
        doc.add(Para("No frames in can.log (or no can.log): no bus load from the wire."))
    else:
        cut = "at the SYNC frames" if bl.cut_at_sync else "on a grid of the period (no SYNC in the log)"
        doc.add(Para(f"{bl.frames} frames over {bl.periods} periods, cut {cut}; bitrate {rate:.0f} bit/s "
                     f"({source}). Bits per frame from protocol/busload.py: exact stuff bits of each frame's "
                     f"content, and worst-case stuffing (55 + 10 N for an 11-bit id)."))
        rows = []
        for label, arr in (("exact stuffing", bl.load_exact), ("worst-case stuffing", bl.load_worst),
                           ("loop's own count (cycles.csv bus_bits)", bl.recorded_load)):
            s = budget.stats(arr * 100)
            if s is not None:
                rows.append([label, fmt(s.min), fmt(s.p50), fmt(s.p99), fmt(s.max), fmt(s.mean)])
        bits = budget.stats(bl.bits_worst)
        doc.add(Table(["bus load per period, %", "min", "p50", "p99", "max", "mean"], rows))
        if data.paced is False:
            span = ("Lockstep run: can.log's timestamps run faster than real time, so the load over the log's "
                    "wall-clock span would overstate it; the loads above are per nominal period")
        else:
            span = f"Mean over the whole log's span (exact): {fmt(bl.mean_load_exact * 100)} %"
        doc.add(Para(f"{span}; "
                     f"worst-case bits per period p50 {fmt(bits.p50 if bits else math.nan, 0)}, "
                     f"max {fmt(bits.max if bits else math.nan, 0)}."))
        doc.add(Table(["service", "frames"], [[k, str(v)] for k, v in sorted(bl.by_service.items())]))
        _fig(doc, figs, "fig_busload.png")
    doc.add(Heading(2, "TPDO age and lost frames per drive"))
    rows = []
    for d in canbus.drive_traffic(data):
        a = d.tpdo_age
        rows.append([str(d.cable), str(d.node_id), fmt(a.mean if a else math.nan, 2), fmt(a.p99 if a else math.nan, 1),
                     fmt(a.max if a else math.nan, 0), str(d.stale_cycles), str(d.tpdos_logged),
                     str(d.tpdo_periods_missing), str(d.tpdos_lost), str(d.rpdos_logged),
                     str(d.rpdo_periods_missing), str(d.rpdos_lost)])
    doc.add(Para("TPDO age: cycles since the drive's last TPDO as the loop saw it when it read the feedback "
                 "(0 = it arrived in this cycle; stale cycles: age above 0). Periods missing: SYNC periods, "
                 "between a drive's first and last PDO in can.log, that hold none of its PDOs (a late PDO "
                 "lands in the next period and empties one); lost: PDOs fewer than those periods (never sent)."),
            Table(["cable", "node", "age mean", "age p99", "age max", "stale cycles", "TPDOs logged",
                   "TPDO periods missing", "TPDOs lost", "RPDOs logged", "RPDO periods missing", "RPDOs lost"],
                  rows))
    fc = canbus.frame_counts(data)
    doc.add(Table(["frames", "loop (cycles.csv)", "can.log"], [
        ["sent by the controller", fmt(fc.loop_tx), str(fc.log_tx) if fc.log_has_direction else "- (no direction)"],
        ["received by the controller", fmt(fc.loop_rx), str(fc.log_rx) if fc.log_has_direction else "-"],
    ]))
    traffic = canbus.drive_traffic(data)
    lost_t, lost_r = sum(d.tpdos_lost for d in traffic), sum(d.rpdos_lost for d in traffic)
    late_t = sum(d.tpdo_periods_missing for d in traffic) - lost_t
    drops = data.col("tx_drops")
    refused = f"; **{int(np.nansum(drops))}** frames refused by the bus at send (cycles.csv tx_drops)" \
        if data.has("tx_drops") else ""
    doc.add(Para(f"Frames lost: **{lost_t}** TPDOs and **{lost_r}** RPDOs never logged{refused}; "
                 f"**{late_t}** TPDO periods empty because the answer came after the next SYNC."))


def _err_row(label: str, e: np.ndarray) -> list[str]:
    e = e[np.isfinite(e)]
    if e.size == 0:
        return [label, "-", "-", "-"]
    return [label, human(np.sqrt(np.mean(e ** 2))), human(np.percentile(e, 99)), human(e.max())]


def motion_section(doc: Document, data: RunData, figs: dict[str, Path]) -> None:
    doc.add(Heading(1, "Motion"))
    doc.add(Table(["error, mm", "rms", "p99", "max"], [
        _err_row("tracking (true - desired)", figures.pose_error_mm(data, "true", "desired")),
        _err_row("estimation (estimated - true)", figures.pose_error_mm(data, "est", "true")),
        _err_row("estimated - desired", figures.pose_error_mm(data, "est", "desired")),
    ]))
    if not data.has("true_x"):
        doc.add(Para("No plant truth in this run (a deployment): tracking and estimation errors against the "
                     "truth are unknown."))
    else:
        _truth_paragraphs(doc, data)
    lo, hi = figures.tension_bounds(data)
    rows = []
    has_true = any(data.has(f"tension_true_{i}") for i in range(1, data.n_cables + 1))
    for i in range(1, data.n_cables + 1):
        cmd, meas = data.col(f"tension_cmd_{i}"), data.col(f"tension_meas_{i}")
        below = int(np.sum(cmd[np.isfinite(cmd)] < lo - 1e-6)) if math.isfinite(lo) else 0
        above = int(np.sum(cmd[np.isfinite(cmd)] > hi + 1e-6)) if math.isfinite(hi) else 0
        row = [str(i), _nanmin(cmd), _nanmax(cmd), _nanmin(meas), _nanmax(meas)]
        if has_true:
            true = data.col(f"tension_true_{i}")
            d = meas - true
            d = d[np.isfinite(d)]
            row += [_nanmin(true), _nanmax(true), fmt(np.sqrt(np.mean(d * d)) if d.size else math.nan)]
        rows.append(row + [str(below), str(above)])
    head = ["cable", "allocated min, N", "allocated max, N", "measured min, N", "measured max, N"]
    if has_true:
        head += ["true min, N", "true max, N", "measured - true rms, N"]
    doc.add(Para(f"Tension bounds: Tmin {fmt(lo)} N, Tmax {fmt(hi)} N."
                 + (" Measured = the load cell at the tower; true = the plant's tension at the tower (the "
                    "load cell's input before its gain, offset and noise)." if has_true else "")),
            Table(head + ["cycles below Tmin", "cycles above Tmax"], rows))
    rows = []
    for i in range(1, data.n_cables + 1):
        cmd, meas = data.col(f"length_cmd_{i}"), data.col(f"length_meas_{i}")
        diff = np.abs(cmd - meas)
        rows.append([str(i), fmt(np.nanmin(cmd) if np.isfinite(cmd).any() else math.nan, 4),
                     fmt(np.nanmax(cmd) if np.isfinite(cmd).any() else math.nan, 4),
                     fmt(np.nanmax(diff) * 1e3 if np.isfinite(diff).any() else math.nan, 2)])
    doc.add(Table(["cable", "commanded min, m", "commanded max, m", "max |commanded - encoder|, mm"], rows))
    doc.add(Para("Commanded - encoder is not a tracking error: in CSP a target sent after SYNC k is reached at "
                 "SYNC k+2 (can-protocol.md 1.7), so at cable speed v it leads the encoder by about 2 v T."))
    for name in ("fig_pose.png", "fig_plan.png", "fig_robot.png", "fig_errors.png", "fig_tensions.png", "fig_mass.png",
                 "fig_payload.png", "fig_lengths.png"):
        _fig(doc, figs, name)


def _nanmin(a: np.ndarray) -> str:
    return fmt(np.nanmin(a) if np.isfinite(a).any() else math.nan)


def _nanmax(a: np.ndarray) -> str:
    return fmt(np.nanmax(a) if np.isfinite(a).any() else math.nan)


def _raw_leaves(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted key -> value of a nested dict (lists of dicts numbered from 1), values as recorded."""
    if isinstance(obj, dict) and obj:
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(_raw_leaves(v, f"{prefix}{k}."))
        return out
    if isinstance(obj, list) and obj and all(isinstance(x, dict) for x in obj):
        out = {}
        for i, x in enumerate(obj, start=1):
            out.update(_raw_leaves(x, f"{prefix}{i}."))
        return out
    return {prefix.rstrip("."): obj}


def _description_differences(model: Any, plant: Any) -> list[list[str]]:
    """[key, model value, plant value] of every key where the plant's description differs from the
    model's, the values as recorded (not rounded: a difference must not round away)."""
    a, b = _raw_leaves(model or {}), _raw_leaves(plant or {})
    text = lambda v: "-" if v is None else (v if isinstance(v, str) else json.dumps(v))  # noqa: E731
    return [[k, text(a.get(k)), text(b.get(k))] for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def _truth_paragraphs(doc: Document, data: RunData) -> None:
    """What the truth is: which plant, how the real robot differs from the model, its mass, the scenario."""
    run = data.run
    kind = run.get("plant")
    plant_txt = {"static": "the static plant (in equilibrium at every SYNC: no inertia, no rope dynamics)",
                 "dynamic": "the dynamic plant (MoorDyn lumped-mass cables, the end-effector's inertia)"}
    doc.add(Para(f"The truth is the embedded rig's plant: {plant_txt.get(kind, 'of unrecorded kind')}."))
    if isinstance(run.get("plant_robot"), dict):
        diff = _description_differences(run.get("robot"), run.get("plant_robot"))
        if diff:
            doc.add(Para("The real robot (the plant's description) differs from the controller's model in:"),
                    Table(["key", "model", "plant"], diff))
        else:
            doc.add(Para("The plant's description is the model's: a twin, the truth proves the solvers, not the "
                         "robot."))
    if data.has("mass_true_kg"):
        m = data.col("mass_true_kg")
        model = (run.get("robot") or {}).get("effector", {}).get("mass_kg") if isinstance(run.get("robot"), dict) else None
        fin = m[np.isfinite(m)]
        row = [fmt(model), _nanmin(m), _nanmax(m), fmt(fin[-1] if fin.size else math.nan)]
        head = ["model, kg", "true min, kg", "true max, kg", "true final, kg"]
        if data.has("mass_est_kg"):
            e = data.col("mass_est_kg")
            fe = e[np.isfinite(e)]
            row.append(fmt(fe[-1] if fe.size else math.nan))
            head.append("estimated final, kg")
        doc.add(Para("End-effector mass (effector + payload):"), Table(head, [row]))
    sc = run.get("scenario")
    if isinstance(sc, dict) and isinstance(sc.get("events"), list):
        rows = []
        fired = {f.get("index"): f.get("t_s") for f in sc.get("fired") or [] if isinstance(f, dict)}
        for n, e in enumerate(sc["events"], start=1):
            if not isinstance(e, dict):
                continue
            kind_e = str(e.get("kind", "?"))
            what = {"payload": lambda: f"{fmt(e.get('mass_kg'))} kg over {fmt(e.get('ramp_s'), 2)} s",
                    "force": lambda: f"{e.get('force_N')} N for {fmt(e.get('duration_s'), 2)} s"}.get(
                kind_e, lambda: f"hook 0x2000:{e.get('hook')} = {e.get('value')}")()
            took = fired.get(e.get("index", n))
            rows.append([fmt(e.get("at_s"), 2), kind_e, "all" if e.get("node") is None else str(e.get("node")), what,
                         fmt(took, 2) if took is not None else ("never" if "fired" in sc else "-")])
        doc.add(Para(f"Scenario {sc.get('source', '')} (s from the moment every drive was in OPERATION ENABLED, "
                     "about the start of the motion; 'took effect' is the end of the period it acted in):"),
                Table(["at, s", "kind", "node", "what", "took effect, s"], rows))


def _state_name(code: Any) -> str:
    try:
        from protocol.cia402 import State

        return State(int(code)).name
    except Exception:  # protocol.cia402 absent, or a code outside the table
        return str(code)


def _detail(d: Any) -> str:
    if d is None:
        return ""
    if isinstance(d, dict) and set(d) >= {"from", "to"}:
        rest = {k: v for k, v in d.items() if k not in ("from", "to")}
        return f"{d['from']} -> {d['to']}" + (f" {human_json(rest, 4)}" if rest else "")
    return d if isinstance(d, str) else human_json(d, 4)


def events_section(doc: Document, data: RunData, figs: dict[str, Path]) -> None:
    doc.add(Heading(1, "Events"))
    summary = data.run.get("summary") if isinstance(data.run.get("summary"), dict) else {}
    faults = summary.get("faults") if isinstance(summary.get("faults"), list) else []
    if faults:
        doc.add(Para("Faults (the first is the cause of the stop; kinds: cli.md):"),
                Table(["cycle", "node", "kind", "reason"],
                      [[fmt(f.get("cycle")), fmt(f.get("node")) if f.get("node") is not None else "-",
                        str(f.get("kind", "")), str(f.get("reason", ""))] for f in faults if isinstance(f, dict)]))
    counts = Counter(str(e.get("kind")) for e in data.events)
    if counts:
        doc.add(Table(["kind", "count"], [[k, str(v)] for k, v in sorted(counts.items())]))
    else:
        doc.add(Para("No events recorded."))
    # drive state changes seen in cycles.csv (the state columns), beside the events
    changes = []
    cyc_t = data.col("t_s")
    for i in range(1, data.n_cables + 1):
        s = data.col(f"state_{i}")
        ok = np.isfinite(s)
        idx = np.flatnonzero(ok)
        if idx.size < 2:
            continue
        jumps = idx[1:][np.diff(s[idx]) != 0]
        for j in jumps[:20]:
            prev = s[idx[idx < j][-1]]
            changes.append([fmt(cyc_t[j], 3), str(i), f"{_state_name(prev)} -> {_state_name(s[j])}"])
    if changes:
        doc.add(Para("Drive state changes in the cyclic phase (cycles.csv state columns):"),
                Table(["t, s", "cable", "change"], changes))
    rows = []
    for e in data.events[:MAX_EVENT_ROWS]:
        rows.append([fmt(e.get("t_s"), 4), fmt(e.get("cycle")), str(e.get("kind")), fmt(e.get("node")),
                     _detail(e.get("detail"))])
    if rows:
        more = len(data.events) - MAX_EVENT_ROWS
        doc.add(Table(["t, s", "cycle", "kind", "node", "detail"], rows))
        if more > 0:
            doc.add(Para(f"... and {more} more events in events.jsonl."))
    _fig(doc, figs, "fig_events.png")


def machine_section(doc: Document, data: RunData) -> None:
    doc.add(Heading(1, "Machine and software"))
    machine = data.run.get("machine")
    if isinstance(machine, dict) and machine:
        rows = [[k, v] for k, v in _flatten({k: v for k, v in machine.items() if k != "packages"})]
        doc.add(Table(["machine", "value"], rows))
        rt = machine.get("preempt_rt")
        if rt is None and isinstance(data.run.get("realtime"), dict):
            rt = data.run["realtime"].get("preempt_rt")  # the loop's real-time probe records it too
        if rt is not None:
            doc.add(Para(f"Kernel: **{'PREEMPT_RT' if rt else 'not PREEMPT_RT'}**"
                         + (f" ({machine['preempt_rt_source']})" if machine.get("preempt_rt_source") else "") + "."))
    else:
        doc.add(Para("The machine was not recorded in run.json."))
    realtime = data.run.get("realtime")
    if isinstance(realtime, dict) and realtime:
        pol = "SCHED_FIFO" if realtime.get("sched_fifo") else realtime.get("policy", "SCHED_OTHER (FIFO not granted)")
        doc.add(Para(f"Scheduling granted to the loop: **{pol}**, priority {realtime.get('priority', '-')}."),
                Table(["real-time setting", "value"],
                      [[k, v] for k, v in _flatten({k: v for k, v in realtime.items() if k != "cyclictest"})]))
    else:
        doc.add(Para("The real-time settings granted were not recorded in run.json."))
    versions: dict[str, Any] = {}
    if isinstance(machine, dict) and isinstance(machine.get("packages"), dict):
        versions.update(machine["packages"])
    if isinstance(data.run.get("versions"), dict):
        versions.update(data.run["versions"])
    if versions:
        doc.add(Table(["package", "version"], [[k, str(v) if v is not None else "not installed"]
                                               for k, v in sorted(versions.items())]))
    robot = data.run.get("robot")
    if robot:
        doc.add(Para("The robot description used:"),
                Code(_robot_text(robot)))
    else:
        doc.add(Para("The robot description was not recorded in run.json."))


def _robot_text(robot: Any) -> str:
    """The robot description, one top-level key (or TOML section) per line."""
    if isinstance(robot, str):
        return robot
    if isinstance(robot, dict):
        return "\n".join(f"{k} = {json.dumps(v)}" for k, v in robot.items())
    return json.dumps(robot)


def build_document(data: RunData, figs: dict[str, Path], machine: CyclictestResult | None,
                   extra_problems: list[str]) -> Document:
    run_id = data.run.get("run_id") or data.run_dir.name
    doc = Document(f"cablebot run report: {run_id}")
    verdict_section(doc, data, figs, extra_problems)
    run_section(doc, data)
    problems_section(doc, data, extra_problems)
    budget_section(doc, data, figs)
    lateness_section(doc, data, machine, figs)
    iterations_section(doc, data, figs)
    can_section(doc, data, figs)
    motion_section(doc, data, figs)
    events_section(doc, data, figs)
    machine_section(doc, data)
    appendix_section(doc, data)
    return doc
