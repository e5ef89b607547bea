"""The report's figures (matplotlib, Agg, no pyplot state): one PNG per topic in the run folder.

Each function takes the loaded run and the output path, draws with the object-oriented API on a
fresh :class:`matplotlib.figure.Figure` (nothing global, safe beside other threads), and returns
the path, or None when the run holds nothing to draw for it. Figures are small (dpi 80) so that a
report of a long run still takes seconds.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from . import budget, canbus  # noqa: E402
from .cyclictest import CyclictestResult  # noqa: E402
from .load import RunData  # noqa: E402
from .robot_figure import robot_figure  # noqa: E402

DPI = 80
_POSE = (("desired", "desired", "-"), ("est", "estimated", "--"), ("true", "true (plant)", ":"))


def _new(rows: int = 1, cols: int = 1, w: float = 8.0, h: float = 3.2, **kw):
    fig = Figure(figsize=(w, h * rows), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes


def _save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    return path


def _time(data: RunData) -> np.ndarray:
    t = data.col("t_s")
    return t if np.isfinite(t).any() else np.arange(data.n_cycles, dtype=float)


def lateness_histogram(data: RunData, path: Path, machine: CyclictestResult | None = None) -> Path | None:
    late = budget.lateness(data)
    if late.stats is None:
        return None
    fig, ax = _new()
    a = ax[0, 0]
    last = int(np.flatnonzero(late.histogram).max()) + 1 if late.histogram.any() else 1
    # one filled step outline, not one bar per 1 us bucket: a loaded machine's lateness spans 1e5 buckets
    a.stairs(late.histogram[:last], np.arange(last + 1), fill=True, color="tab:blue", label="loop")
    if machine is not None and machine.histogram.size:
        h = machine.histogram
        m_last = int(np.flatnonzero(h).max()) + 1 if h.any() else 1
        # scale the machine's counts to the loop's number of cycles so the shapes compare
        scale = late.cycles / max(1, machine.total)
        a.step(np.arange(m_last), h[:m_last] * scale, where="post", color="tab:red",
               label=f"cyclictest (x{scale:.3g})")
    a.set_yscale("log")
    a.set_xlabel("cycle-start lateness, us (1 us buckets)")
    a.set_ylabel("cycles")
    title = f"lateness: p50 {late.stats.p50:.1f} us, p99 {late.stats.p99:.1f} us, max {late.stats.max:.0f} us"
    if data.paced is False:
        title = "lockstep run (not paced): no lateness measured, 0 by construction"
    if late.overflows:
        title += f", {late.overflows} beyond {len(late.histogram)} us"
    a.set_title(title)
    a.legend()
    return _save(fig, path)


def stage_times(data: RunData, path: Path) -> Path | None:
    rows = budget.budget_table(data)
    present = [r for r in rows if r.stats is not None]
    if not present:
        return None
    fig, ax = _new(2, 1)
    a = ax[0, 0]
    mask = budget.controlled(data)   # (the budget's cycles: those with every drive stopped apart)
    series = [data.col(f"t_{r.name}_us")[mask] for r in present]
    series = [s[np.isfinite(s)] for s in series]
    a.boxplot(series, whis=(1, 99), showfliers=True, flierprops={"markersize": 2})
    a.set_xticks(range(1, len(present) + 1), [r.name for r in present])
    for i, r in enumerate(present, start=1):
        if math.isfinite(r.budget_us):
            a.hlines(r.budget_us, i - 0.4, i + 0.4, colors="tab:red")
    a.set_yscale("log")
    a.set_ylabel("compute time, us")
    a.set_title("stage times (box: quartiles, whiskers p1-p99, red: budget)")
    b = ax[1, 0]
    t = _time(data)
    b.plot(t, data.col("t_cycle_us"), lw=0.6, label="cycle compute")
    period = budget.period_us(data)
    if math.isfinite(period):
        b.axhline(period, color="k", lw=0.8, ls="--", label="period")
    cyc_budget = budget.stage_budgets(data).get("cycle", math.nan)
    if math.isfinite(cyc_budget) and cyc_budget != period:
        b.axhline(cyc_budget, color="tab:red", lw=0.8, label="cycle budget")
    b.set_yscale("log")
    b.set_xlabel("t, s")
    b.set_ylabel("us")
    b.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


def iteration_caps(data: RunData) -> dict[str, float]:
    """Iteration caps from run.json's ``iteration_caps`` by solver key (``qp``, ``fpk``, ``ipk_outer``, ``ipk``).

    Keys are matched exactly after dropping a ``_max_iter`` / ``_cap`` suffix, so ``ipk_outer`` (the
    IPK's allocate+finish rounds) is never taken for a cap on the per-cable Newton iterations.
    """
    raw = data.run.get("iteration_caps")
    out: dict[str, float] = {}
    if isinstance(raw, dict):
        for key, val in raw.items():
            if isinstance(val, (int, float)) and not isinstance(val, bool):
                name = str(key).lower()
                for suffix in ("_max_iter", "_max_iterations", "_cap", "_iterations"):
                    if name.endswith(suffix):
                        name = name[: -len(suffix)]
                out[name] = float(val)
    return out


#: (cap key, cycles.csv column, label) of each iteration count the report shows.
ITERATION_COLUMNS = (("ipk", "ipk_iterations_max", "IPK Newton (largest per cable)"),
                     ("ipk_outer", "ipk_outer", "IPK rounds (allocate+finish)"),
                     ("fpk", "fpk_iterations", "FPK"), ("qp", "qp_iterations", "QP"))


def iterations(data: RunData, path: Path) -> Path | None:
    present = [c for c in ITERATION_COLUMNS if data.has(c[1])]
    if not present and not data.has("qp_fallback"):
        return None
    caps = iteration_caps(data)
    fig, ax = _new(1, len(present) + 1, w=2.6 * (len(present) + 1), h=3.0)
    for a, (name, col, label) in zip(ax[0], present):
        v = data.col(col)
        v = v[np.isfinite(v)].astype(int)
        cap = caps.get(name, math.nan)
        top = int(max(v.max(initial=0), cap if math.isfinite(cap) else 0)) + 2
        a.hist(v, bins=np.arange(-0.5, top + 0.5), color="tab:blue")
        a.set_yscale("log")  # the rare cycles near the cap are the point: a linear axis hides them
        if math.isfinite(cap):
            a.axvline(cap, color="tab:red", label=f"cap {cap:.0f}")
            a.legend(fontsize="small")
        a.set_title(label)
        a.set_xlabel("iterations")
    ax[0, 0].set_ylabel("cycles")
    a = ax[0, -1]
    t = _time(data)
    fb = data.col("qp_fallback")
    hit = np.isfinite(fb) & (fb > 0)
    a.plot(t, np.cumsum(hit), drawstyle="steps-post", color="tab:orange")
    a.set_ylim(0, max(1, int(hit.sum())) * 1.1)  # a count: no negative axis when there is none
    a.set_title(f"QP fallbacks: {int(hit.sum())}")
    a.set_xlabel("t, s")
    a.set_ylabel("cumulative")
    return _save(fig, path)


def bus_load(data: RunData, path: Path) -> Path | None:
    bl = canbus.bus_load(data)
    if bl is None or bl.periods == 0:
        return None
    fig, ax = _new()
    a = ax[0, 0]
    if data.paced is False:
        # lockstep: can.log's clock runs faster than the run; the period count is the run's time
        t, xlabel = np.arange(bl.periods) * bl.period_us * 1e-6, "t, s (SYNC periods x period; lockstep run)"
    else:
        t, xlabel = bl.t_s, "t, s (can.log clock, from the first frame)"
    a.plot(t, bl.load_worst * 100, lw=0.7, color="tab:red", label="worst-case stuffing")
    a.plot(t, bl.load_exact * 100, lw=0.7, color="tab:blue", label="exact stuffing")
    robot = data.run.get("robot")
    max_load = robot.get("bus", {}).get("max_load") if isinstance(robot, dict) and isinstance(robot.get("bus"), dict) else None
    if isinstance(max_load, (int, float)):
        a.axhline(max_load * 100, color="k", ls="--", lw=0.8, label=f"max_load {max_load:.0%}")
    a.set_ylim(0, max(100.0, float(np.nanmax(bl.load_worst)) * 110))
    a.set_xlabel(xlabel)
    a.set_ylabel(f"% of {bl.bitrate_bit_s / 1e3:.0f} kbit/s")
    a.set_title("bus load per period (from can.log)")
    a.legend(fontsize="small")
    return _save(fig, path)


def pose_vs_time(data: RunData, path: Path) -> Path | None:
    if not any(data.has(f"{p}_x") for p, _, _ in _POSE):
        return None
    fig, ax = _new(3, 1, h=2.2, sharex=True)
    t = _time(data)
    for i, axis in enumerate("xyz"):
        a = ax[i, 0]
        for prefix, label, ls in _POSE:
            if data.has(f"{prefix}_{axis}"):
                a.plot(t, data.col(f"{prefix}_{axis}"), ls=ls, lw=0.9, label=label)
        a.set_ylabel(f"{axis}, m")
    ax[0, 0].legend(fontsize="small", loc="upper right")
    ax[0, 0].set_title("pose in frame {A}")
    ax[2, 0].set_xlabel("t, s")
    return _save(fig, path)


def plan_view(data: RunData, path: Path) -> Path | None:
    if not any(data.has(f"{p}_x") for p, _, _ in _POSE):
        return None
    fig, ax = _new(w=5.5, h=5.0)
    a = ax[0, 0]
    for prefix, label, ls in _POSE:
        if data.has(f"{prefix}_x"):
            a.plot(data.col(f"{prefix}_x"), data.col(f"{prefix}_y"), ls=ls, lw=0.9, label=label)
    a.set_aspect("equal", adjustable="datalim")
    a.set_xlabel("x, m")
    a.set_ylabel("y, m")
    a.set_title("plan view (x-y)")
    a.legend(fontsize="small")
    return _save(fig, path)


def pose_error_mm(data: RunData, a: str, b: str) -> np.ndarray:
    """|pose_a - pose_b| per cycle, mm (NaN where either is unknown)."""
    d = np.stack([data.col(f"{a}_{x}") - data.col(f"{b}_{x}") for x in "xyz"])
    return np.sqrt((d ** 2).sum(axis=0)) * 1e3


def errors(data: RunData, path: Path) -> Path | None:
    pairs = [("true", "desired", "tracking (true - desired)"), ("est", "true", "estimation (estimated - true)"),
             ("est", "desired", "estimated - desired")]
    t = _time(data)
    lines = [(pose_error_mm(data, a, b), label) for a, b, label in pairs]
    lines = [(e, label) for e, label in lines if np.isfinite(e).any()]
    if not lines:
        return None
    fig, ax = _new()
    a = ax[0, 0]
    for e, label in lines[:2]:
        a.plot(t, e, lw=0.8, label=label)
    a.set_xlabel("t, s")
    a.set_ylabel("error, mm")
    a.set_title("tracking and estimation errors")
    a.legend(fontsize="small")
    return _save(fig, path)


def verdict_figure(data: RunData, path: Path) -> Path | None:
    """The verdict's two questions side by side: the tracking (and estimate) error against the pose
    bounds the verdict judges them by, and the cycle's compute time against the period and budget."""
    from . import verdict

    t = _time(data)
    track = pose_error_mm(data, "true", "desired")
    est = pose_error_mm(data, "est", "true")
    cyc = data.col("t_cycle_us")
    has_err = bool(np.isfinite(track).any() or np.isfinite(est).any())
    has_cyc = bool(np.isfinite(cyc).any())
    if not (has_err or has_cyc):
        return None
    fig, ax = _new(1, 2, w=12.0, h=3.0)
    a, b = ax[0, 0], ax[0, 1]
    if has_err:
        bounds = verdict.pose_bounds(data)
        a.plot(t, track, lw=0.8, label="tracking (true - desired)")
        if np.isfinite(est).any():
            a.plot(t, est, lw=0.8, label="estimate (estimated - true)", alpha=0.8)
        top = float(np.nanmax(np.concatenate([track[np.isfinite(track)], est[np.isfinite(est)]])))
        off = []
        for v, style, name in ((bounds.pass_mm, "--", "pass"), (bounds.fail_mm, "-", "fail")):
            if not math.isfinite(v):
                continue
            # a bound far above the errors would flatten them: named in the title instead
            if top > 0.3 * v:
                a.axhline(v, color="tab:red" if name == "fail" else "tab:green", lw=0.9, ls=style,
                          label=f"{name} bound {v:g} mm")
            else:
                off.append(f"{name} {v:g} mm")
        a.set_ylim(bottom=0)
        a.legend(fontsize="small", loc="best")
    else:
        a.text(0.5, 0.5, "no plant truth: tracking unknown", ha="center", va="center", transform=a.transAxes)
    a.set_xlabel("t, s")
    a.set_ylabel("error, mm")
    a.set_title("tracking and estimate error" + (f" (bounds off the scale: {', '.join(off)})"
                                                  if has_err and off else ""))
    if has_cyc:
        b.plot(t, cyc, lw=0.6, label="cycle compute")
        period = budget.period_us(data)
        if math.isfinite(period):
            b.axhline(period, color="k", lw=0.9, ls="--", label=f"period {period:g} us")
        cap = budget.stage_budgets(data).get("cycle", math.nan)
        if math.isfinite(cap) and cap != period:
            b.axhline(cap, color="tab:red", lw=0.9, label=f"cycle budget {cap:g} us")
        b.set_yscale("log")
        b.legend(fontsize="small", loc="lower right")
    b.set_xlabel("t, s")
    b.set_ylabel("compute, us")
    b.set_title("cycle compute time against the period")
    # the first fault, where the run was stopped (events.jsonl t_s: the loop's time, as cycles.csv's)
    t_fault = next((e.get("t_s") for e in data.events if e.get("kind") == "fault"
                    and isinstance(e.get("t_s"), (int, float))), None)
    if t_fault is not None:
        for axis in (a, b):
            axis.axvline(float(t_fault), color="tab:red", lw=1.2, ls=":", label="fault")
        b.legend(fontsize="small", loc="lower right")
        if has_err:
            a.legend(fontsize="small", loc="best")
    return _save(fig, path)


def tension_bounds(data: RunData) -> tuple[float, float]:
    robot = data.run.get("robot")
    lo, hi = math.nan, math.nan
    if isinstance(robot, dict) and isinstance(robot.get("tension"), dict):
        t = robot["tension"]
        lo = float(t["min_N"]) if isinstance(t.get("min_N"), (int, float)) else math.nan
        hi = float(t["max_N"]) if isinstance(t.get("max_N"), (int, float)) else math.inf
    return lo, hi


def _per_cable(data: RunData, path: Path, cmd: str, meas: str, ylabel: str, title: str,
               bounds: tuple[float, float] | None = None, true: str | None = None) -> Path | None:
    n = data.n_cables
    if not any(data.has(f"{cmd}{i}") or data.has(f"{meas}{i}") for i in range(1, n + 1)):
        return None
    fig, ax = _new()
    a = ax[0, 0]
    t = _time(data)
    colors = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:gray", "tab:olive")
    for i in range(1, n + 1):
        c = colors[(i - 1) % len(colors)]
        if data.has(f"{cmd}{i}"):
            a.plot(t, data.col(f"{cmd}{i}"), color=c, lw=0.9, label=f"{i} command")
        if data.has(f"{meas}{i}"):
            a.plot(t, data.col(f"{meas}{i}"), color=c, lw=0.6, ls=":", label=f"{i} measured")
        if true is not None and data.has(f"{true}{i}"):
            a.plot(t, data.col(f"{true}{i}"), color=c, lw=0.7, ls="-.", label=f"{i} true")
    if bounds is not None:
        lo, hi = bounds
        if math.isfinite(lo):
            a.axhline(lo, color="k", ls="--", lw=0.8, label="Tmin")
        if math.isfinite(hi):
            a.axhline(hi, color="k", ls="-.", lw=0.8, label="Tmax")
    a.set_xlabel("t, s")
    a.set_ylabel(ylabel)
    a.set_title(title)
    a.legend(fontsize="x-small", ncol=4, loc="best")
    return _save(fig, path)


def tensions(data: RunData, path: Path) -> Path | None:
    has_true = any(data.has(f"tension_true_{i}") for i in range(1, data.n_cables + 1))
    return _per_cable(data, path, "tension_cmd_", "tension_meas_", "tension, N",
                      "cable tensions (allocated, load cell" + (", true at the tower" if has_true else "")
                      + ") and their bounds", tension_bounds(data), true="tension_true_" if has_true else None)


def mass(data: RunData, path: Path) -> Path | None:
    """The end-effector's mass against time: the model's, the plant's truth, the estimate (when recorded)."""
    if not (data.has("mass_true_kg") or data.has("mass_est_kg")):
        return None
    fig, ax = _new(h=2.6)
    a = ax[0, 0]
    t = _time(data)
    robot = data.run.get("robot")
    model = robot.get("effector", {}).get("mass_kg") if isinstance(robot, dict) else None
    if isinstance(model, (int, float)):
        a.axhline(float(model), color="k", ls="--", lw=0.8, label="model")
    if data.has("mass_true_kg"):
        a.plot(t, data.col("mass_true_kg"), lw=1.2, ls=":", label="true (plant)")
    if data.has("mass_est_kg"):
        a.plot(t, data.col("mass_est_kg"), lw=0.9, ls="--", label="estimated")
    a.set_xlabel("t, s")
    a.set_ylabel("mass, kg")
    a.set_title("end-effector mass (effector + payload)")
    a.legend(fontsize="small")
    return _save(fig, path)


def payload(data: RunData, path: Path) -> Path | None:
    """The payload estimator against the plant: mass estimate minus truth (kg) and tracking error (mm)
    against time, the mass events of the scenario marked. Only for runs that recorded both masses."""
    if not (data.has("mass_true_kg") and data.has("mass_est_kg")):
        return None
    est, true = data.col("mass_est_kg"), data.col("mass_true_kg")
    if not (np.isfinite(est).any() and np.isfinite(true).any()):
        return None
    fig, ax = _new(rows=2, h=2.4, sharex=True)
    t = _time(data)
    a, b = ax[0, 0], ax[1, 0]
    a.plot(t, est - true, lw=0.9, label="estimate - truth")
    a.axhline(0.0, color="k", lw=0.6)
    for lim in (-2.0, 2.0):
        a.axhline(lim, color="tab:gray", ls=":", lw=0.8)
    a.set_ylabel("mass error, kg")
    ax2 = a.twinx()
    ax2.plot(t, true, color="tab:green", lw=0.8, ls="--", label="true mass")
    ax2.set_ylabel("true mass, kg", color="tab:green")
    a.set_title("payload estimator: mass estimate against the plant's truth; tracking error")
    a.legend(fontsize="small", loc="upper left")
    if data.has("tracking_error_mm"):
        b.plot(t, data.col("tracking_error_mm"), lw=0.8, color="tab:red")
        b.axhline(1.0, color="tab:gray", ls=":", lw=0.8)
        b.set_yscale("log")
    b.set_ylabel("tracking error, mm")
    b.set_xlabel("t, s")
    # mass changes of the plant (the scenario's payload events): where the truth steps or ramps
    dm = np.abs(np.diff(np.nan_to_num(true)))
    for k in np.nonzero(dm > 1e-9)[0][:1]:
        for x in (a, b):
            x.axvline(t[k], color="tab:green", lw=0.6, ls="--")
    return _save(fig, path)


def lengths(data: RunData, path: Path) -> Path | None:
    return _per_cable(data, path, "length_cmd_", "length_meas_", "unstretched length, m",
                      "cable lengths (commanded, encoder)")


EVENT_STYLE = {"state": ("o", "tab:blue"), "emcy": ("X", "tab:red"), "fault": ("X", "darkred"),
               "heartbeat": ("s", "tab:orange"), "overrun": ("v", "tab:purple"), "fallback": ("^", "tab:olive"),
               "quick_stop": ("D", "tab:red"), "config": (".", "tab:gray"), "start": ("|", "k"), "stop": ("|", "k")}


def events_timeline(data: RunData, path: Path) -> Path | None:
    n = data.n_cables
    has_states = any(data.has(f"state_{i}") for i in range(1, n + 1))
    if not data.events and not has_states:
        return None
    fig, ax = _new(h=0.5 * (n + 2) + 1.2)
    a = ax[0, 0]
    t = _time(data)
    # rows: 0 = controller (no node), 1..n = drives; each drive's state code drawn as a thin step line
    for i in range(1, n + 1):
        if data.has(f"state_{i}"):
            s = data.col(f"state_{i}")
            a.plot(t, i + 0.08 * (s - np.nanmedian(s)), drawstyle="steps-post", lw=0.6, color="0.6")
    seen: set[str] = set()
    for ev in data.events:
        ts = ev.get("t_s")
        if not isinstance(ts, (int, float)):
            continue
        node = ev.get("node")
        row = node if isinstance(node, int) and 0 < node <= 127 else 0
        if isinstance(node, int) and node > n:
            nodes = canbus.node_ids(data)
            row = nodes.index(node) + 1 if node in nodes else 0
        kind = str(ev.get("kind"))
        marker, color = EVENT_STYLE.get(kind, ("*", "k"))
        a.plot([ts], [row], marker=marker, color=color, ls="none", ms=6, label=kind if kind not in seen else None)
        seen.add(kind)
        detail = ev.get("detail")
        if kind == "fault" and isinstance(detail, dict) and detail.get("kind"):
            # the fault's kind (cli.md: cable-break, encoder, capacity, ...) beside its marker
            a.annotate(str(detail["kind"]), (ts, row), xytext=(4, 4), textcoords="offset points",
                       fontsize="x-small", color=color)
    a.set_yticks(range(n + 1), ["controller"] + [f"drive {i}" for i in range(1, n + 1)])
    a.set_ylim(-0.7, n + 0.7)
    a.set_xlabel("t, s (cyclic phase starts at 0)")
    a.set_title("events (grey lines: drive state codes)")
    if seen:
        a.legend(fontsize="x-small", ncol=6, loc="upper center", bbox_to_anchor=(0.5, -0.25))
    return _save(fig, path)


#: Figures drawn only when the run recorded what they show (the plant's truth of the embedded rig, added
#: after the first recorded runs): a run folder without it has none of them.
TRUTH_FIGURES = frozenset({"fig_mass.png", "fig_payload.png"})

#: (file name, caption, drawing function) of every figure, in report order.
FIGURES: tuple[tuple[str, str, Callable[..., Path | None]], ...] = (
    ("fig_verdict.png", "The verdict: tracking and estimate error against the pose bounds; cycle compute "
                        "against the period", verdict_figure),
    ("fig_lateness.png", "Cycle-start lateness histogram", lateness_histogram),
    ("fig_stages.png", "Stage and cycle compute times against their budgets", stage_times),
    ("fig_iterations.png", "Solver iterations against their caps; QP fallbacks", iterations),
    ("fig_busload.png", "CAN bus load per period", bus_load),
    ("fig_pose.png", "Desired, estimated and true pose against time", pose_vs_time),
    ("fig_plan.png", "Plan view", plan_view),
    ("fig_robot.png", "The robot at chosen moments: towers, sagging cables, platform (truth and estimate)",
     lambda data, path: robot_figure(data, path)),
    ("fig_errors.png", "Tracking and estimation errors", errors),
    ("fig_tensions.png", "Cable tensions and their bounds", tensions),
    ("fig_mass.png", "End-effector mass: model, plant's truth, estimate", mass),
    ("fig_payload.png", "Payload estimator: mass estimate - truth, tracking error", payload),
    ("fig_lengths.png", "Cable lengths", lengths),
    ("fig_events.png", "Drive events timeline", events_timeline),
)


def draw_all(data: RunData, out_dir: Path, machine: CyclictestResult | None = None) -> tuple[dict[str, Path], list[str]]:
    """Draw every figure into ``out_dir``; returns (name -> path of those drawn, problems)."""
    paths: dict[str, Path] = {}
    problems: list[str] = []
    for name, _caption, fn in FIGURES:
        target = out_dir / name
        try:
            got = fn(data, target, machine) if fn is lateness_histogram else fn(data, target)
        except Exception as exc:  # a figure that cannot be drawn must not cost the report
            problems.append(f"figure {name} could not be drawn ({type(exc).__name__}: {exc})")
            continue
        if got is not None:
            paths[name] = got
        elif target.exists():
            target.unlink()  # a stale figure of an earlier report of this folder
    return paths, problems
