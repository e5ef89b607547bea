"""The thesis' studies (Sridhar 2015), recomputed: the thesis method and the consistent method side by side.

Each study is a function ``study_NAME(ctx) -> StudyResult`` of a :class:`StudyContext` that holds the
robot description, a factory of the solvers for a (possibly modified) robot, and a factory of the plant
(``make_plant(robot).settle(lengths)``) -- injected by the command line, because only a command-line
composition may know the emulator (``controller`` never imports ``winch_emulator``). Every study writes
one CSV (one row per pose or parameter value and cable) and one PNG (matplotlib, Agg backend).

For each method the study records where the plant settles when commanded that method's lengths and
the distance from the pose the lengths were computed for: the pose error a user would see. The thesis
method's lengths are computed twice: with this project's Newton (``make_ipk(method="thesis")``) and
with SciPy ``fsolve`` + ``linprog`` as the thesis ran it (:mod:`controller.offline.baseline_scipy`), so the
two recomputations check each other.

Units in the CSVs: metres for poses and lengths, millimetres for D and pose errors, newtons for
tensions. Tensions of the thesis method are the LP tension magnitudes it applies at the tower end;
tensions of the consistent method are the largest along each cable (at the tower).
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from protocol.errors import InputError
from protocol.robot import RobotDescription

from controller.loop.trajectories_data import THESIS_POSES_M
from controller.offline.baseline_scipy import GUESS_STRAIGHT_FORCE, GUESS_THESIS_CODE, ThesisParams, thesis_ipk

# The thesis' poses (its inputs, not its results): the five snapshot poses of Tables 3-4 and the 25
# poses of its harvesting trajectory (a pick-and-place path in 0.5 m steps; controller/trajectories_data),
# frame {A}, m.
SNAPSHOT_POSES: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.0, 0.0),
    (-29.4, 10.2, 1.5),
    (-33.0, -18.8, 2.0),
    (28.5, -18.0, 3.1),
    (35.0, 22.0, 5.0),
)
TRAJECTORY_POSES: tuple[tuple[float, float, float], ...] = THESIS_POSES_M
# The parameter studies' two poses (Figures 22-27).
VARIATION_POSES: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0), (8.0, -5.0, 2.0))
# Table 8's cable materials, kg/m^3.
MATERIALS: tuple[tuple[str, float], ...] = (("steel", 7860.0), ("polythene", 1150.0), ("Kevlar", 1440.0))

# (remaining-workspace is not the thesis': issue 25's static workspace after a cable break, in its own module)
STUDIES = ("snapshot", "trajectory", "diameter", "density", "mass", "area", "aspect", "materials", "iterations",
           "remaining-workspace")


class SolverSet:
    """The controller's solvers for one robot: thesis (LP and PI), consistent (QP), straight (LP)."""

    def __init__(self, robot: RobotDescription):
        from controller.mechanics.ipk import make_ipk
        from controller.mechanics.model import RobotModel

        self.robot = robot
        self.model = RobotModel.from_description(robot)
        self.thesis = make_ipk(self.model, method="thesis", allocator="lp")
        self.thesis_pi = make_ipk(self.model, method="thesis", allocator="pi")
        self.consistent = make_ipk(self.model, method="consistent", allocator="qp")
        self.straight = make_ipk(self.model, method="straight", allocator="lp")
        self.scipy = ThesisParams.from_robot(robot)


@dataclass
class StudyContext:
    """What a study needs: the robot, a plant factory (``make_plant(robot).settle(lengths)`` returning
    an object with ``pose_m``), ``quick`` (fewer parameter values, for tests), and ``on_pose``
    (called after each pose evaluated: the command's progress line; None, nothing)."""

    robot: RobotDescription
    make_plant: Callable[[RobotDescription], Any]
    quick: bool = False
    on_pose: Callable[[], None] | None = None
    _solvers: dict[str, SolverSet] = field(default_factory=dict)
    _plants: dict[str, Any] = field(default_factory=dict)

    def solvers(self, robot: RobotDescription | None = None) -> SolverSet:
        robot = robot or self.robot
        key = repr(sorted(_flatten(robot.raw).items()))
        if key not in self._solvers:
            self._solvers[key] = SolverSet(robot)
        return self._solvers[key]

    def plant(self, robot: RobotDescription | None = None) -> Any:
        robot = robot or self.robot
        key = repr(sorted(_flatten(robot.raw).items()))
        if key not in self._plants:
            self._plants[key] = self.make_plant(robot)
        return self._plants[key]


@dataclass
class StudyResult:
    """A study's table (rows of equal keys) and the files it wrote."""

    name: str
    rows: list[dict[str, Any]]
    csv_path: Path | None = None
    png_path: Path | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    figure: Any = None  # the matplotlib Figure, closed once written


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        elif isinstance(v, list):
            out[f"{prefix}{k}"] = repr(v)
        else:
            out[f"{prefix}{k}"] = v
    return out


def _settle(ctx: StudyContext, robot: RobotDescription, lengths: Sequence[float]) -> tuple[np.ndarray, str]:
    """Where the plant of ``robot`` settles for these unstretched lengths (m) and the plant's status
    (``ok``, ``slack``, ``no_equilibrium: reason``, ...); NaNs when it has no rest."""
    lengths = np.asarray(lengths, dtype=float)
    if not np.all(np.isfinite(lengths)):
        return np.full(3, np.nan), "no lengths"
    try:
        state = ctx.plant(robot).settle(lengths)
    except (InputError, ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        return np.full(3, np.nan), f"error: {exc}"
    status = state.status + (f": {state.reason}" if state.reason else "")
    if not state.converged or state.status not in ("ok", "slack"):
        return np.full(3, np.nan), status
    return np.asarray(state.pose_m, dtype=float), status


def evaluate_pose(ctx: StudyContext, robot: RobotDescription, pose: Sequence[float]) -> dict[str, Any]:
    """Everything a study reports at one pose for one robot: per cable and per method.

    Keys: ``Le`` (n), ``thesis`` / ``thesis_pi`` / ``consistent`` / ``straight`` results of the
    controller's IPK, ``scipy`` (the SciPy thesis method), ``settle`` (method -> pose the plant
    settles at), ``error_mm`` (method -> distance from ``pose``, mm).
    """
    s = ctx.solvers(robot)
    p = np.asarray(pose, dtype=float)
    out: dict[str, Any] = {"pose": p}
    out["thesis"] = s.thesis.solve(p)
    out["thesis_pi"] = s.thesis_pi.solve(p)
    out["consistent"] = s.consistent.solve(p)
    out["straight"] = s.straight.solve(p)
    out["scipy"] = thesis_ipk(s.scipy, p, allocator="lp", guess=GUESS_STRAIGHT_FORCE)
    out["Le"] = np.asarray(out["straight"].lengths_m, dtype=float)
    out["settle"] = {}
    out["plant_status"] = {}
    out["error_mm"] = {}
    for m in ("thesis", "consistent", "straight"):
        q, status = _settle(ctx, robot, out[m].lengths_m)
        out["settle"][m] = q
        out["plant_status"][m] = status
        out["error_mm"][m] = float(np.linalg.norm(q - p) * 1e3)
    if ctx.on_pose is not None:
        ctx.on_pose()
    return out


def _cable_rows(ev: dict[str, Any], extra: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per cable of an :func:`evaluate_pose` result, prefixed by ``extra`` columns."""
    rows = []
    p = ev["pose"]
    le = ev["Le"]
    th, cs, sp, tpi = ev["thesis"], ev["consistent"], ev["scipy"], ev["thesis_pi"]
    for i in range(len(le)):
        lt = float(th.lengths_m[i])
        lc = float(cs.lengths_m[i])
        row = dict(extra)
        row.update(
            x_m=p[0], y_m=p[1], z_m=p[2], cable=i + 1, Le_m=float(le[i]),
            thesis_L_m=lt, thesis_D_mm=(lt - le[i]) * 1e3, thesis_ER_percent=(lt - le[i]) / lt * 100.0,
            thesis_T_N=float(th.tensions_N[i]), thesis_iterations=int(th.iterations[i]),
            thesis_converged=bool(th.converged),
            thesis_pi_L_m=float(tpi.lengths_m[i]), thesis_pi_T_N=float(tpi.tensions_N[i]),
            scipy_thesis_L_m=float(sp.lengths_m[i]), scipy_thesis_T_N=float(sp.tensions_N[i]),
            scipy_thesis_nfev=sp.cables[i].nfev if sp.cables else -1,
            scipy_thesis_converged=bool(sp.cables[i].converged) if sp.cables else False,
            consistent_L_m=lc, consistent_D_mm=(lc - le[i]) * 1e3, consistent_ER_percent=(lc - le[i]) / lc * 100.0,
            consistent_T_N=float(cs.tensions_N[i]), consistent_iterations=int(cs.iterations[i]),
            consistent_converged=bool(cs.converged),
        )
        for m in ("thesis", "consistent", "straight"):
            q = ev["settle"][m]
            row[f"{m}_settles_x_m"], row[f"{m}_settles_y_m"], row[f"{m}_settles_z_m"] = (float(v) for v in q)
            row[f"{m}_pose_error_mm"] = ev["error_mm"][m]
            row[f"{m}_plant_status"] = ev["plant_status"][m]
        rows.append(row)
    return rows


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write rows (dicts with the same keys) as CSV; floats with enough digits to check 0.1 mm."""
    path.parent.mkdir(parents=True, exist_ok=True)
    keys: list[str] = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in r.items()})


def _figure(nrows: int, ncols: int, title: str, size=(11.0, 7.5)):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(nrows, ncols, figsize=size, squeeze=False)
    fig.suptitle(title)
    return fig, axes


def _save(fig, path: Path, dpi: int = 110) -> None:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def _per_cable(rows: list[dict[str, Any]], key: str, where: Callable[[dict[str, Any]], bool], n: int) -> list[list[float]]:
    """Per cable, the values of ``key`` in the rows selected; NaN (a gap in the plot) where the method
    the key belongs to did not converge (the thesis equations have no root when the tower tension
    cannot carry the cable's own weight)."""
    out: list[list[float]] = [[] for _ in range(n)]
    method = key.split("_")[0]
    for r in rows:
        if where(r):
            ok = r.get(f"{method}_converged", True)
            out[r["cable"] - 1].append(r[key] if ok else math.nan)
    return out


def _pose_errors(rows: list[dict[str, Any]], where: Callable[[dict[str, Any]], bool]) -> dict[str, list[float]]:
    """Per method, the pose error at each distinct (variant, pose): one value per cable-1 row."""
    out: dict[str, list[float]] = {m: [] for m in ("thesis", "consistent", "straight")}
    for r in rows:
        if r["cable"] == 1 and where(r):
            for m in out:
                out[m].append(r[f"{m}_pose_error_mm"])
    return out


_METHOD_STYLE = {"thesis": ("tab:red", "thesis method"), "consistent": ("tab:blue", "consistent catenary"),
                 "straight": ("tab:gray", "straight line")}


# --- the studies -----------------------------------------------------------------------------------


def study_snapshot(ctx: StudyContext) -> StudyResult:
    """Tables 3-4, Figures 12-14: the five snapshot poses; L, D, ER, LP and PI tensions per cable."""
    rows: list[dict[str, Any]] = []
    for k, pose in enumerate(SNAPSHOT_POSES, start=1):
        rows += _cable_rows(evaluate_pose(ctx, ctx.robot, pose), {"pose_index": k})
    n = ctx.robot.n_cables
    fig, ax = _figure(2, 2, "Snapshot poses (thesis Tables 3-4, Figures 12-14)")
    idx = np.arange(1, len(SNAPSHOT_POSES) + 1)
    width = 0.8 / n
    for c in range(n):
        sel = [r for r in rows if r["cable"] == c + 1]
        ax[0][0].bar(idx + (c - (n - 1) / 2) * width, [r["thesis_D_mm"] for r in sel], width, label=f"cable {c + 1}")
        ax[0][1].bar(idx + (c - (n - 1) / 2) * width, [r["consistent_D_mm"] for r in sel], width, label=f"cable {c + 1}")
        ax[1][0].bar(idx + (c - (n - 1) / 2) * width, [r["thesis_T_N"] for r in sel], width, label=f"cable {c + 1}")
    ax[0][0].set(title="thesis method: D = L - Le", xlabel="snapshot pose", ylabel="D (mm)")
    ax[0][1].set(title="consistent catenary: D = L - Le", xlabel="snapshot pose", ylabel="D (mm)")
    ax[1][0].set(title="thesis LP tensions", xlabel="snapshot pose", ylabel="T (N)")
    errs = _pose_errors(rows, lambda r: True)
    for j, m in enumerate(("thesis", "straight", "consistent")):
        color, label = _METHOD_STYLE[m]
        ax[1][1].bar(idx + (j - 1) * 0.27, np.maximum(errs[m], 1e-3), 0.27, color=color, label=label)
    ax[1][1].set(title="where the plant settles: pose error", xlabel="snapshot pose", ylabel="error (mm; < 0.001 drawn at 0.001)", yscale="log")
    for a in ax.flat:
        a.legend(fontsize=7)
        a.set_xticks(idx)
    return StudyResult("snapshot", rows, summary=_error_summary(rows), figure=fig)


def study_trajectory(ctx: StudyContext) -> StudyResult:
    """Figures 16-21: the 25 poses of the harvesting trajectory."""
    rows: list[dict[str, Any]] = []
    for k, pose in enumerate(TRAJECTORY_POSES, start=1):
        rows += _cable_rows(evaluate_pose(ctx, ctx.robot, pose), {"pose_index": k})
    n = ctx.robot.n_cables
    fig, ax = _figure(2, 2, "Harvesting trajectory, 25 poses (thesis Figures 16-21)")
    idx = list(range(1, len(TRAJECTORY_POSES) + 1))
    for c in range(n):
        ax[0][0].plot(idx, _per_cable(rows, "thesis_D_mm", lambda r: True, n)[c], "o-", label=f"thesis, cable {c + 1}")
        ax[0][1].plot(idx, _per_cable(rows, "consistent_D_mm", lambda r: True, n)[c], "s-", label=f"consistent, cable {c + 1}")
        ax[1][0].plot(idx, _per_cable(rows, "thesis_T_N", lambda r: True, n)[c], "o-", label=f"thesis LP, cable {c + 1}")
        ax[1][0].plot(idx, _per_cable(rows, "consistent_T_N", lambda r: True, n)[c], "s--", label=f"consistent, cable {c + 1}")
    ax[0][0].set(title="thesis method: D", xlabel="pose", ylabel="D (mm)")
    ax[0][1].set(title="consistent catenary: D", xlabel="pose", ylabel="D (mm)")
    ax[1][0].set(title="tensions (consistent: at the tower)", xlabel="pose", ylabel="T (N)")
    _plot_errors(ax[1][1], idx, _pose_errors(rows, lambda r: True), "pose")
    for a in ax.flat:
        a.legend(fontsize=6)
    res = StudyResult("trajectory", rows, summary=_error_summary(rows), figure=fig)
    return res


def _plot_errors(a, xs, errs: dict[str, list[float]], xlabel: str) -> None:
    for m in ("thesis", "straight", "consistent"):
        color, label = _METHOD_STYLE[m]
        a.plot(xs, np.maximum(errs[m], 1e-3), "o-", color=color, label=label)
    a.set(title="where the plant settles: pose error", xlabel=xlabel, ylabel="error (mm; < 0.001 drawn at 0.001)", yscale="log")


def _error_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for m in ("thesis", "consistent", "straight"):
        e = np.array([r[f"{m}_pose_error_mm"] for r in rows if r["cable"] == 1], dtype=float)
        e = e[np.isfinite(e)]
        out[f"{m}_pose_error_mm"] = {"median": float(np.median(e)) if e.size else None,
                                     "max": float(e.max()) if e.size else None}
    return out


def _variation(ctx: StudyContext, name: str, title: str, param: str, unit: str,
               values: Iterable[float], overrides: Callable[[float], list[str]],
               poses: Sequence[Sequence[float]] = VARIATION_POSES) -> StudyResult:
    """A parameter study: for each value, the robot with ``overrides(value)`` at each pose."""
    rows: list[dict[str, Any]] = []
    values = list(values)
    for v in values:
        robot = ctx.robot.with_overrides(overrides(v))
        for k, pose in enumerate(poses, start=1):
            rows += _cable_rows(evaluate_pose(ctx, robot, pose), {param: v, "pose_index": k})
    n = ctx.robot.n_cables
    fig, ax = _figure(len(poses), 3, title, size=(14.0, 4.2 * len(poses)))
    for k, pose in enumerate(poses, start=1):
        sel = lambda r, k=k: r["pose_index"] == k  # noqa: E731
        th = _per_cable(rows, "thesis_D_mm", sel, n)
        cs = _per_cable(rows, "consistent_D_mm", sel, n)
        for c in range(n):
            ax[k - 1][0].plot(values, th[c], "o-", label=f"thesis, cable {c + 1}")
            ax[k - 1][0].plot(values, cs[c], "s--", label=f"consistent, cable {c + 1}")
        ax[k - 1][0].set(title=f"D = L - Le at {tuple(pose)}", xlabel=f"{param} ({unit})", ylabel="D (mm)")
        tt = _per_cable(rows, "thesis_T_N", sel, n)
        ct = _per_cable(rows, "consistent_T_N", sel, n)
        for c in range(n):
            ax[k - 1][1].plot(values, tt[c], "o-", label=f"thesis LP, cable {c + 1}")
            ax[k - 1][1].plot(values, ct[c], "s--", label=f"consistent, cable {c + 1}")
        ax[k - 1][1].set(title=f"tensions at {tuple(pose)}", xlabel=f"{param} ({unit})", ylabel="T (N)")
        _plot_errors(ax[k - 1][2], values, _pose_errors(rows, sel), f"{param} ({unit})")
        for a in ax[k - 1]:
            a.legend(fontsize=6)
    res = StudyResult(name, rows, summary=_error_summary(rows), figure=fig)
    return res


def _grid(lo: float, hi: float, n_full: int, quick: bool) -> list[float]:
    return [float(v) for v in np.linspace(lo, hi, 3 if quick else n_full)]


def study_diameter(ctx: StudyContext) -> StudyResult:
    """Figures 22-23: cable diameter 5-30 mm at the nominal pose and at (8, -5, 2)."""
    return _variation(ctx, "diameter", "Cable diameter (thesis Figures 22-23)", "diameter_mm", "mm",
                      _grid(5.0, 30.0, 11, ctx.quick), lambda v: [f"cable.diameter_m={v / 1e3!r}"])


def study_density(ctx: StudyContext) -> StudyResult:
    """Figures 24-25: cable density 1000-8000 kg/m^3 at the nominal pose and at (8, -5, 2)."""
    return _variation(ctx, "density", "Cable density (thesis Figures 24-25)", "density_kg_m3", "kg/m^3",
                      _grid(1000.0, 8000.0, 8, ctx.quick), lambda v: [f"cable.density_kg_m3={v!r}"])


def study_mass(ctx: StudyContext) -> StudyResult:
    """Figures 26-27: end-effector mass 100-500 kg; Tmin follows m g as in the thesis."""
    g = ctx.robot.gravity
    return _variation(ctx, "mass", "End-effector mass (thesis Figures 26-27; Tmin = m g)", "mass_kg", "kg",
                      _grid(100.0, 500.0, 9, ctx.quick),
                      lambda v: [f"effector.mass_kg={v!r}", f"tension.min_N={v * g!r}",
                                 f"tension.slack_N={min(1500.0, 0.5 * v * g)!r}"])  # slack below Tmin


def _pond(ctx: StudyContext) -> tuple[float, float, float, float]:
    """(PL, PW, dx, dy) of the robot: the anchors' rectangle minus the tower offsets of the thesis."""
    a = np.array(ctx.robot.anchors)
    half_x, half_y = float(np.abs(a[:, 0]).max()), float(np.abs(a[:, 1]).max())
    dx = dy = 6.1  # the thesis' tower offsets from the pond edge, kept while the pond changes
    return 2 * (half_x - dx), 2 * (half_y - dy), dx, dy


def _anchor_overrides(ctx: StudyContext, pl: float, pw: float, dx: float, dy: float) -> list[str]:
    out = []
    for i, a in enumerate(ctx.robot.anchors, start=1):
        sx, sy = math.copysign(1.0, a[0]), math.copysign(1.0, a[1])
        out.append(f"winch.{i}.anchor_m=[{sx * (pl / 2 + dx)!r}, {sy * (pw / 2 + dy)!r}, {a[2]!r}]")
    return out


def _ws_overrides(pl: float, pw: float) -> list[str]:
    return [f"workspace.x_m=[{-pl / 2!r}, {pl / 2!r}]", f"workspace.y_m=[{-pw / 2!r}, {pw / 2!r}]"]


def study_area(ctx: StudyContext) -> StudyResult:
    """Figure 28: pond area from 0.5 to 2 times the thesis' 4045 m^2 at the thesis' length/width ratio."""
    pl0, pw0, dx, dy = _pond(ctx)
    ratio, area0 = pl0 / pw0, pl0 * pw0

    def ov(area: float) -> list[str]:
        pw = math.sqrt(area / ratio)
        return _anchor_overrides(ctx, ratio * pw, pw, dx, dy) + _ws_overrides(ratio * pw, pw)

    return _variation(ctx, "area", f"Pond area at PL/PW = {ratio:.3f} (thesis Figure 28)", "area_m2", "m^2",
                      _grid(0.5 * area0, 2.0 * area0, 7, ctx.quick), ov)


def study_aspect(ctx: StudyContext) -> StudyResult:
    """Figure 29: pond length/width ratio from 1 to 4 at the thesis' constant area."""
    pl0, pw0, dx, dy = _pond(ctx)
    area0 = pl0 * pw0

    def ov(r: float) -> list[str]:
        pw = math.sqrt(area0 / r)
        return _anchor_overrides(ctx, r * pw, pw, dx, dy) + _ws_overrides(r * pw, pw)

    return _variation(ctx, "aspect", f"Pond PL/PW at constant area {area0:.0f} m^2 (thesis Figure 29)", "PL_over_PW",
                      "-", _grid(1.0, 4.0, 7, ctx.quick), ov)


def study_materials(ctx: StudyContext) -> StudyResult:
    """Table 8: steel, polythene, Kevlar cables (density only; same diameter) at the snapshot poses."""
    rows: list[dict[str, Any]] = []
    for name, rho in MATERIALS:
        robot = ctx.robot.with_overrides([f"cable.density_kg_m3={rho!r}"])
        for k, pose in enumerate(SNAPSHOT_POSES, start=1):
            rows += _cable_rows(evaluate_pose(ctx, robot, pose), {"material": name, "density_kg_m3": rho, "pose_index": k})
    fig, ax = _figure(1, 3, "Cable materials (thesis Table 8)", size=(15.0, 4.8))
    idx = np.arange(1, len(SNAPSHOT_POSES) + 1)
    width = 0.8 / len(MATERIALS)
    for j, (name, _) in enumerate(MATERIALS):
        sel = [r for r in rows if r["material"] == name]
        # The largest D over the cables at each pose, per material.
        th = [max(r["thesis_D_mm"] for r in sel if r["pose_index"] == k) for k in idx]
        cs = [max(r["consistent_D_mm"] for r in sel if r["pose_index"] == k) for k in idx]
        ax[0][0].bar(idx + (j - 1) * width, th, width, label=name)
        ax[0][1].bar(idx + (j - 1) * width, cs, width, label=name)
        errs = _pose_errors(sel, lambda r: True)
        ax[0][2].plot(idx, np.maximum(errs["thesis"], 1e-3), "o-", label=f"thesis, {name}")
        ax[0][2].plot(idx, np.maximum(errs["consistent"], 1e-3), "s--", label=f"consistent, {name}")
    ax[0][0].set(title="thesis method: largest D", xlabel="snapshot pose", ylabel="D (mm)")
    ax[0][1].set(title="consistent catenary: largest D", xlabel="snapshot pose", ylabel="D (mm)")
    ax[0][2].set(title="where the plant settles: pose error", xlabel="snapshot pose", ylabel="error (mm; < 0.001 drawn at 0.001)", yscale="log")
    for a in ax.flat:
        a.legend(fontsize=7)
    res = StudyResult("materials", rows, summary=_error_summary(rows), figure=fig)
    return res


def study_iterations(ctx: StudyContext) -> StudyResult:
    """Figures 30-31: iterations per cable at the snapshot poses and along the trajectory.

    Rows of group ``snapshot`` / ``trajectory`` (one per pose and cable): SciPy fsolve function
    evaluations from both initial guesses (and whether the thesis code's guess found the same
    length, within 1 mm), this project's Newton on the thesis equations, the consistent IPK cold
    (straight-line start) and, along the trajectory, warm from the previous trajectory pose (0.5 m
    away). Rows of group ``1kHz`` (one per trajectory segment and cable): the consistent IPK as the
    controller runs it -- allocate + finish warm from the previous cycle, a further round only while
    the residual exceeds the loop's tolerance (:func:`controller.offline.bench.loop_ipk`) -- along the
    trajectory at 0.5 m/s sampled at 1 kHz: mean and max iterations per cable per cycle.
    """
    from controller.offline.bench import loop_rounds, loop_ipk, sample_path

    s = ctx.solvers()
    rows: list[dict[str, Any]] = []
    for group, poses in (("snapshot", SNAPSHOT_POSES), ("trajectory", TRAJECTORY_POSES)):
        warm = None
        for k, pose in enumerate(poses, start=1):
            p = np.asarray(pose, dtype=float)
            fs_good = thesis_ipk(s.scipy, p, guess=GUESS_STRAIGHT_FORCE)
            fs_code = thesis_ipk(s.scipy, p, guess=GUESS_THESIS_CODE)
            th = s.thesis.solve(p)
            cold = s.consistent.solve(p)
            hot = s.consistent.solve(p, warm=warm) if warm is not None else None
            warm = hot or cold if group == "trajectory" else None
            for i in range(s.model.n):
                rows.append({
                    "group": group, "pose_index": k, "x_m": p[0], "y_m": p[1], "z_m": p[2], "cable": i + 1,
                    "fsolve_nfev_straight_force_guess": fs_good.cables[i].nfev,
                    "fsolve_nfev_thesis_code_guess": fs_code.cables[i].nfev,
                    "fsolve_thesis_code_guess_same_length": bool(
                        abs(fs_code.cables[i].length_m - fs_good.cables[i].length_m) < 1e-3),
                    "thesis_newton_iterations": int(th.iterations[i]),
                    "consistent_cold_iterations": int(cold.iterations[i]),
                    "consistent_warm_iterations": int(hot.iterations[i]) if hot is not None else -1,
                    "cycles": 1,
                })
    # At 1 kHz along the trajectory (the quick mode covers its first 2 s).
    path = sample_path(TRAJECTORY_POSES, 0.5, 1e-3)
    if ctx.quick:
        path = path[:2000]
    seg_len = 0.5 / (0.5 * 1e-3)  # samples per 0.5 m segment
    ipk = s.consistent
    cap, tol, stol = loop_rounds()
    prev = ipk.solve(path[0])
    its = np.zeros((len(path) - 1, s.model.n), dtype=np.int64)
    resid = 0.0
    for k in range(1, len(path)):
        prev = loop_ipk(ipk, path[k], prev, cap, tol, stol)
        its[k - 1] = prev.iterations
        resid = max(resid, prev.equilibrium_residual_N)
    seg = (np.arange(1, len(path)) - 1) // int(seg_len)
    for j in np.unique(seg):
        sel = its[seg == j]
        for i in range(s.model.n):
            rows.append({"group": "1kHz", "pose_index": int(j) + 1, "x_m": path[int(j * seg_len)][0],
                         "y_m": path[int(j * seg_len)][1], "z_m": path[int(j * seg_len)][2], "cable": i + 1,
                         "consistent_1kHz_iterations_mean": float(sel[:, i].mean()),
                         "consistent_1kHz_iterations_max": int(sel[:, i].max()), "cycles": int(len(sel))})
    fig, ax = _figure(1, 3, "Iterations per cable (thesis Figures 30-31)", size=(18.0, 5.0))
    for j, group in enumerate(("snapshot", "trajectory")):
        sel = [r for r in rows if r["group"] == group]
        x = np.array([r["pose_index"] + (r["cable"] - 2.5) * 0.18 for r in sel])
        for key, mk, lab in (("fsolve_nfev_straight_force_guess", "o", "SciPy fsolve (function evaluations)"),
                             ("thesis_newton_iterations", "^", "thesis equations, project Newton"),
                             ("consistent_cold_iterations", "s", "consistent, cold"),
                             ("consistent_warm_iterations", "x", "consistent, warm from previous pose (0.5 m)")):
            y = np.array([r[key] for r in sel], dtype=float)
            ok = y >= 0
            if ok.any():
                ax[0][j].plot(x[ok], y[ok], mk, label=lab, ms=4)
        ax[0][j].axhspan(14, 40 if group == "snapshot" else 23, color="tab:red", alpha=0.12,
                         label="thesis' fsolve iterations (14-40 / 14-23)")
        ax[0][j].set(title=f"{group} poses", xlabel="pose (cables 1-4 side by side)", ylabel="iterations per cable")
        ax[0][j].legend(fontsize=7)
    sel = [r for r in rows if r["group"] == "1kHz"]
    for i in range(s.model.n):
        xs = [r["pose_index"] for r in sel if r["cable"] == i + 1]
        ax[0][2].plot(xs, [r["consistent_1kHz_iterations_max"] for r in sel if r["cable"] == i + 1], "v-",
                      label=f"max, cable {i + 1}")
        ax[0][2].plot(xs, [r["consistent_1kHz_iterations_mean"] for r in sel if r["cable"] == i + 1], ".--",
                      label=f"mean, cable {i + 1}")
    ax[0][2].axhspan(14, 23, color="tab:red", alpha=0.12, label="thesis' fsolve iterations (trajectory)")
    ax[0][2].set(title="consistent IPK in the 1 kHz loop (0.5 m/s, warm)", xlabel="trajectory segment",
                 ylabel="iterations per cable per cycle", ylim=(0, 25))
    ax[0][2].legend(fontsize=7)
    summary: dict[str, Any] = {}
    for key in ("fsolve_nfev_straight_force_guess", "thesis_newton_iterations", "consistent_cold_iterations",
                "consistent_warm_iterations"):
        v = np.array([r[key] for r in rows if key in r and r[key] >= 0], dtype=float)
        summary[key] = {"mean": float(v.mean()), "max": int(v.max())}
    summary["consistent_1kHz_iterations"] = {"mean": float(its.mean()), "max": int(its.max()),
                                             "cycles": int(len(its)), "max_equilibrium_residual_N": resid}
    return StudyResult("iterations", rows, summary=summary, figure=fig)


_REGISTRY: dict[str, Callable[[StudyContext], StudyResult]] = {
    "snapshot": study_snapshot, "trajectory": study_trajectory, "diameter": study_diameter,
    "density": study_density, "mass": study_mass, "area": study_area, "aspect": study_aspect,
    "materials": study_materials, "iterations": study_iterations,
    "remaining-workspace": lambda ctx: _remaining_workspace(ctx),
}


def _remaining_workspace(ctx: StudyContext) -> StudyResult:
    from controller.offline.remaining_workspace import study_remaining_workspace

    return study_remaining_workspace(ctx)


def run_study(name: str, ctx: StudyContext, out_dir: str | os.PathLike) -> StudyResult:
    """Run one study and write ``OUT/NAME.csv`` and ``OUT/NAME.png``. Unknown names: InputError."""
    if name not in _REGISTRY:
        raise InputError(f"unknown study {name!r}; expected one of {', '.join(STUDIES)} or all")
    res = _REGISTRY[name](ctx)
    out = Path(out_dir)
    res.csv_path = out / f"{name}.csv"
    res.png_path = out / f"{name}.png"
    write_csv(res.csv_path, res.rows)
    _save(res.figure, res.png_path, dpi=60 if ctx.quick else 110)
    res.figure = None
    return res
