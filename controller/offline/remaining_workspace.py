"""`cablebot study remaining-workspace`: where the remaining cables can hold the platform after a break.

For each cable broken in turn, a map of the pond (an x, y grid over |x| <= PL/2, |y| <= PW/2, frame {A})
at each height of the harvesting sweep (``SWEEP_POSES_M``: its waypoints' z values, 1, 1.5 and 2 m; grid
1 m, 5 m with ``--quick``),
coloured by what :class:`~controller.mechanics.remaining.RemainingWorkspace` answers there: holdable, or
why not (outside the remaining towers' triangle, a tension below or above the band, a cable hanging into
the pond). Over it, the sweep's path at that height, sampled every 0.5 m (2 m with ``--quick``), green where it is
inside the remaining workspace and red where not; the summary gives the share of the sweep's length inside
it for each broken cable (and with none broken: the 4-cable robot's own static workspace with the same
margin).

This is the *static* workspace: where the platform can be held at rest. It is not issue 25's break-safe
map (where a break can be caught by a motion within the drives' limits), of which it is the first half;
the figure says so.

CSV rows: ``kind`` "grid" (one per grid point and broken cable) or "sweep" (one per sample of the sweep
and broken cable, ``s_m`` its arc length along the path); ``broken_cable`` (0: none), ``x_m``, ``y_m``,
``z_m``, ``holdable``, ``status``, ``min_tension_N`` (the slackest remaining cable's largest tension, N),
``max_tension_N``, ``band_distance_N``, ``iterations``, ``equilibrium_residual_N``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from controller.loop.trajectories_data import SWEEP_POSES_M
from controller.mechanics.model import RobotModel
from controller.mechanics.remaining import (DEFAULT_MARGIN, HOLDABLE, IN_POND, NO_ALLOCATION, NOT_CONVERGED,
                                            OUTSIDE, OVERLOAD, SLACK, TOO_FEW, RemainingWorkspace)

SWEEP_STEP_M = {False: 0.5, True: 2.0}  # m between samples of the sweep's path, full and --quick
GRID_STEP_M = {False: 1.0, True: 5.0}  # m, full and --quick
# Map colours by status (why a pose is not holdable).
STATUS_COLOURS = {HOLDABLE: "#2ca02c", SLACK: "#ffbb78", OVERLOAD: "#d62728", IN_POND: "#9ecae1",
                  OUTSIDE: "#f0f0f0", NO_ALLOCATION: "#c5b0d5", NOT_CONVERGED: "#7f7f7f", TOO_FEW: "#ffffff"}


def sweep_samples(step: float = SWEEP_STEP_M[False],
                  poses=SWEEP_POSES_M) -> list[tuple[float, tuple[float, float, float]]]:
    """The sweep's path (straight legs between its waypoints) sampled every ``step`` m of arc length:
    (s, pose) pairs, both ends of every leg included once."""
    out: list[tuple[float, tuple[float, float, float]]] = []
    s0 = 0.0
    for a, b in zip(poses[:-1], poses[1:]):
        a_, b_ = np.array(a, float), np.array(b, float)
        length = float(np.linalg.norm(b_ - a_))
        n = max(1, int(math.ceil(length / step)))
        for k in range(0 if not out else 1, n + 1):
            t = k / n
            out.append((s0 + t * length, tuple(float(v) for v in a_ + t * (b_ - a_))))
        s0 += length
    return out


def _row(kind: str, j: int | None, pose, r) -> dict[str, Any]:
    T = r.tensions_N[np.isfinite(r.tensions_N)]
    return {"kind": kind, "broken_cable": 0 if j is None else j, "x_m": float(pose[0]), "y_m": float(pose[1]),
            "z_m": float(pose[2]), "holdable": bool(r.holdable), "status": r.status,
            "min_tension_N": float(T.min()) if T.size else math.nan,
            "max_tension_N": float(T.max()) if T.size else math.nan,
            "band_distance_N": float(r.band_distance_N), "iterations": int(r.iterations),
            "equilibrium_residual_N": float(r.equilibrium_residual_N)}


def study_remaining_workspace(ctx) -> Any:
    """The study (see the module docstring) for ``ctx.robot``; ``ctx.quick``: a 5 m grid instead of 1 m."""
    from controller.offline.studies import StudyResult

    model = RobotModel.from_description(ctx.robot)
    n = model.n
    step = GRID_STEP_M[bool(ctx.quick)]
    (x0, x1), (y0, y1) = ((-40.45, 40.45), (-25.0, 25.0)) if model.workspace is None else model.workspace[:2]
    # both edges of the pond on the grid (a spacing of at most ``step``), symmetric about its centre
    xs = np.linspace(x0, x1, int(math.ceil((x1 - x0) / step - 1e-9)) + 1)
    ys = np.linspace(y0, y1, int(math.ceil((y1 - y0) / step - 1e-9)) + 1)
    heights = sorted({float(p[2]) for p in SWEEP_POSES_M})
    sweep = sweep_samples(SWEEP_STEP_M[bool(ctx.quick)])
    rows: list[dict[str, Any]] = []
    share: dict[str, Any] = {}
    grids: dict[tuple[int, float], np.ndarray] = {}
    cases: list[int | None] = [None, *range(1, n + 1)]
    for j in cases:
        ws = RemainingWorkspace(model, j, margin=DEFAULT_MARGIN)
        if j is not None:
            for z in heights:
                g = np.empty((len(ys), len(xs)), dtype=object)
                for iy, y in enumerate(ys):
                    for ix, x in enumerate(xs):
                        r = ws.hold((x, y, z))
                        g[iy, ix] = r.status
                        rows.append(_row("grid", j, (x, y, z), r))
                        if ctx.on_pose is not None:
                            ctx.on_pose()
                grids[(j, z)] = g
        inside = length_in = 0.0
        prev = None
        for s, p in sweep:
            r = ws.hold(p)
            row = _row("sweep", j, p, r)
            row["s_m"] = s
            rows.append(row)
            if prev is not None:
                # each sample stands for the half legs on either side of it (trapezoid in s)
                ds = s - prev[0]
                inside += 0.5 * ds * (prev[1] + r.holdable)
                length_in += ds
            prev = (s, r.holdable)
        share["none" if j is None else f"cable_{j}"] = inside / length_in if length_in > 0 else math.nan
    summary = {"sweep_share_holdable": share, "sweep_length_m": sweep[-1][0],
               "grid_spacing_m": [float(xs[1] - xs[0]), float(ys[1] - ys[0])],
               "heights_m": heights, "margin": DEFAULT_MARGIN, "band_N": list(RemainingWorkspace(model, None).band)}
    fig = _plot(model, xs, ys, heights, grids, rows, share, step)
    return StudyResult("remaining-workspace", rows, summary=summary, figure=fig)


def _plot(model: RobotModel, xs, ys, heights, grids, rows, share, step):
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle

    from controller.offline.studies import _figure

    n = model.n
    names = list(STATUS_COLOURS)
    cmap = ListedColormap([STATUS_COLOURS[k] for k in names])
    # (one more row of axes, turned off, holds the legend: _save's tight_layout leaves it its place)
    fig, ax = _figure(n + 1, len(heights), "Static workspace on the remaining cables after one breaks (where the "
                      "platform can be held at rest; NOT the break-safe map)", size=(4.2 * len(heights), 2.9 * n + 1.6))
    A = model.anchors
    for ri, j in enumerate(range(1, n + 1)):
        for ci, z in enumerate(heights):
            a = ax[ri][ci]
            codes = np.vectorize(names.index)(grids[(j, z)])
            a.pcolormesh(xs, ys, codes, cmap=cmap, vmin=-0.5, vmax=len(names) - 0.5, shading="nearest")
            a.add_patch(Rectangle((xs[0], ys[0]), xs[-1] - xs[0], ys[-1] - ys[0], fill=False, lw=0.8, ec="k"))
            keep = [i for i in range(n) if i != j - 1]
            a.plot(A[keep, 0], A[keep, 1], "k^", ms=6)
            a.plot(A[j - 1, 0], A[j - 1, 1], "rx", ms=9, mew=2)
            # the sweep's samples at this height (its lanes; the joins pass between heights)
            sw = [r for r in rows if r["kind"] == "sweep" and r["broken_cable"] == j and abs(r["z_m"] - z) < 0.25]
            for ok, col in ((True, "#006400"), (False, "#b00000")):
                sel = [r for r in sw if r["holdable"] == ok]
                a.plot([r["x_m"] for r in sel], [r["y_m"] for r in sel], ".", color=col, ms=2.5)
            a.set(title=f"cable {j} broken, z = {z:g} m (whole sweep inside: {100 * share[f'cable_{j}']:.0f} %)",
                  xlabel="x (m)", ylabel="y (m)", aspect="equal", xlim=(-48, 48), ylim=(-33, 33))
            a.title.set_fontsize(8)
    present = {s for g in grids.values() for s in g.flat}
    handles = [Patch(color=STATUS_COLOURS[k], label=k) for k in names if k in present]
    handles += [Line2D([], [], ls="", marker="^", color="k", label="remaining tower"),
                Line2D([], [], ls="", marker="x", color="r", label="broken cable's tower"),
                Line2D([], [], ls="", marker=".", color="#006400", label="sweep: holdable"),
                Line2D([], [], ls="", marker=".", color="#b00000", label="sweep: not holdable")]
    lo, hi = RemainingWorkspace(model, None).band
    for a in ax[n]:
        a.axis("off")
    ax[n][len(heights) // 2].legend(handles=handles, loc="center", ncol=3, fontsize=7, title_fontsize=7,
                                    title=f"holdable: tensions in [{lo:.0f}, {hi:.0f}] N ({100 * DEFAULT_MARGIN:.0f} % "
                                          f"margin), no cable below z = 0; grid {step:g} m")
    return fig
