"""`cablebot study cable-break`: issue 25's study: both responses to a break, over poses at rest and times along a path.

A *case* is one lockstep run on the embedded rig (the description's dynamic plant, `cablebot run`'s
defaults: feed-forward, the payload estimator and the dampers on, 100 Hz) in which one cable breaks:

- ``rest``: the platform at rest at a pose (the description's start pose set there, a one-waypoint
  path), the cable breaking ``REST_BREAK_S`` after every drive is enabled;
- ``path``: along a named path (``thesis``, ``sweep``), the cable breaking ``t_s`` into it. So that a
  break late in the sweep does not cost the whole sweep before it, the run starts at the first
  waypoint of the path's leg that holds ``t_s`` (legs are rest-to-rest straight lines:
  controller/loop/trajectory.py), with the path's waypoints from there on: the platform is where the
  path has it, moving as the path moves it, at the break.

Each case is run with a response, ``recover`` or ``quick-stop`` (``[safety] cable_break_response``), and
its row is the post-fault recording's figures (controller/loop/post_fault.py: the plant's truth from
the fault to rest or 60 s) and the recovery's outcome: the lowest z, when the platform came to rest,
the peak tower tension, the pose at the break and at the end. A case that raises is a row with
``status`` ``crashed`` and the error, never dropped.

The cases are independent: :func:`run_cases` (controller/commands/study_cluster.py) runs them on a Dask distributed cluster (a local one of
the machine's cores by default), one case per task, no task retried (a worker that dies fails its
case: ``distributed.scheduler.allowed-failures`` = 0). Units: m, s, N; frame {A} (origin at the
pond's surface centre, z up).
"""

from __future__ import annotations

import csv
import json
import math
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from controller.commands import study_cluster

RESPONSES = ("recover", "quick-stop")
PATHS = ("thesis", "sweep")
REST_BREAK_S = 0.2     # s after every drive is enabled: the rest cases' break (issue 25's table)
RATE_HZ = 100.0

#: Issue 25's table: six poses, cables 1 and 3 (m, frame {A}).
ISSUE_POSES = ((-3.0, -4.0, 1.0), (0.0, 0.0, 1.0), (20.0, 10.0, 2.0), (-30.0, -18.0, 1.0), (30.0, -18.0, 3.0),
               (35.0, 20.0, 1.0))
ISSUE_CABLES = (1, 3)

COLUMNS = ("case", "response", "kind", "path", "t_break_s", "cable", "status", "error",
           "x0_m", "y0_m", "z0_m", "break_x_m", "break_y_m", "break_z_m",
           "lowest_z_m", "below_surface", "at_rest_after_s", "end_x_m", "end_y_m", "end_z_m", "speed_end_m_s",
           "peak_tension_N", "peak_tension_cable", "recovery_outcome", "stop_reason", "faults", "run_dir",
           "map_catchable", "map_best_lowest_z_m")


@dataclass(frozen=True)
class Case:
    """One break: ``kind`` rest (at ``pose``) or path (``path`` at ``t_s``); ``cable`` 1-based."""

    kind: str
    cable: int
    response: str
    pose: tuple[float, float, float] | None = None
    path: str | None = None
    t_s: float | None = None

    @property
    def name(self) -> str:
        where = ("rest_" + "_".join(f"{v:g}" for v in self.pose) if self.kind == "rest"
                 else f"{self.path}_{self.t_s:g}s")
        return f"{where}_c{self.cable}_{self.response}"


def grid_cases(poses: Iterable[Sequence[float]] = (), cables: Iterable[int] = (1, 2, 3, 4),
               responses: Iterable[str] = RESPONSES, path_times: dict[str, Sequence[float]] | None = None
               ) -> list[Case]:
    """Every (pose or path time) x cable x response."""
    out: list[Case] = []
    cables, responses = list(cables), list(responses)
    for p in poses:
        for c in cables:
            for r in responses:
                out.append(Case("rest", int(c), r, pose=tuple(float(v) for v in p)))  # type: ignore[arg-type]
    for path, times in (path_times or {}).items():
        for t in times:
            for c in cables:
                for r in responses:
                    out.append(Case("path", int(c), r, path=path, t_s=float(t)))
    return out


def _j_max(robot: Any) -> float | None:
    """The description's jerk limit of the path (the runner's: ``[motion] max_jerk_m_s3``), or None."""
    j = (robot.raw.get("motion", {}) if robot is not None else {}).get("max_jerk_m_s3")
    return None if j is None else float(j)


def _path_window(path: str, t_s: float, robot: Any = None) -> tuple[list[tuple[float, float, float]], float]:
    """The path's waypoints from the first of the leg that holds ``t_s``, and ``t_s`` on that window
    (the legs timed as the runner times them for ``robot``)."""
    from controller.loop.trajectory import load_trajectory

    traj = load_trajectory(path, j_max=_j_max(robot))
    if not 0.0 <= t_s < traj.duration_s:
        from protocol.errors import InputError

        raise InputError(f"cable-break study: {path} at {t_s:g} s: the path lasts {traj.duration_s:.1f} s")
    leg = max((lg for lg in traj.legs if lg.t0 <= t_s), key=lambda lg: lg.t0)
    wps = [tuple(float(v) for v in w) for w in traj.waypoints[leg.first_waypoint:]]
    return wps, t_s - leg.t0  # type: ignore[return-value]


def _window_trajectory(wps: Sequence[Sequence[float]], robot: Any = None) -> Any:
    """The window's path as the runner times it for ``robot`` (the CSV's, the runner's default limits)."""
    from controller.loop.trajectory import Trajectory

    return Trajectory("window", wps, j_max=_j_max(robot))


def _crashed_row(case: Case, error: str | None = None) -> dict[str, Any]:
    """A case's row before (or without) its figures: status ``crashed``, every figure empty."""
    row: dict[str, Any] = {k: None for k in COLUMNS}
    row.update(case=case.name, response=case.response, kind=case.kind, path=case.path, t_break_s=case.t_s,
               cable=case.cable, status="crashed", error=error)
    return row


def run_case(robot: Any, case: Case, runs_dir: str) -> dict[str, Any]:
    """One case (a worker's task): its row. Never raises: an error is the row's ``crashed`` status."""
    row = _crashed_row(case)
    try:
        row.update(_run(robot, case, Path(runs_dir)))
        row["status"] = "ok"
    except BaseException as exc:  # noqa: BLE001 - a case's crash is its row, whatever it is
        row["error"] = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
        row["traceback"] = traceback.format_exc()[-2000:]
        if isinstance(exc, KeyboardInterrupt):
            raise
    return row


def _run(robot: Any, case: Case, runs_dir: Path) -> dict[str, Any]:
    from controller.commands.run import run_embedded
    from controller.loop.runner import RunOptions, check_options
    from winch_emulator.scenario import parse_scenario

    folder = runs_dir / case.name
    folder.mkdir(parents=True, exist_ok=True)
    sets = [f"safety.cable_break_response={case.response}"]
    if case.kind == "rest":
        start = case.pose
        wps = [case.pose]
        at = REST_BREAK_S
    else:
        wps, at = _path_window(case.path, case.t_s, robot)
        start = wps[0]
    sets.append("effector.start_pose_m=[" + ", ".join(f"{v:.9g}" for v in start) + "]")
    robot = robot.with_overrides(sets)
    traj = folder / "path.csv"
    traj.write_text("".join(f"{x:.9g},{y:.9g},{z:.9g}\n" for x, y, z in wps))
    node = robot.node_ids[case.cable - 1]
    scenario = parse_scenario(f'[[event]]\nat_s = {at:.9g}\nkind = "break-cable"\nnode = {node}\n', robot)
    opts = RunOptions(rate_hz=RATE_HZ, trajectory=str(traj), paced=False, realtime=False,
                      log_dir=str(runs_dir), run_id=case.name, feedforward=True, mass_estimation=True,
                      damping=True, plant="dynamic", command=f"cablebot study cable-break ({case.name})")
    check_options(robot, opts)
    s, _ = run_embedded(robot, opts, plant="dynamic", scenario=scenario)
    pf = s.get("post_fault") or {}
    rc = s.get("recovery") or {}
    out: dict[str, Any] = {"x0_m": start[0], "y0_m": start[1], "z0_m": start[2], "run_dir": s.get("run_dir"),
                           "stop_reason": s.get("stop_reason"),
                           "faults": ";".join(f"{f.get('kind')}@{f.get('cycle')}" for f in s.get("faults") or []),
                           "recovery_outcome": rc.get("outcome")}
    if not pf:
        # no fault stop (the break was not named, or the run ended before it): the figures stay empty
        out["error"] = "no post-fault recording (no fault stop after the break)"
        return out
    b, e = pf.get("pose_at_fault_m") or [None] * 3, pf.get("pose_end_m") or [None] * 3
    low = pf.get("lowest_z_m")
    out.update(break_x_m=b[0], break_y_m=b[1], break_z_m=b[2], lowest_z_m=low,
               below_surface=None if low is None else bool(low < 0.0), at_rest_after_s=pf.get("at_rest_after_s"),
               end_x_m=e[0], end_y_m=e[1], end_z_m=e[2], speed_end_m_s=pf.get("speed_end_m_s"),
               peak_tension_N=pf.get("peak_tension_N"), peak_tension_cable=pf.get("peak_tension_cable"))
    return out


# ---- running them -----------------------------------------------------------------------------------------

def run_cases(robot: Any, cases: Sequence[Any], out: Path, scheduler: str | None = None,
              workers: int | None = None, on_done: Callable[[dict[str, Any], int, int], None] | None = None,
              task: Callable[[Any, Any, str], dict[str, Any]] = run_case) -> list[dict[str, Any]]:
    """This study's cases on a Dask distributed cluster: :func:`controller.commands.study_cluster.run_cases`
    with :func:`run_case` (the tests give their own ``task``) and this study's crashed rows."""
    return study_cluster.run_cases(robot, cases, out, task, _crashed_row, "cable-break", scheduler=scheduler,
                                   workers=workers, on_done=on_done)


def write_rows(path: Path, rows: Sequence[dict[str, Any]], crashed_json: bool = True) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})
    if not crashed_json:
        return
    # the crashed cases' tracebacks beside the table (the CSV keeps the one-line error)
    crashed = [{"case": r["case"], "error": r.get("error"), "traceback": r.get("traceback")}
               for r in rows if r.get("status") != "ok"]
    (path.parent / "cable_break_crashed.json").write_text(json.dumps(crashed, indent=1) + "\n")


def summary(rows: Sequence[dict[str, Any]], max_N: float = math.inf) -> dict[str, Any]:
    """Per response: cases, crashed, below the surface, at rest, ending in the pond, largest peak tension;
    and ``map``: the rest cases split by the break-safe map's verdict (:func:`join_map`), the catchable
    ones with how many went below the surface, came to rest within 30 s (by the plant's truth) or went
    above ``max_N``, the others counted apart with the best motion's lowest z as the evidence."""
    out: dict[str, Any] = {}
    for resp in RESPONSES:
        rs = [r for r in rows if r["response"] == resp]
        if not rs:
            continue
        ok = [r for r in rs if r["status"] == "ok" and r.get("lowest_z_m") is not None]
        out[resp] = {"cases": len(rs), "crashed": sum(r["status"] != "ok" for r in rs),
                     "below_surface": sum(bool(r["below_surface"]) for r in ok),
                     "ends_below_surface": sum(r["end_z_m"] < 0.0 for r in ok),
                     "at_rest": sum(r["at_rest_after_s"] is not None for r in ok),
                     "peak_tension_N_max": max((r["peak_tension_N"] for r in ok), default=None)}
        judged = [r for r in ok if r.get("map_catchable") is not None]
        if judged:
            c = [r for r in judged if r["map_catchable"]]
            u = [r for r in judged if not r["map_catchable"]]
            out[resp]["map"] = {
                "catchable": len(c), "catchable_below_surface": sum(bool(r["below_surface"]) for r in c),
                "catchable_at_rest_within_30s": sum(r["at_rest_after_s"] is not None and r["at_rest_after_s"] <= 30.0
                                                    for r in c),
                "catchable_above_max_N": sum(r["peak_tension_N"] > max_N for r in c),
                "uncatchable": len(u),
                "uncatchable_best_lowest_z_m": [round(r["map_best_lowest_z_m"], 3) for r in u]}
    return out


def join_map(rows: Sequence[dict[str, Any]], robot: Any) -> None:
    """The break-safe map's verdict on each rest case (in place): ``map_catchable`` and
    ``map_best_lowest_z_m`` from :class:`~controller.offline.break_safety.BreakSafety` at the case's pose
    and cable (the reduced model, the drives' own limits). Path cases break in motion, which the map
    (platforms at rest) does not model: left empty."""
    from controller.mechanics.model import RobotModel
    from controller.offline.break_safety import BreakSafety, Limits

    bs = None
    for r in rows:
        if r["kind"] != "rest" or r["status"] != "ok" or r.get("x0_m") is None:
            continue
        if bs is None:
            bs = BreakSafety(RobotModel.from_description(robot), Limits.of(robot))
        res = bs.catch((r["x0_m"], r["y0_m"], r["z0_m"]), int(r["cable"]))
        if res.best is not None:
            r["map_catchable"] = res.catchable
            r["map_best_lowest_z_m"] = res.best.lowest_z_m


def read_rows(path: Path) -> list[dict[str, Any]]:
    """A cable_break.csv's rows, typed as :func:`run_case` makes them (``--tabulate``)."""
    return study_cluster.read_typed_csv(
        path, texts={"case", "response", "kind", "path", "status", "error", "recovery_outcome", "stop_reason",
                     "faults", "run_dir"},
        ints={"cable", "peak_tension_cable"}, bools={"below_surface", "map_catchable"})


def draw(rows: Sequence[dict[str, Any]], robot: Any, path: Path) -> None:
    """The pond seen from above, one panel per response: each case from its pose at the break to where
    it ended (an arrow), coloured by the lowest z it reached; crossed: it went below the surface."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    resps = [r for r in RESPONSES if any(x["response"] == r for x in rows)]
    fig, axes = plt.subplots(1, len(resps), figsize=(6.4 * len(resps) + 1.2, 4.6), squeeze=False,
                             layout="constrained")
    ws = robot.section("workspace")
    anchors = robot.anchors
    ok = [r for r in rows if r["status"] == "ok" and r.get("lowest_z_m") is not None]
    lows = [r["lowest_z_m"] for r in ok] or [0.0]
    norm = TwoSlopeNorm(vmin=min(min(lows), -0.1), vcenter=0.0, vmax=max(max(lows), 0.1))
    sc = None
    for ax, resp in zip(axes[0], resps):
        x0, x1 = ws["x_m"]
        y0, y1 = ws["y_m"]
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=True, fc="#e8f1fb", ec="#4a78b0", lw=1.0))
        for a in anchors:
            ax.plot(a[0], a[1], "^", color="k", ms=7)
        rs = [r for r in ok if r["response"] == resp]
        for r in rs:
            ax.annotate("", xy=(r["end_x_m"], r["end_y_m"]), xytext=(r["break_x_m"], r["break_y_m"]),
                        arrowprops={"arrowstyle": "->", "color": "0.45", "lw": 0.8})
        if rs:
            sc = ax.scatter([r["end_x_m"] for r in rs], [r["end_y_m"] for r in rs], c=[r["lowest_z_m"] for r in rs],
                            cmap="RdYlGn", norm=norm, s=46, edgecolors="k", linewidths=0.5, zorder=3)
            bad = [r for r in rs if r["below_surface"]]
            ax.scatter([r["end_x_m"] for r in bad], [r["end_y_m"] for r in bad], marker="x", c="k", s=30, zorder=4)
        n_bad = sum(bool(r["below_surface"]) for r in rs)
        ax.set_title(f"{resp}: {len(rs)} cases, {n_bad} below the surface, "
                     f"{sum(r['at_rest_after_s'] is not None for r in rs)} at rest")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    if sc is not None:
        fig.colorbar(sc, ax=axes[0].tolist(), label="lowest z after the break (m; the surface is 0)")
    fig.suptitle("After a cable break: where each case ended (arrow from the pose at the break)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---- the command -----------------------------------------------------------------------------------------

def register_options(p: Any) -> None:
    """`cablebot study cable-break`'s options (an argument group of `cablebot study`)."""
    g = p.add_argument_group("cable-break (issue 25: both responses to a cable break, lockstep on the dynamic "
                             "plant, on a Dask cluster)")
    g.add_argument("--pose", action="append", default=None, metavar="X,Y,Z",
                   help="a pose at rest where a cable breaks (m, frame {A}); repeatable (default: issue 25's six, "
                        "or none when --at is given)")
    g.add_argument("--at", action="append", default=None, metavar="PATH:S",
                   help="a break S s into a named path (thesis or sweep); repeatable")
    g.add_argument("--cable", action="append", type=int, default=None, metavar="N",
                   help="the cable that breaks (1-based); repeatable (default: every cable; --quick: 1 and 3)")
    g.add_argument("--response", action="append", choices=RESPONSES, default=None,
                   help="recover or quick-stop ([safety] cable_break_response); repeatable (default: both)")
    g.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="a Dask scheduler's address (tcp://host:8786) to run the cases on (default: a local "
                        "cluster of this machine's cores)")
    g.add_argument("--workers", type=int, default=None, metavar="N",
                   help="the local cluster's worker processes (default: the cores this process may use)")


def given(args: Any) -> bool:
    return any(getattr(args, k, None) is not None for k in ("pose", "at", "cable", "response", "scheduler", "workers"))


def _parse_pose(text: str, robot: Any) -> tuple[float, float, float]:
    from protocol.errors import InputError

    parts = text.replace(" ", "").split(",")
    try:
        v = tuple(float(x) for x in parts)
    except ValueError:
        v = ()
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise InputError(f"--pose {text!r}: expected X,Y,Z, three finite numbers (m)")
    ws = robot.section("workspace")
    for k, (lo, hi), x in zip(("x", "y", "z"), (ws["x_m"], ws["y_m"], ws["z_m"]), v):
        if not lo <= x <= hi:
            raise InputError(f"--pose {text!r}: {k} = {x:g} m is outside the workspace [{lo:g}, {hi:g}]")
    return v  # type: ignore[return-value]


def _parse_at(text: str) -> tuple[str, float]:
    from controller.loop.trajectory import load_trajectory
    from protocol.errors import InputError

    path, sep, t = text.partition(":")
    if not sep or path not in PATHS:
        raise InputError(f"--at {text!r}: expected PATH:S with PATH one of {', '.join(PATHS)}")
    try:
        ts = float(t)
    except ValueError:
        ts = math.nan
    dur = load_trajectory(path).duration_s
    if not (math.isfinite(ts) and 0.0 <= ts < dur):
        raise InputError(f"--at {text!r}: S must lie in [0, {dur:.1f}) s, the {path} path's duration")
    return path, ts


def run(args: Any) -> int:
    import sys

    from controller.cli import load_robot_from_args, print_json
    from protocol.errors import InputError

    if args.oracle or args.duration is not None or args.weighing != "estimator":
        raise InputError("--oracle, --duration and --weighing are sweep-oracles' options")
    robot = load_robot_from_args(args)
    n = len(robot.node_ids)
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers {args.workers}: must be at least 1")
    if args.workers is not None and args.scheduler is not None:
        raise InputError("--workers sizes the local cluster: not with --scheduler")
    times: dict[str, list[float]] = {}
    for a in args.at or []:
        path, ts = _parse_at(a)
        times.setdefault(path, []).append(ts)
    if args.pose:
        poses = [_parse_pose(p, robot) for p in args.pose]
    else:
        poses = [] if times else list(ISSUE_POSES)
    cables = args.cable or (list(ISSUE_CABLES) if args.quick else list(range(1, n + 1)))
    for c in cables:
        if not 1 <= c <= n:
            raise InputError(f"--cable {c}: the robot has cables 1..{n}")
    responses = args.response or list(RESPONSES)
    cases = grid_cases(poses, cables, responses, times)
    out = Path(args.out)
    csv_path, png_path = out / "cable_break.csv", out / "cable_break.png"
    if args.tabulate:
        # run nothing: the map's verdict, the table's summary and the figure of the cases already in --out
        if args.pose or args.at or args.cable or args.response:
            raise InputError("--tabulate runs nothing: give it without --pose, --at, --cable or --response")
        rows = read_rows(csv_path)
    else:
        rows = _run_all(args, robot, cases, out)
    join_map(rows, robot)
    write_rows(csv_path, rows, crashed_json=not args.tabulate)   # (--tabulate keeps the tracebacks' file)
    draw(rows, robot, png_path)
    summ = summary(rows, robot.tension_max)
    crashed = sum(r["status"] != "ok" for r in rows)
    if args.json:
        print_json({"csv": str(csv_path), "png": str(png_path), "cases": len(rows), "crashed": crashed,
                    "summary": summ})
    else:
        for resp, v in summ.items():
            sys.stdout.write(f"{resp}: {v['cases']} cases, {v['below_surface']} below the surface, "
                             f"{v['ends_below_surface']} ending below it, {v['at_rest']} at rest, "
                             f"{v['crashed']} crashed; peak tension {(v['peak_tension_N_max'] or 0) / 1e3:.1f} kN\n")
            m = v.get("map")
            if m:
                sys.stdout.write(f"  break-safe map: {m['catchable']} catchable ({m['catchable_below_surface']} below "
                                 f"the surface, {m['catchable_at_rest_within_30s']} at rest within 30 s, "
                                 f"{m['catchable_above_max_N']} above max_N), {m['uncatchable']} not (best lowest z "
                                 f"{', '.join(f'{z:g}' for z in m['uncatchable_best_lowest_z_m'])} m)\n")
        sys.stdout.write(f"{csv_path}, {png_path}\n")
    return 1 if crashed else 0


def _run_all(args: Any, robot: Any, cases: Sequence[Case], out: Path) -> list[dict[str, Any]]:
    return study_cluster.run_with_progress(args, f"{len(cases)} cases", "cable-break", "case", len(cases),
                                           lambda on_done: run_cases(robot, cases, out, scheduler=args.scheduler,
                                                                     workers=args.workers, on_done=on_done))
