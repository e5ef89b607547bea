"""The timing budget of a run: stage and cycle compute times, cycle-start lateness, overruns.

Inputs are the columns of ``cycles.csv`` (microseconds) and the budgets and period of ``run.json``.
Percentiles are numpy's default (linear interpolation between order statistics) over the finite
values of a column; a stage the loop did not time (empty cells) has no statistics.

The budget is that of the cycles that control the drives: the cycles of phase ``done`` (every drive
stopped: the last cycle of a run, a service's ``faulted`` wait, the embedded rig's recording after a
fault stop until the platform is at rest, controller/loop/post_fault.py) command nothing, and the
estimator there may work on a robot its model no longer describes (a broken cable), so they are
counted apart (:func:`stopped_cycles`), not in the stage, lateness and overrun figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.loop.records import STAGES

from .load import RunData

#: The ``phase`` column's code of a cycle with every drive stopped (controller/loop/runner.py PHASE_CODES).
DONE_PHASE = 4

#: Rows of the budget table: the stages, then the whole cycle.
BUDGET_ROWS = STAGES + ("cycle",)
STAT_NAMES = ("min", "p50", "p99", "p99.9", "max")


@dataclass
class Stats:
    """Order statistics of one series (us), over its finite values."""

    n: int
    min: float
    p50: float
    p99: float
    p999: float
    max: float
    mean: float

    def get(self, name: str) -> float:
        return {"min": self.min, "p50": self.p50, "p99": self.p99, "p99.9": self.p999, "max": self.max,
                "mean": self.mean}[name]

    def to_dict(self) -> dict[str, Any]:
        return {"n": self.n, "min": self.min, "p50": self.p50, "p99": self.p99, "p99_9": self.p999,
                "max": self.max, "mean": self.mean}


def stats(values: np.ndarray) -> Stats | None:
    """Min / p50 / p99 / p99.9 / max / mean of the finite values, None when there are none."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    p50, p99, p999 = np.percentile(v, [50.0, 99.0, 99.9])
    return Stats(int(v.size), float(v.min()), float(p50), float(p99), float(p999), float(v.max()), float(v.mean()))


def controlled(data: RunData) -> np.ndarray:
    """Mask of the cycles that control the drives: every phase but ``done`` (all True without a phase
    column, e.g. an older run folder)."""
    phase = data.col("phase")
    return ~(phase == DONE_PHASE)


def stopped_cycles(data: RunData) -> Stats | None:
    """Cycle compute time (us) of the cycles with every drive stopped (phase ``done``), None if none."""
    return stats(data.col("t_cycle_us")[~controlled(data)])


@dataclass
class BudgetRow:
    name: str               # stage name or "cycle"
    stats: Stats | None
    budget_us: float        # NaN when run.json names no budget for it
    over_budget: int        # cycles whose time exceeded the budget
    share_of_period_p99: float  # p99 / period


def stage_budgets(data: RunData) -> dict[str, float]:
    """Budgets (us) per stage and for the cycle from run.json's ``budgets_us``.

    Accepts ``{"read": 50, ...}`` or ``{"t_read_us": 50, ...}``; the whole cycle under ``cycle``,
    ``t_cycle_us`` or ``total``, else the period.
    """
    raw = data.run.get("budgets_us")
    out: dict[str, float] = {}
    if isinstance(raw, dict):
        for key, val in raw.items():
            if isinstance(val, bool) or not isinstance(val, (int, float)):
                continue
            name = str(key)
            if name.startswith("t_") and name.endswith("_us"):
                name = name[2:-3]
            elif name.endswith("_us"):
                name = name[:-3]
            if name in ("total", "compute"):
                name = "cycle"
            out[name] = float(val)
    period = period_us(data)
    if "cycle" not in out and math.isfinite(period):
        out["cycle"] = period
    return out


def period_us(data: RunData) -> float:
    """The control period, us: run.json's ``period_us``, else 1e6 / ``rate_hz``, else the grid of t_s."""
    p = data.number("period_us")
    if math.isfinite(p) and p > 0:
        return p
    r = data.number("rate_hz")
    if math.isfinite(r) and r > 0:
        return 1e6 / r
    t, k = data.col("t_s"), data.col("period_index")
    ok = np.isfinite(t) & np.isfinite(k)
    if ok.sum() >= 2 and np.ptp(k[ok]) > 0:
        return float(np.polyfit(k[ok], t[ok], 1)[0] * 1e6)
    return math.nan


def budget_table(data: RunData) -> list[BudgetRow]:
    """One row per stage (``t_<stage>_us``) and one for the cycle (``t_cycle_us``)."""
    budgets = stage_budgets(data)
    period = period_us(data)
    rows: list[BudgetRow] = []
    mask = controlled(data)
    for name in BUDGET_ROWS:
        col = data.col(f"t_{name}_us")[mask]
        st = stats(col)
        budget = budgets.get(name, math.nan)
        over = int(np.sum(col[np.isfinite(col)] > budget)) if math.isfinite(budget) else 0
        share = st.p99 / period if st is not None and math.isfinite(period) and period > 0 else math.nan
        rows.append(BudgetRow(name, st, budget, over, share))
    return rows


@dataclass
class Lateness:
    """Cycle-start lateness (wake-up minus absolute deadline, us) in cyclictest's terms."""

    stats: Stats | None
    act_us: float           # the last cycle's lateness (cyclictest's "Act")
    cycles: int
    histogram: np.ndarray   # histogram[k]: cycles with lateness in [k, k+1) us (negatives in bucket 0)
    overflows: int          # cycles beyond the histogram's range
    negative: int           # cycles that woke before their deadline (should be 0)

    def summary_line(self, pid: int | str, priority: int | str, interval_us: float) -> str:
        """cyclictest's summary line ``T: 0 ( pid) P:prio I:interval C: cycles Min: Act: Avg: Max:``."""
        if self.stats is None:
            return "T: 0 (no lateness recorded)"
        return (f"T: 0 ({pid:>5}) P:{priority:>2} I:{interval_us:.0f} C:{self.cycles:>7d} "
                f"Min:{self.stats.min:>7.0f} Act:{self.act_us:>5.0f} Avg:{self.stats.mean:>5.0f} "
                f"Max:{self.stats.max:>8.0f}")

    def histogram_text(self) -> str:
        """The histogram in cyclictest's ``-h`` layout (non-empty buckets only) with its footer."""
        lines = [f"{k:06d} {int(c):06d}" for k, c in enumerate(self.histogram) if c]
        st = self.stats
        if st is not None:
            lines += [f"# Total: {self.cycles:09d}", f"# Min Latencies: {st.min:05.0f}",
                      f"# Avg Latencies: {st.mean:05.0f}", f"# Max Latencies: {st.max:05.0f}"]
        lines.append(f"# Histogram Overflows: {self.overflows:05d}")
        return "\n".join(lines)


def lateness(data: RunData, buckets: int | None = None) -> Lateness:
    """Lateness statistics and a 1 us histogram over ``buckets`` buckets (default: up to the period)."""
    col = data.col("lateness_us")[controlled(data)]
    v = col[np.isfinite(col)]
    st = stats(v)
    if buckets is None:
        period = period_us(data)
        buckets = int(math.ceil(period)) if math.isfinite(period) else 1000
        buckets = max(1, min(buckets, 100_000))
    idx = np.floor(np.clip(v, 0.0, None)).astype(np.int64)
    inside = idx < buckets
    hist = np.bincount(idx[inside], minlength=buckets)[:buckets]
    return Lateness(st, float(v[-1]) if v.size else math.nan, int(v.size), hist, int((~inside).sum()),
                    int((v < 0).sum()))


@dataclass
class Overruns:
    """Cycles that did not fit: compute time beyond the period, periods skipped, overrun events."""

    over_period: int        # cycles whose t_cycle_us exceeded the period
    cycles_with_skip: int   # cycles preceded by at least one skipped period
    skipped_periods: int    # periods skipped in all
    overrun_events: int     # "overrun" events in events.jsonl
    late_beyond_period: int  # cycles that started more than one period late


def overruns(data: RunData) -> Overruns:
    period = period_us(data)
    mask = controlled(data)
    t = data.col("t_cycle_us")[mask]
    skipped = data.col("skipped")[mask]
    late = data.col("lateness_us")[mask]
    ok = np.isfinite(skipped)
    over = int(np.sum(t[np.isfinite(t)] > period)) if math.isfinite(period) else 0
    late_n = int(np.sum(late[np.isfinite(late)] > period)) if math.isfinite(period) else 0
    n_events = sum(1 for e in data.events if e.get("kind") == "overrun")
    return Overruns(over, int(np.sum(skipped[ok] > 0)), int(np.sum(skipped[ok])), n_events, late_n)


def loop_identity(data: RunData) -> tuple[Any, Any]:
    """(pid, priority) of the loop thread as run.json's ``realtime`` records them ("-" when unknown)."""
    rt = data.run.get("realtime")
    rt = rt if isinstance(rt, dict) else {}
    pid = rt.get("tid", rt.get("pid", "-"))
    prio = rt.get("priority", rt.get("sched_priority", "-"))
    return pid, prio


def summary_dict(data: RunData) -> dict[str, Any]:
    """The budget figures as one JSON-ready dict (for ``cablebot report --json``)."""
    rows = budget_table(data)
    late = lateness(data)
    ov = overruns(data)
    stopped = stopped_cycles(data)
    return {
        "period_us": period_us(data),
        "cycles": data.n_cycles,
        # the cycles with every drive stopped, not in the figures below (see the module docstring)
        "cycles_stopped": int(np.sum(~controlled(data))),
        "stopped_cycle_us": stopped.to_dict() if stopped else None,
        "stages": {r.name: (r.stats.to_dict() if r.stats else {"n": 0}) | {"budget_us": r.budget_us,
                                                                          "over_budget": r.over_budget}
                   for r in rows},
        "lateness_us": late.stats.to_dict() if late.stats else None,
        "overruns": {"over_period": ov.over_period, "cycles_with_skip": ov.cycles_with_skip,
                     "skipped_periods": ov.skipped_periods, "overrun_events": ov.overrun_events},
    }

