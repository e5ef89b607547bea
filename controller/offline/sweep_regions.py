"""The tracking of a run, region by region of the pond: the tables and the figure of ``cablebot study
sweep-oracles`` (controller/commands/sweep_oracles.py).

Regions: a 3 x 3 grid over the workspace box's x and y (thirds of ``workspace.x_m`` and ``y_m``),
named by compass: NW N NE / W C E / SW S SE (+y is north, +x east). On the thesis robot's pond
(|x| <= 40.45, |y| <= 25 m) the corners are the four far corners, where the cables are longest and
sag most, and a kilogram moves a tower tension least; the middle row holds the sweep's lane y = 0
and the centre the thesis path; the north row is the +y half's two lanes (y = 11, 22), where the
mass estimate drifted. A cycle belongs to the region of its *planned* pose at its SYNC
(``desired_x``, ``desired_y``): the same cycles fall in the same region whatever the oracle, so the
rows of two runs compare the same stretches of the path.

Figures per region, over the cycles of the RUNNING phase (cycles.csv ``phase`` 1): the tracking error
(|true - planned| at the SYNC, mm) rms and max, the mean height error (true - planned z, mm: how
much of the error is the platform riding low or high), the estimator's pose error (|true - estimate|,
mm) rms, the mass the estimator shows less the plant's (kg) mean and largest magnitude, the cycles and
the share of the path's time, and two shares of the cycles that say how much the estimator's
load-cell gate shaped them: ``damping_on`` (the dampers fed back, cycles.csv ``damping_active``: the
per-cable damper runs only while the estimator trusts the load cells) and ``tensions_used`` (the
estimate's pose measured with the tensions, not from the lengths alone).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

# cycles.csv ``estimate_source`` of a cycle whose pose was measured with the load cells' tensions
from controller.loop.estimator import SOURCE_TENSIONS

#: Region names, north row first, west to east (the table's order); "all" is the whole run.
REGIONS: tuple[str, ...] = ("NW", "N", "NE", "W", "C", "E", "SW", "S", "SE")

COLUMNS = ("t_s", "phase", "desired_x", "desired_y", "desired_z", "true_z", "tracking_error_mm", "pose_error_mm",
           "mass_est_kg", "mass_true_kg", "damping_active", "estimate_source")


def load_cycles(run_dir: str | Path, columns: Sequence[str] = COLUMNS) -> dict[str, np.ndarray]:
    """The columns of a run folder's cycles.csv (floats; an empty cell is NaN)."""
    with open(Path(run_dir) / "cycles.csv", newline="") as f:
        rd = csv.reader(f)
        head = next(rd)
        idx = [head.index(c) for c in columns]
        out: list[list[float]] = [[] for _ in columns]
        for row in rd:
            for j, i in enumerate(idx):
                cell = row[i] if i < len(row) else ""
                out[j].append(float(cell) if cell not in ("", "nan") else math.nan)
    return {c: np.asarray(v, dtype=float) for c, v in zip(columns, out)}


def region_index(x: np.ndarray, y: np.ndarray, x_box: Sequence[float], y_box: Sequence[float]) -> np.ndarray:
    """Index into :data:`REGIONS` of each (x, y) (m, {A}): the 3 x 3 grid over the box's thirds."""
    x0, x1 = float(x_box[0]), float(x_box[1])
    y0, y1 = float(y_box[0]), float(y_box[1])
    col = np.clip(np.floor((np.asarray(x) - x0) / ((x1 - x0) / 3.0)), 0, 2).astype(int)       # 0 W .. 2 E
    row = 2 - np.clip(np.floor((np.asarray(y) - y0) / ((y1 - y0) / 3.0)), 0, 2).astype(int)   # 0 N .. 2 S
    return 3 * row + col


def _rms_max(a: np.ndarray) -> tuple[float, float]:
    a = a[np.isfinite(a)]
    if not a.size:
        return math.nan, math.nan
    return float(np.sqrt(np.mean(a * a))), float(a.max())


def region_rows(cycles: dict[str, np.ndarray], x_box: Sequence[float], y_box: Sequence[float],
                label: str) -> list[dict[str, Any]]:
    """One row per region (and "all") of a run's RUNNING cycles: ``label`` (the oracle), ``region``,
    ``cycles``, ``share`` of the running cycles, ``tracking_rms_mm``, ``tracking_max_mm``, ``z_error_mean_mm``
    (true - planned z), ``pose_error_rms_mm``, ``mass_error_mean_kg``, ``mass_error_max_kg`` (largest |estimate - truth|)."""
    run = cycles["phase"] == 1
    reg = region_index(cycles["desired_x"][run], cycles["desired_y"][run], x_box, y_box)
    tr, pe = cycles["tracking_error_mm"][run], cycles["pose_error_mm"][run]
    dm = cycles["mass_est_kg"][run] - cycles["mass_true_kg"][run]
    dz = 1000.0 * (cycles["true_z"][run] - cycles["desired_z"][run])
    damp = cycles["damping_active"][run]
    used = cycles["estimate_source"][run] == SOURCE_TENSIONS
    total = int(run.sum())
    rows = []
    for k, name in enumerate(REGIONS + ("all",)):
        sel = reg == k if name != "all" else np.ones(total, dtype=bool)
        n = int(sel.sum())
        t_rms, t_max = _rms_max(tr[sel])
        p_rms, _ = _rms_max(pe[sel])
        d = dm[sel]
        d = d[np.isfinite(d)]
        z = dz[sel]
        z = z[np.isfinite(z)]
        rows.append({"oracle": label, "region": name, "cycles": n, "share": n / total if total else math.nan,
                     "tracking_rms_mm": t_rms, "tracking_max_mm": t_max,
                     "z_error_mean_mm": float(z.mean()) if z.size else math.nan, "pose_error_rms_mm": p_rms,
                     "mass_error_mean_kg": float(d.mean()) if d.size else math.nan,
                     "mass_error_max_kg": float(np.abs(d).max()) if d.size else math.nan,
                     "damping_on": float(np.nanmean(damp[sel])) if n else math.nan,
                     "tensions_used": float(np.mean(used[sel])) if n else math.nan})
    return rows


def write_rows(path: str | Path, rows: Iterable[dict[str, Any]]) -> None:
    rows = list(rows)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def window_series(cycles: dict[str, np.ndarray], window_s: float = 10.0) -> dict[str, np.ndarray]:
    """The RUNNING cycles' tracking error rms and max, and the mean mass error, per ``window_s``
    window of the run's time (s from the first running cycle): ``t_s`` (window centres) and those."""
    run = cycles["phase"] == 1
    t = cycles["t_s"][run]
    if not t.size:
        return {"t_s": np.zeros(0), "rms_mm": np.zeros(0), "max_mm": np.zeros(0), "mass_error_kg": np.zeros(0)}
    t = t - t[0]
    tr = cycles["tracking_error_mm"][run]
    dm = cycles["mass_est_kg"][run] - cycles["mass_true_kg"][run]
    k = np.floor(t / window_s).astype(int)
    nw = int(k.max()) + 1
    out = {"t_s": (np.arange(nw) + 0.5) * window_s, "rms_mm": np.full(nw, np.nan), "max_mm": np.full(nw, np.nan),
           "mass_error_kg": np.full(nw, np.nan)}
    for j in range(nw):
        s = k == j
        out["rms_mm"][j], out["max_mm"][j] = _rms_max(tr[s])
        d = dm[s]
        d = d[np.isfinite(d)]
        if d.size:
            out["mass_error_kg"][j] = float(d.mean())
    return out


def draw(runs: dict[str, dict[str, Any]], path: str | Path, title: str) -> None:
    """The figure: per oracle, the tracking error's rms per region (bars, max as a marker), its 10 s
    rms along the run, and the mass estimate's error along the run (matplotlib, Agg).
    ``runs``: oracle -> {"rows": region_rows(...), "series": window_series(...)}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a0, a1, a2) = plt.subplots(3, 1, figsize=(10, 10))
    names = list(REGIONS) + ["all"]
    w = 0.8 / max(1, len(runs))
    for j, (oracle, r) in enumerate(runs.items()):
        by = {row["region"]: row for row in r["rows"]}
        xs = np.arange(len(names)) + (j - (len(runs) - 1) / 2.0) * w
        rms = [by[n]["tracking_rms_mm"] for n in names]
        mx = [by[n]["tracking_max_mm"] for n in names]
        bars = a0.bar(xs, rms, width=w, label=f"{oracle}: rms")
        a0.plot(xs, mx, "v", color=bars.patches[0].get_facecolor(), ms=5)
        s = r["series"]
        a1.semilogy(s["t_s"], np.maximum(s["rms_mm"], 1e-2), lw=1.0, label=oracle)
        a2.plot(s["t_s"], s["mass_error_kg"], lw=1.0, label=oracle)
    a0.set_xticks(np.arange(len(names)))
    a0.set_xticklabels(names)
    a0.set_ylabel("tracking error, mm (bar rms, v max)")
    a0.set_title(title)
    a0.legend(fontsize=8)
    a0.grid(True, axis="y", alpha=0.3)
    a1.set_ylabel("tracking error, 10 s rms, mm")
    a1.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=8)
    a2.set_ylabel("mass estimate - truth, kg (10 s mean)")
    a2.set_xlabel("time from the start of the motion, s")
    a2.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
