"""run.json's summary for people: grouped by what it is about, each key with a label and its unit.

:func:`grouped` sorts every leaf of the summary (dotted keys, as :func:`leaves` flattens it) into the
groups of :data:`GROUPS` by the first matching entry of :data:`LABELS`; the safety supervision's
per-drive counters become one table with a row per drive (:func:`safety_table`). A key that no entry
names (one a newer recorder added) goes to "Other recorded figures" under its raw key: nothing recorded
is dropped. The appendix of the report shows the summary as the recorder wrote it, raw keys and all.
"""

from __future__ import annotations

import math
import re
from typing import Any

from .numbers import human, human_json

CONFIGURATION, TIMING, BUS, MOTION, ESTIMATOR, SAFETY, AFTER_FAULT, STARTUP, OTHER = (
    "Configuration", "Timing", "Bus lines", "Tracking and solvers", "Estimator and payload", "Safety counters",
    "After the fault stop (the platform, from the plant's truth)", "Start-up times", "Other recorded figures")
GROUPS = (CONFIGURATION, TIMING, BUS, MOTION, ESTIMATOR, SAFETY, AFTER_FAULT, STARTUP, OTHER)

# (dotted-key pattern, group, label, unit). Patterns are full matches; the first that matches wins.
# "{1}" in a label is the pattern's first group.
LABELS: tuple[tuple[str, str, str, str], ...] = (
    # run.json's own keys (shown with the summary's configuration)
    (r"run_id", CONFIGURATION, "run id", ""),
    (r"started_utc", CONFIGURATION, "started", "UTC"),
    (r"command", CONFIGURATION, "command", ""),
    (r"run_dir", CONFIGURATION, "run folder (where the recorder wrote it)", ""),
    (r"trajectory", CONFIGURATION, "trajectory", ""),
    (r"method", CONFIGURATION, "IPK method (`--method`)", ""),
    (r"rate_hz", CONFIGURATION, "control rate", "Hz"),
    (r"period_us", CONFIGURATION, "control period", "us"),
    (r"duration_s", CONFIGURATION, "duration asked (`--duration`)", "s"),
    (r"stop_after_s", CONFIGURATION, "motion stopped after (duration or trajectory's end)", "s"),
    (r"trajectory_s", CONFIGURATION, "trajectory's length", "s"),
    (r"interface", CONFIGURATION, "CAN interface", ""),
    (r"channel", CONFIGURATION, "CAN channel", ""),
    (r"bitrate_bit_s", CONFIGURATION, "CAN bitrate", "bit/s"),
    (r"plant", CONFIGURATION, "embedded rig's plant (`--plant`)", ""),
    (r"feedforward", CONFIGURATION, "inertial feed-forward (`--feedforward`)", ""),
    (r"damping", CONFIGURATION, "damping (platform and cables)", ""),
    # timing
    (r"cycles", TIMING, "cycles recorded", ""),
    (r"overruns", TIMING, "overruns (cycles that missed their period)", ""),
    (r"skipped_periods", TIMING, "periods skipped", ""),
    (r"cycle_time_us\.(p50|p99|max)", TIMING, "cycle compute {1}", "us"),
    (r"cycle_time_stopped_us\.cycles", TIMING, "cycles with every drive stopped (not in the budget)", "cycles"),
    (r"cycle_time_stopped_us\.(p50|p99|max)", TIMING, "cycle compute {1}, every drive stopped", "us"),
    (r"dropped_rows", TIMING, "cycle rows the recorder dropped (queue full)", ""),
    # bus lines (controller/loop/runner.py _bus_lines: per line, numbered from 1)
    (r"bus_lines\.(\d+)\.name", BUS, "line {1}: name", ""),
    (r"bus_lines\.(\d+)\.bitrate_bit_s", BUS, "line {1}: bitrate", "bit/s"),
    (r"bus_lines\.(\d+)\.max_load", BUS, "line {1}: load limit (`bus.max_load`)", ""),
    (r"bus_lines\.(\d+)\.load_mean", BUS, "line {1}: bus load, mean over the cycles", ""),
    (r"bus_lines\.(\d+)\.load_max", BUS, "line {1}: bus load, max of a cycle", ""),
    (r"bus_lines\.(\d+)\.bits_per_cycle_max", BUS, "line {1}: bits in a cycle, max", "bit"),
    (r"bus_lines\.(\d+)\.drives", BUS, "line {1}: drives (node ids)", ""),
    (r"tx_drops", TIMING, "frames the bus refused at send", ""),
    # motion
    (r"tracking_error_mm\.(rms|max)", MOTION, "tracking error (true - desired pose) {1}", "mm"),
    (r"pose_error_mm\.(rms|max)", MOTION, "estimate error (estimated - true pose) {1}", "mm"),
    (r"ipk_iterations\.(mean|max)", MOTION, "IPK iterations per cycle, {1}", ""),
    (r"qp_fallbacks", MOTION, "QP fallbacks to the exact solution", "cycles"),
    # estimator and payload
    (r"mass_estimate_kg", ESTIMATOR, "payload mass estimation", ""),
    (r"mass_estimate_kg\.final", ESTIMATOR, "mass estimate at the end", "kg"),
    (r"mass_estimate_kg\.max", ESTIMATOR, "mass estimate, max", "kg"),
    (r"mass_true_kg\.final", ESTIMATOR, "true mass at the end (the plant's)", "kg"),
    (r"safety\.mass_from_load_cells_kg", ESTIMATOR, "mass the capacity check saw (window mean at the end)", "kg"),
    (r"safety\.estimator_bound", ESTIMATOR, "estimator supervision: bound on the NIS window mean", ""),
    (r"load_cell_rejects", ESTIMATOR, "cycles the load cells were left out (disagreeing with the lengths)",
     "cycles"),
    (r"innovation_rejects", ESTIMATOR, "cycles the tensions failed the validation gate", "cycles"),
    (r"innovation_releases", ESTIMATOR, "lasting gate rejections released (a new payload)", ""),
    # the wrench's weighing (--weighing; controller/loop/rope_weighing.py)
    (r"weighing\.source", ESTIMATOR, "weighing (the wrench's mass from)", ""),
    (r"weighing\.mass_kg\.final", ESTIMATOR, "weighing: mass at the end", "kg"),
    (r"weighing\.mass_kg\.max", ESTIMATOR, "weighing: mass, max", "kg"),
    (r"weighing\.rebuilds", ESTIMATOR, "weighing: rope modes rebuilt", ""),
    (r"weighing\.rebuild_failures", ESTIMATOR, "weighing: rebuilds that failed (the modes kept)", ""),
    (r"weighing\.rebuild_waits", ESTIMATOR, "weighing: lockstep cycles that waited for a rebuild", "cycles"),
    (r"weighing\.fpk_failures", ESTIMATOR, "weighing: cycles without a static equilibrium (mass held)", "cycles"),
    (r"weighing\.releases", ESTIMATOR, "weighing: releases (the mass taken to have changed)", ""),
    (r"weighing\.last_rebuild_error", ESTIMATOR, "weighing: the last failed rebuild's reason", ""),
    (r"rope_identification", ESTIMATOR, "rope identification", ""),
    (r"rope_identification\.ea_scale", ESTIMATOR, "rope identification: EA scale", ""),
    (r"rope_identification\.rope_weight_scale", ESTIMATOR, "rope identification: rope weight scale", ""),
    (r"rope_identification\.target_ea_scale", ESTIMATOR, "rope identification: EA scale identified", ""),
    (r"rope_identification\.target_rope_weight_scale", ESTIMATOR,
     "rope identification: weight scale identified", ""),
    (r"rope_identification\.sigma", ESTIMATOR, "rope identification: sd of (EA, weight) scales", ""),
    (r"rope_identification\.cycles_used", ESTIMATOR, "rope identification: cycles used", "cycles"),
    (r"rope_identification\.cycles_rejected", ESTIMATOR, "rope identification: cycles rejected", "cycles"),
    (r"rope_identification\.held", ESTIMATOR, "rope identification: held", ""),
    (r"rope_identification\.calibrated", ESTIMATOR, "rope identification: calibrated", ""),
    (r"rope_identification\.(.+)", ESTIMATOR, "rope identification: {1}", ""),
    # safety (the per-drive counters are the safety table's rows)
    (r"faults", SAFETY, "faults (the events' table lists them)", ""),
    (r"safety\.bad_frames", SAFETY, "frames of a wrong length from the drives (TPDO, heartbeat, EMCY)", ""),
    (r"safety\.targets_clamped_cycles", SAFETY, "cycles with a target clamped to the drives' speed and "
     "acceleration", "cycles"),
    (r"stop_reason", SAFETY, "stop reason", ""),
    # the path against the description's break-safe map (controller/loop/break_safe_region.py)
    (r"break_safety", SAFETY, "break safety of the path (the description's break-safe map)", ""),
    (r"break_safety\.map", SAFETY, "break-safe map", ""),
    (r"break_safety\.samples", SAFETY, "path samples judged", ""),
    (r"break_safety\.unsafe_samples", SAFETY, "path samples where a break may not be caught", ""),
    (r"break_safety\.unsafe_share", SAFETY, "share of the path where a break may not be caught", ""),
    (r"break_safety\.first_unsafe", SAFETY, "first such sample", ""),
    (r"break_safety\.required", SAFETY, "break safety required (safety.require_break_safe)", ""),
    (r"break_safety\.stale", SAFETY, "why the map may not be this robot's (none: it is)", ""),
    # after a fault stop on the embedded rig (controller/loop/post_fault.py)
    (r"post_fault", AFTER_FAULT, "recording after a fault stop", ""),
    (r"post_fault\.outcome", AFTER_FAULT, "outcome", ""),
    (r"post_fault\.fault_cycle", AFTER_FAULT, "fault at cycle", ""),
    (r"post_fault\.fault_t_s", AFTER_FAULT, "fault at", "s"),
    (r"post_fault\.recorded_s", AFTER_FAULT, "recorded after the fault", "s"),
    (r"post_fault\.at_rest_after_s", AFTER_FAULT, "at rest after the fault", "s"),
    (r"post_fault\.rest\.speed_m_s", AFTER_FAULT, "at rest: speed under", "m/s"),
    (r"post_fault\.rest\.hold_s", AFTER_FAULT, "at rest: held for", "s"),
    (r"post_fault\.limit_s", AFTER_FAULT, "recording limit", "s"),
    (r"post_fault\.truth_cycles", AFTER_FAULT, "cycles with the plant's truth", "cycles"),
    (r"post_fault\.pose_at_fault_m", AFTER_FAULT, "pose at the fault (x, y, z)", "m"),
    (r"post_fault\.pose_end_m", AFTER_FAULT, "pose at the end (x, y, z)", "m"),
    (r"post_fault\.speed_end_m_s", AFTER_FAULT, "speed at the end", "m/s"),
    (r"post_fault\.displacement_m", AFTER_FAULT, "displacement, fault to end", "m"),
    (r"post_fault\.lowest_z_m", AFTER_FAULT, "lowest z (the pond's surface is z = 0)", "m"),
    (r"post_fault\.lowest_z_after_s", AFTER_FAULT, "lowest z reached after the fault", "s"),
    (r"post_fault\.lowest_z_pose_m", AFTER_FAULT, "pose at the lowest z (x, y, z)", "m"),
    (r"post_fault\.peak_speed_m_s", AFTER_FAULT, "peak speed", "m/s"),
    (r"post_fault\.peak_tensions_tower_N", AFTER_FAULT, "peak tension at each tower (cables 1..n)", "N"),
    (r"post_fault\.peak_tension_N", AFTER_FAULT, "peak tension, any tower", "N"),
    (r"post_fault\.peak_tension_cable", AFTER_FAULT, "peak tension's cable", ""),
    (r"post_fault\.(.+)", AFTER_FAULT, "{1}", ""),
    # start-up: seconds from the command's start (controller/loop/runner.py wall)
    (r"wall_s\.constructed", STARTUP, "controller built (robot model, solvers)", "s"),
    (r"wall_s\.rig_built", STARTUP, "embedded rig built (drives, plant)", "s"),
    (r"wall_s\.checked", STARTUP, "trajectory checked (workspace, IPK)", "s"),
    (r"wall_s\.configured", STARTUP, "drives configured (NMT, SDO)", "s"),
    (r"wall_s\.start_checked", STARTUP, "start checks done (capacity, pose)", "s"),
    (r"wall_s\.first_cycle", STARTUP, "first cycle", "s"),
    (r"wall_s\.run_end", STARTUP, "run ended", "s"),
    (r"wall_s\.report_written", STARTUP, "report written", "s"),
    (r"wall_s\.(.+)", STARTUP, "{1}", "s"),
)
#: Per-drive counters of the safety summary: key -> column header of the safety table.
PER_DRIVE = {"tpdo_rejected": "TPDOs rejected (implausible jump)", "tpdo_bad_length": "TPDOs of a wrong length"}
#: Keys whose null means the feature was off (the recorder writes null then).
OFF_WHEN_NULL = ("mass_estimate_kg", "rope_identification")
#: Keys whose null says something else (the text shown for it).
NULL_TEXT = {"post_fault": "none (no fault stop, or no plant truth to record)"}
_COMPILED = [(re.compile(p), g, label, unit) for p, g, label, unit in LABELS]


def leaves(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted key -> value of a nested dict; lists of dicts are numbered from 1, other lists kept whole."""
    if isinstance(obj, dict) and obj:
        out: dict[str, Any] = {}
        for k, v in obj.items():
            out.update(leaves(v, f"{prefix}{k}."))
        return out
    if isinstance(obj, list) and obj and all(isinstance(x, dict) for x in obj):
        out = {}
        for i, x in enumerate(obj, start=1):
            out.update(leaves(x, f"{prefix}{i}."))
        return out
    return {prefix.rstrip("."): obj}


def value_text(v: Any, sig: int = 4) -> str:
    """A value for people: numbers to ``sig`` significant figures, booleans as on/off, None as '-'."""
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, str):
        return v
    if isinstance(v, float) and math.isnan(v):
        return "-"
    if isinstance(v, (int, float)) or v is None:
        return human(v, sig)
    return human_json(v, sig)


def label_of(key: str) -> tuple[str, str, str] | None:
    """(group, label, unit) of a dotted key, None when no entry names it."""
    for rx, group, label, unit in _COMPILED:
        m = rx.fullmatch(key)
        if m:
            return group, label.replace("{1}", m.group(1) if m.groups() else ""), unit
    return None


def _is_per_drive(key: str) -> bool:
    parts = key.split(".")
    return len(parts) == 3 and parts[0] == "safety" and parts[1] in PER_DRIVE


def grouped(summary: dict[str, Any], run: dict[str, Any] | None = None) -> dict[str, list[list[str]]]:
    """Group -> rows [label, value, unit] of the summary's leaves (and run.json's configuration keys of
    ``run``: those of :data:`LABELS`' configuration group). The per-drive safety counters and the
    fault list's entries are left to :func:`safety_table` and the events' table; every other leaf is
    somewhere."""
    out: dict[str, list[list[str]]] = {g: [] for g in GROUPS}
    seen: set[str] = set()
    items: list[tuple[str, Any]] = []
    for k in ("run_id", "started_utc", "command", "trajectory", "method", "rate_hz", "period_us", "duration_s",
              "interface", "channel", "bitrate_bit_s", "plant"):
        if run is not None and k in run and not isinstance(run[k], (dict, list)):
            items.append((k, run[k]))
    flat = leaves(summary)
    faults = summary.get("faults")
    for key, v in flat.items():
        if key.startswith("faults.") and isinstance(faults, list):
            continue  # the events' table lists each fault
        if key == "faults":
            v = len(v) if isinstance(v, list) else v
        if v is None and key in OFF_WHEN_NULL:
            v = "off"
        elif v is None and key in NULL_TEXT:
            v = NULL_TEXT[key]
        items.append((key, v))
    if isinstance(faults, list) and faults and "faults" not in flat:
        items.append(("faults", len(faults)))
    for key, v in items:
        if _is_per_drive(key):
            continue
        lab = label_of(key)
        if lab is None:
            out[OTHER].append([f"`{key}`", value_text(v), ""])
            continue
        group, label, unit = lab
        if group == CONFIGURATION and label in seen:
            continue  # run.json and the summary both record it (rate, method, trajectory, plant)
        seen.add(label)
        out[group].append([label, value_text(v), unit or "-"])
    return {g: rows for g, rows in out.items() if rows}


def safety_table(summary: dict[str, Any]) -> tuple[list[str], list[list[str]]] | None:
    """The per-drive safety counters as one table: a row per drive, a column per counter (None when
    the summary has no per-drive counters: a run folder recorded before them)."""
    safety = summary.get("safety")
    if not isinstance(safety, dict):
        return None
    cols = [k for k in PER_DRIVE if isinstance(safety.get(k), dict)]
    cols += sorted(k for k, v in safety.items() if isinstance(v, dict) and k not in PER_DRIVE)
    if not cols:
        return None
    drives = sorted({str(n) for k in cols for n in safety[k]}, key=lambda s: (not s.isdigit(), int(s) if s.isdigit()
                                                                             else 0, s))
    faults = summary.get("faults") if isinstance(summary.get("faults"), list) else []
    rows = []
    for d in drives:
        kinds = [str(f.get("kind") or "?") for f in faults if isinstance(f, dict) and str(f.get("node")) == d]
        rows.append([d] + [value_text(safety[k].get(d)) for k in cols] + [", ".join(kinds) or "-"])
    return ["drive (node)"] + [PER_DRIVE.get(k, f"`{k}`") for k in cols] + ["faults"], rows
