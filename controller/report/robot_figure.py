"""The robot drawn: the pond, the towers, the cables as they sag and the platform, at chosen moments.

The moments (:func:`moments`): the start of the motion, the cycle of the largest estimation error
(else the largest tracking error), the first fault, and the last cycle. At each, the platform where
the estimate and (on the embedded rig) the plant's truth put it, and each cable as the elastic
catenary of its recorded (encoder) length between the tower top and that platform position
(:func:`controller.loop.foxglove.draw_cable`, the curve run.mcap's scene holds; the estimate with the
controller's rope, the truth with the plant's).

Top: the plan view, to scale. Below: each cable in its own vertical plane (height against the
horizontal distance from its tower; heights stretched), and the sag itself (the cable's depth below the
straight chord, cm), which at these spans is a few per mille of the length and would not show.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from controller.loop.foxglove import Rope, SceneGeometry, draw_cable

from .load import RunData

DPI = 80
MOMENT_COLORS = ("tab:blue", "tab:red", "tab:purple", "tab:green")


def moments(data: RunData) -> list[tuple[str, int]]:
    """(label, row index) of the moments drawn, in time order, without repeats."""
    n = data.n_cycles
    est_ok = np.isfinite(data.col("est_x")) & np.isfinite(data.col("length_meas_1"))
    if data.has("true_x") and (est_ok & np.isfinite(data.col("true_x"))).any():
        # the truth comes with some cycles only (the dynamic plant's samples): moments where both are known
        est_ok &= np.isfinite(data.col("true_x"))
    if not est_ok.any():
        return []
    phase = data.col("phase")
    running = np.flatnonzero(est_ok & (phase == 1))
    first = int(running[0]) if running.size else int(np.flatnonzero(est_ok)[0])
    out = [("start", first)]
    for col, what in (("pose_error_mm", "largest estimation error"), ("tracking_error_mm", "largest tracking error")):
        e = data.col(col)
        e = np.where(est_ok & np.isfinite(e), e, -np.inf)
        if np.isfinite(e).any() and e.max() > -np.inf:
            k = int(np.argmax(e))
            out.append((f"{what.replace('estimation', 'est.')} {e[k]:.1f} mm", k))
            break
    cyc = data.col("cycle")
    faults = [e for e in data.events if e.get("kind") == "fault" and isinstance(e.get("cycle"), int) and e["cycle"] >= 0]
    if faults:
        c = min(e["cycle"] for e in faults)
        idx = np.flatnonzero(est_ok & (cyc >= c))
        if idx.size:
            out.append((f"first fault (cycle {c})", int(idx[0])))
    last = int(np.flatnonzero(est_ok)[-1])
    out.append(("end", last))
    seen: set[int] = set()
    res = []
    for label, k in sorted(out, key=lambda x: x[1]):
        if k in seen:
            continue
        seen.add(k)
        res.append((label, k))
    return res[:4] if n else []


def _geometry(data: RunData) -> SceneGeometry | None:
    robot = data.run.get("robot")
    if not (isinstance(robot, dict) and isinstance(robot.get("winch"), list) and "cable" in robot):
        return None
    plant = data.run.get("plant_robot")
    return SceneGeometry.from_raw(robot, plant if isinstance(plant, dict) and "winch" in plant else None)


def _rope(geo: SceneGeometry, data: RunData, k: int) -> Rope:
    ea, ws = data.col("ea_scale")[k], data.col("rope_weight_scale")[k]
    ea = ea if math.isfinite(ea) and ea > 0 else 1.0
    ws = ws if math.isfinite(ws) and ws > 0 else 1.0
    return Rope(geo.rope.w * ws, geo.rope.inv_EA / ea)


def robot_figure(data: RunData, path: Path) -> Path | None:
    """fig_robot.png, or None when the run has no estimate with lengths or no robot description."""
    geo = _geometry(data)
    picks = moments(data)
    if geo is None or not picks:
        return None
    n = len(geo.anchors)
    fig = Figure(figsize=(11.0, 9.5), dpi=DPI)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(3, n, height_ratios=[2.4, 1.0, 1.0])
    plan = fig.add_subplot(gs[0, : n // 2])
    zoom = fig.add_subplot(gs[0, n // 2])
    key = fig.add_subplot(gs[0, n // 2 + 1:])
    key.axis("off")
    side = [fig.add_subplot(gs[1, i]) for i in range(n)]
    sag = [fig.add_subplot(gs[2, i], sharex=side[i]) for i in range(n)]
    anchors = np.array(geo.anchors, dtype=float)
    xs, ys = anchors[:, 0], anchors[:, 1]
    plan.fill([xs.min(), xs.max(), xs.max(), xs.min()], [ys.min(), ys.min(), ys.max(), ys.max()],
              color="lightsteelblue", alpha=0.35, lw=0, label="pond")
    plan.scatter(xs, ys, marker="^", s=90, color="dimgray", zorder=5, label="towers")
    for i, (ax_, ay_, az_) in enumerate(anchors, start=1):
        plan.annotate(f"tower {i}\n{az_:.1f} m", (ax_, ay_), textcoords="offset points",
                      xytext=(0, -22 if ay_ > 0 else 8), ha="center", fontsize="x-small")
    # the path of the platform, faint, for context
    for prefix, ls in (("true", "-"), ("est", "--")):
        if data.has(f"{prefix}_x"):
            plan.plot(data.col(f"{prefix}_x"), data.col(f"{prefix}_y"), color="0.6", lw=0.7, ls=ls)
    poses = []
    for m, ((label, k), color) in enumerate(zip(picks, MOMENT_COLORS)):
        # earlier moments drawn wider, so that one hidden under a later one still shows
        lw = 1.0 + 0.7 * (len(picks) - 1 - m)
        t = data.col("t_s")[k]
        tag = f"{label}, t {t:.2f} s" if math.isfinite(t) else label
        lengths = [data.col(f"length_meas_{i}")[k] for i in range(1, n + 1)]
        sides = [("estimate", "est", _rope(geo, data, k), "--", "o", "none")]
        if data.has("true_x") and math.isfinite(data.col("true_x")[k]):
            sides.insert(0, ("truth", "true", geo.plant_rope, "-", "s", color))
        for j, (name, prefix, rope, ls, marker, face) in enumerate(sides):
            pose = np.array([data.col(f"{prefix}_{a}")[k] for a in "xyz"])
            if not np.isfinite(pose).all():
                continue
            poses.append(pose)
            plan.scatter([pose[0]], [pose[1]], marker=marker, s=40, facecolors=face, edgecolors=color, zorder=6)
            zoom.scatter([pose[0]], [pose[1]], marker=marker, s=30 + 25 * lw, facecolors=face, edgecolors=color,
                         zorder=6, lw=1.2, label=tag if name == sides[0][0] else None)
            for i in range(n):
                d = draw_cable(pose, anchors[i], rope, lengths[i])
                pts = d.points
                plan.plot(pts[:, 0], pts[:, 1], color=color, lw=0.5 * lw, ls=ls, alpha=0.8)
                zoom.plot(pts[:, 0], pts[:, 1], color=color, lw=0.5 * lw, ls=ls, alpha=0.6)
                # in the cable's vertical plane: distance from the tower, height
                r = np.hypot(pts[:, 0] - anchors[i, 0], pts[:, 1] - anchors[i, 1])
                side[i].plot(r, pts[:, 2], color=color, lw=lw, ls=ls)
                if j == 0 or len(sides) == 1:
                    side[i].plot([r[0]], [pts[0, 2]], marker=marker, color=color, ms=6, mfc=face)
                chord = pts[-1, 2] + (pts[0, 2] - pts[-1, 2]) * (r / r[0])
                sag[i].plot(r, (chord - pts[:, 2]) * 100.0, color=color, lw=lw, ls=ls)
    plan.set_aspect("equal", adjustable="datalim")
    plan.set_xlabel("x, m")
    plan.set_ylabel("y, m")
    plan.set_title("plan view, to scale", fontsize="small")
    # around the platform: the moments' positions, truth against estimate
    P = np.array(poses)
    c = (P[:, :2].max(axis=0) + P[:, :2].min(axis=0)) / 2
    half = max(float((P[:, :2].max(axis=0) - P[:, :2].min(axis=0)).max()) * 0.6, 0.05)
    zoom.set_xlim(c[0] - half, c[0] + half)
    zoom.set_ylim(c[1] - half, c[1] + half)
    zoom.set_aspect("equal", adjustable="box")
    zoom.set_xlabel("x, m")
    zoom.set_title("around the platform", fontsize="small")
    handles, labels = zoom.get_legend_handles_labels()
    key.legend(handles, labels, fontsize="small", loc="upper left", frameon=False, title="moments")
    key.text(0.0, 0.25, "square, solid: the plant's truth\ncircle, dashed: the estimate\ncables: the catenary of the\n"
             "encoder length between the\ntower top and the platform", fontsize="small", va="top",
             transform=key.transAxes)
    zoom.tick_params(labelsize="x-small")
    for i in range(n):
        side[i].axvline(0.0, color="dimgray", lw=3)
        side[i].axhline(0.0, color="lightsteelblue", lw=2)
        side[i].set_ylim(bottom=min(-0.5, side[i].get_ylim()[0]), top=anchors[i, 2] + 0.5)
        side[i].set_title(f"cable {i + 1}: height, m", fontsize="small")
        sag[i].set_title(f"cable {i + 1}: sag, cm", fontsize="small")
        sag[i].set_xlabel("from tower, m (sag: below the chord)", fontsize="x-small")
        sag[i].set_ylim(bottom=0.0)
        for a in (side[i], sag[i]):
            a.tick_params(labelsize="x-small")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    return path
