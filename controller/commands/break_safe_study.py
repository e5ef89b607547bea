"""`cablebot study break-safe`: issue 25's break-safe map: where can a cable break be caught at all?

For each pose of a grid over the pond at each harvesting height (the sweep's 1, 1.5 and 2 m by
default) and each cable, :class:`~controller.offline.break_safety.BreakSafety` searches the remaining
winches' motions within the drives' limits for one that keeps the platform above the pond surface
with no tension above ``tension.max_N`` (the reduced model and the search are in
controller/offline/break_safety.py). A case the drives of the description cannot catch is searched
again with faster winches (``--winch-speed``: speed and acceleration scaled by the same factor), so
that the map also says what winch would make the rest of the pond safe.

Then the sweep: its pose every second (``sweep``, timed as the runner times it) is break-safe when
the region of the map says so (controller/loop/break_safe_region.py: every node of its grid cell, at
both bracketing heights, has a break of every cable caught); the study reports the share of the sweep's time that is, per winch speed.

The cases (one per pose: every cable, every speed it needs) run on a Dask distributed cluster like
`cablebot study cable-break`'s (:func:`~controller.commands.study_cluster.run_cases`: a local
cluster of the cores by default, ``--scheduler ADDRESS`` otherwise; no case retried, none lost). Units:
m, s, N; frame {A}.
"""

from __future__ import annotations

import csv
import json
import math
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

HEIGHTS_M = (1.0, 1.5, 2.0)         # the sweep's harvesting heights
SPEED_FACTORS = (1.0, 2.0, 4.0, 8.0)   # default --winch-speed: the drives' own, x2, x4, x8
SWEEP_SAMPLE_S = 1.0

COLUMNS = ("case", "x_m", "y_m", "z_m", "cable", "v_max_m_s", "a_max_m_s2", "status", "catchable", "error",
           "best_lowest_z_m", "best_lowest_after_s", "best_peak_tension_N", "best_peak_cable", "best_status",
           "hold_lowest_z_m", "hold_peak_tension_N", "evaluations", "end_x_m", "end_y_m", "end_z_m",
           "end_speed_m_s", "best_speeds_m_s")


@dataclass(frozen=True)
class PoseCase:
    """One pose of the map (m, {A}): every cable of ``cables``, at each winch speed of ``speeds`` (m/s,
    with the acceleration scaled alike) until it is caught."""

    pose: tuple[float, float, float]
    cables: tuple[int, ...]
    speeds: tuple[float, ...]

    @property
    def name(self) -> str:
        return "pose_" + "_".join(f"{v:g}" for v in self.pose)


def grid(robot: Any, heights: Sequence[float], quick: bool = False) -> list[tuple[float, float, float]]:
    """The map's poses: x every 9 m over +-36 m, y every 5.5 m over +-22 m (the sweep's extent; 81 per
    height), or a 3 x 3 grid with ``quick``."""
    import numpy as np

    xs = np.linspace(-36.0, 36.0, 3 if quick else 9)
    ys = np.linspace(-22.0, 22.0, 3 if quick else 9)
    return [(float(x), float(y), float(z)) for z in heights for y in ys for x in xs]


def _crashed(case: PoseCase, error: str | None = None) -> dict[str, Any]:
    return {"case": case.name, "status": "crashed", "error": error, "rows": []}


_SOLVERS: dict = {}


def _solver(robot: Any, v: float, a: float) -> Any:
    """A BreakSafety per (robot, limits), built once per worker process."""
    from controller.mechanics.model import RobotModel
    from controller.offline.break_safety import BreakSafety, Limits

    key = (id(robot), v, a)
    if key not in _SOLVERS:
        _SOLVERS[key] = BreakSafety(RobotModel.from_description(robot), Limits(v, a))
    return _SOLVERS[key]


def run_pose(robot: Any, case: PoseCase, runs_dir: str) -> dict[str, Any]:
    """A worker's task: the rows of one pose (every cable, each speed until caught). Never raises."""
    from controller.offline.break_safety import Limits

    out = {"case": case.name, "status": "ok", "error": None, "rows": []}
    try:
        base = Limits.of(robot)
        for cable in case.cables:
            for v in case.speeds:
                f = v / base.v_max
                r = _solver(robot, v, base.a_max * f).catch(case.pose, cable)
                row: dict[str, Any] = {"case": case.name, "x_m": case.pose[0], "y_m": case.pose[1],
                                       "z_m": case.pose[2], "cable": cable, "v_max_m_s": v,
                                       "a_max_m_s2": base.a_max * f, "status": r.status, "catchable": r.catchable,
                                       "error": r.detail or None, "evaluations": r.evaluations}
                if r.best is not None:
                    b, h = r.best, r.hold
                    row.update(best_lowest_z_m=b.lowest_z_m, best_lowest_after_s=b.lowest_after_s,
                               best_peak_tension_N=b.peak_tension_N, best_peak_cable=b.peak_cable,
                               best_status=b.status, hold_lowest_z_m=h.lowest_z_m,
                               hold_peak_tension_N=h.peak_tension_N, end_x_m=b.end_m[0], end_y_m=b.end_m[1],
                               end_z_m=b.end_m[2], end_speed_m_s=b.end_speed_m_s,
                               best_speeds_m_s=json.dumps([[round(x, 4) for x in rw] for rw in b.speeds_m_s.tolist()]))
                out["rows"].append(row)
                if r.catchable or r.status == "failed":
                    break
    except BaseException as exc:  # noqa: BLE001 - a case's crash is its row, whatever it is
        out.update(status="crashed", error=f"{type(exc).__name__}: {exc}".splitlines()[0][:300],
                   traceback=traceback.format_exc()[-2000:])
        if isinstance(exc, KeyboardInterrupt):
            raise
    return out


def caught_at(rows: Sequence[dict[str, Any]]) -> dict[tuple, float]:
    """(x, y, z, cable) -> the lowest winch speed tried that catches it (math.inf: none)."""
    best: dict[tuple, float] = {}
    for r in rows:
        k = (r["x_m"], r["y_m"], r["z_m"], r["cable"])
        best.setdefault(k, math.inf)
        if r["catchable"]:
            best[k] = min(best[k], float(r["v_max_m_s"]))
    return best


def pose_speed(rows: Sequence[dict[str, Any]], cables: Sequence[int]) -> dict[tuple, float]:
    """(x, y, z) -> the winch speed at which a break of every cable is caught there (inf: at no speed
    tried); poses missing a cable's row are left out."""
    ca = caught_at(rows)
    out: dict[tuple, float] = {}
    for (x, y, z, c), v in ca.items():
        out[(x, y, z)] = max(out.get((x, y, z), 0.0), v)
    return {k: v for k, v in out.items() if all((k + (c,)) in ca for c in cables)}


def sweep_share(robot: Any, map_csv: Path, speeds: Sequence[float]) -> dict[str, Any]:
    """The share of the sweep's time (its pose every SWEEP_SAMPLE_S) in the break-safe region of the map
    at ``map_csv`` (controller/loop/break_safe_region.py: judged by the nodes around each pose), with
    winches of each of ``speeds``."""
    from controller.loop.break_safe_region import BreakSafeRegion
    from controller.loop.trajectory import load_trajectory

    j = (robot.raw.get("motion", {}) or {}).get("max_jerk_m_s3")
    traj = load_trajectory("sweep", j_max=None if j is None else float(j))
    n = int(traj.duration_s // SWEEP_SAMPLE_S) + 1
    poses = [traj.pose_at(i * SWEEP_SAMPLE_S) for i in range(n)]
    share = {}
    rows = BreakSafeRegion.read(map_csv)
    for v in speeds:
        reg = BreakSafeRegion.from_rows(rows, str(map_csv), robot, v_max=v)
        share[f"{v:g}"] = sum(reg.why(p) is None for p in poses) / n
    return {"samples": n, "sample_s": SWEEP_SAMPLE_S, "duration_s": traj.duration_s, "share_break_safe": share}


def write_rows(path: Path, results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    rows = [r for res in results for r in res["rows"]]
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})
    crashed = [{"case": r["case"], "error": r.get("error"), "traceback": r.get("traceback")}
               for r in results if r["status"] != "ok"]
    (path.parent / "break_safe_crashed.json").write_text(json.dumps(crashed, indent=1) + "\n")
    return rows


def draw(rows: Sequence[dict[str, Any]], robot: Any, cables: Sequence[int], base_speed: float, path: Path) -> None:
    """One panel per height: each node coloured by how many of the cables' breaks are caught there at
    the drives' own limits (crossed where not all), with the sweep's legs at that height."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import BoundaryNorm

    from controller.loop.trajectories_data import SWEEP_POSES_M

    base = [r for r in rows if r["v_max_m_s"] == base_speed]
    heights = sorted({r["z_m"] for r in base})
    if not heights:
        return
    fig, axes = plt.subplots(1, len(heights), figsize=(5.6 * len(heights) + 1.0, 4.2), squeeze=False,
                             layout="constrained")
    ws = robot.section("workspace")
    caught: dict[tuple, int] = {}
    for r in base:
        k = (r["x_m"], r["y_m"], r["z_m"])
        caught[k] = caught.get(k, 0) + int(bool(r["catchable"]))
    n = len(cables)
    cmap = plt.get_cmap("RdYlGn", n + 1)
    norm = BoundaryNorm(np.arange(-0.5, n + 1.0), n + 1)
    sweep = np.array(SWEEP_POSES_M)
    sc = None
    for ax, z in zip(axes[0], heights):
        x0, x1 = ws["x_m"]
        y0, y1 = ws["y_m"]
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=True, fc="#e8f1fb", ec="#4a78b0", lw=1.0))
        for i, a in enumerate(robot.anchors):
            ax.plot(a[0], a[1], "^", color="k", ms=7)
            ax.annotate(str(i + 1), (a[0], a[1]), textcoords="offset points", xytext=(5, 3), fontsize=8)
        ks = [k for k in caught if k[2] == z]
        sc = ax.scatter([k[0] for k in ks], [k[1] for k in ks], c=[caught[k] for k in ks], cmap=cmap, norm=norm,
                        s=70, marker="s", edgecolors="k", linewidths=0.4, zorder=3)
        bad = [k for k in ks if caught[k] < n]
        ax.scatter([k[0] for k in bad], [k[1] for k in bad], marker="x", c="k", s=18, lw=0.8, zorder=4)
        for a, b in zip(sweep[:-1], sweep[1:]):
            if abs(a[2] - z) < 0.25 and abs(b[2] - z) < 0.25:
                ax.plot([a[0], b[0]], [a[1], b[1]], "-", color="#1f4e9a", lw=1.4, alpha=0.8, zorder=2)
        ax.set_title(f"z = {z:g} m: {len(ks) - len(bad)} of {len(ks)} poses break-safe")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    if sc is not None:
        fig.colorbar(sc, ax=axes[0].tolist(), ticks=range(n + 1), label=f"cables (of {n}) whose break is caught")
    fig.suptitle(f"Break-safe map, winches at {base_speed:g} m/s (reduced model; x: some cable's break is not caught "
                 f"by any motion found; line: the sweep at that height)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _floats(texts: Sequence[str] | None, what: str, lo: float, hi: float) -> list[float] | None:
    from protocol.errors import InputError

    if not texts:
        return None
    out = []
    for t in texts:
        try:
            v = float(t)
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and lo <= v <= hi):
            raise InputError(f"{what} {t!r}: expected a number in [{lo:g}, {hi:g}]")
        out.append(v)
    return out


def run(args: Any) -> int:
    from controller.cli import load_robot_from_args
    from controller.commands.study_cluster import run_cases, run_with_progress
    from controller.offline.break_safety import Limits
    from protocol.errors import InputError

    if args.pose or args.at or args.response:
        raise InputError("--pose, --at and --response are cable-break's options")
    if args.oracle or args.duration is not None or args.weighing != "estimator":
        raise InputError("--oracle, --duration and --weighing are sweep-oracles' options")
    robot = load_robot_from_args(args)
    n = len(robot.node_ids)
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers {args.workers}: must be at least 1")
    if args.workers is not None and args.scheduler is not None:
        raise InputError("--workers sizes the local cluster: not with --scheduler")
    ws = robot.section("workspace")
    heights = _floats(args.height, "--height", float(ws["z_m"][0]), float(ws["z_m"][1])) or (
        [HEIGHTS_M[0]] if args.quick else list(HEIGHTS_M))
    base = Limits.of(robot)
    speeds = sorted(set(_floats(args.winch_speed, "--winch-speed", 0.01, 100.0)
                        or [base.v_max * f for f in SPEED_FACTORS]))
    if speeds[0] != base.v_max:
        speeds = sorted(set([base.v_max] + speeds))   # the drives' own limits always come first
    cables = tuple(args.cable or range(1, n + 1))
    for c in cables:
        if not 1 <= c <= n:
            raise InputError(f"--cable {c}: the robot has cables 1..{n}")
    cases = [PoseCase(p, cables, tuple(speeds)) for p in grid(robot, heights, args.quick)]
    out = Path(args.out)
    csv_path, png_path = out / "break_safe.csv", out / "break_safe.png"
    if args.tabulate:
        # run nothing: the summary and the figure of the map already in --out
        rows = read_rows(csv_path)
        cables = tuple(sorted({int(r["cable"]) for r in rows}))
        heights = sorted({r["z_m"] for r in rows})
        speeds = sorted({r["v_max_m_s"] for r in rows})
        return _report(args, robot, rows, [], cables, heights, speeds, base, csv_path, png_path, len(
            {(r["x_m"], r["y_m"], r["z_m"]) for r in rows}))
    out.mkdir(parents=True, exist_ok=True)
    results = run_with_progress(args, f"{len(cases)} poses x {len(cables)} cables", "break-safe", "pose", len(cases),
                                lambda on_done: run_cases(robot, cases, out, run_pose, _crashed, "break-safe",
                                                          scheduler=args.scheduler, workers=args.workers,
                                                          on_done=on_done))
    rows = write_rows(csv_path, results)
    return _report(args, robot, rows, results, cables, heights, speeds, base, csv_path, png_path, len(cases))


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of a break_safe.csv, typed as :func:`run_pose` makes them."""
    from controller.commands.study_cluster import read_typed_csv

    return read_typed_csv(path, texts={"case", "status", "error", "best_status", "best_speeds_m_s"},
                          ints={"cable", "evaluations", "best_peak_cable"}, bools={"catchable"})


def _report(args: Any, robot: Any, rows: list[dict[str, Any]], results: Sequence[dict[str, Any]],
            cables: Sequence[int], heights: Sequence[float], speeds: Sequence[float], base: Any,
            csv_path: Path, png_path: Path, n_poses: int) -> int:
    import sys

    from controller.cli import print_json
    from controller.loop.break_safe_region import made_for

    draw(rows, robot, cables, base.v_max, png_path)
    per_pose = pose_speed(rows, cables)
    ca = caught_at(rows)
    summ: dict[str, Any] = {
        "poses": n_poses, "cables": list(cables), "heights_m": heights, "winch_speeds_m_s": speeds,
        "accel_per_speed_s-1": base.a_max / base.v_max,
        "cases": len(ca), "catchable": {f"{v:g}": sum(s <= v for s in ca.values()) for v in speeds},
        "poses_break_safe": {f"{v:g}": sum(s <= v for s in per_pose.values()) for v in speeds},
        "failed": sum(r["status"] == "failed" for r in rows),
        "sweep": sweep_share(robot, csv_path, speeds)}
    # what the map was made for (break_safe_region.made_for: a description that names it is checked
    # against it). --tabulate made nothing: it keeps the record of the run that made the CSV, if any
    side = csv_path.parent / "break_safe.json"
    if args.tabulate:
        try:
            old = json.loads(side.read_text()).get("made_for")
        except (OSError, ValueError, AttributeError):
            old = None
        if old is not None:
            summ["made_for"] = old
    else:
        summ["made_for"] = {"description": str(getattr(robot, "source", "")), **made_for(robot)}
    side.write_text(json.dumps(summ, indent=1) + "\n")
    crashed = sum(r["status"] != "ok" for r in results)
    if args.json:
        print_json({"csv": str(csv_path), "png": str(png_path), "crashed": crashed, "summary": summ})
    else:
        for v in speeds:
            sw = summ["sweep"].get("share_break_safe", {}).get(f"{v:g}")
            sys.stdout.write(f"winches at {v:g} m/s ({base.a_max / base.v_max * v:g} m/s^2): "
                             f"{summ['catchable'][f'{v:g}']} of {len(ca)} breaks caught, "
                             f"{summ['poses_break_safe'][f'{v:g}']} of {len(per_pose)} poses break-safe"
                             + ("" if sw is None else f", {100 * sw:.0f} % of the sweep") + "\n")
        sys.stdout.write(f"{csv_path}, {png_path}\n")
    return 1 if crashed else 0
