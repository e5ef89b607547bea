"""The break-safe region of a robot: where a break of any cable can be caught (issue 25), from a map.

The map is the CSV of `cablebot study break-safe` (controller/commands/break_safe_study.py): per node
of a grid (x, y at each height z, m, frame {A}) and cable, whether some motion of the remaining winches
within the drives' limits catches the platform. A node is *break-safe* when a break of every cable is
caught there at the description's own winch speed (``[drive] max_speed_m_s``; rows tried with faster
winches do not count).

A pose between nodes is judged by the nodes around it, conservatively: break-safe only when every
corner of its grid cell at both bracketing heights is (up to 8 nodes; on a node or a grid line, fewer).
A pose outside the map's extent (beyond its outermost nodes, or more than ``Z_TOLERANCE_M`` above or
below its heights) is not break-safe: nothing is known there.

The description names the map (``[safety] break_safe_map``, a path relative to the description's
file) and whether a path must stay in the region (``[safety] require_break_safe``): then `cablebot
run` and `cablebot serve` refuse a path with a sample outside it, naming the waypoint; otherwise the
run's summary reports the path's unsafe share (``break_safety``). Planning side only: the pose check
runs before a motion starts, never on a cycle.

A map holds for the robot it was made for. The study writes beside the CSV (``<name>.json``, its
summary) what it was made for (:func:`made_for`: the towers, the rope, the platform's mass, the
tension band, the drives' limits: what the search's reduced model and limits read). A map whose robot
differs from the description's, or that has no such record, is *stale*: a description that requires
the region refuses it (InputError naming the first quantity that differs), and one that does not
reports the share with the reason (``break_safety.stale``).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import InputError

Z_TOLERANCE_M = 0.25   # how far above or below the map's heights a pose is still judged by them
_EPS = 1e-9


class BreakSafeRegion:
    """A break-safe map loaded for one robot (module docstring). :meth:`why` per pose."""

    def __init__(self, path: str, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, safe: np.ndarray,
                 uncaught: dict[tuple[int, int, int], list[int]], v_max: float) -> None:
        self.path = path
        self.xs, self.ys, self.zs = xs, ys, zs      # the grid's node coordinates, sorted (m)
        self.safe = safe                            # (nz, ny, nx) bool
        self.uncaught = uncaught                    # node index -> cables whose break is not caught there
        self.v_max = v_max
        self.stale: str | None = None               # why the map may not be this robot's (made_for)

    @classmethod
    def load(cls, path: str | Path, robot: Any, v_max: float | None = None) -> "BreakSafeRegion":
        """The map at ``path`` (a break_safe.csv) for ``robot`` (its cables, its drives' speed limit, or
        winches of ``v_max`` m/s: the study's what-if)."""
        return cls.from_rows(cls.read(path), str(path), robot, v_max)

    @staticmethod
    def read(path: str | Path) -> list[dict[str, str]]:
        """A map's rows as text (InputError naming the file when it cannot be read)."""
        try:
            with open(path, newline="") as f:
                return list(csv.DictReader(f))
        except OSError as exc:
            raise InputError(f"safety.break_safe_map: cannot read {path}: {exc.strerror or exc}") from None

    @classmethod
    def from_rows(cls, rows: list[dict[str, str]], path: str, robot: Any,
                  v_max: float | None = None) -> "BreakSafeRegion":
        """The region of a map's rows (:meth:`read`) at winches of ``v_max`` m/s (default: the robot's)."""
        n = len(robot.node_ids)
        if v_max is None:
            v_max = float(robot.raw.get("drive", {}).get("max_speed_m_s", 1.0))
        caught: dict[tuple[float, float, float], set[int]] = {}
        try:
            for r in rows:
                k = (float(r["x_m"]), float(r["y_m"]), float(r["z_m"]))
                caught.setdefault(k, set())
                if r["catchable"] == "True" and float(r["v_max_m_s"]) <= v_max * (1 + 1e-9):
                    caught[k].add(int(r["cable"]))
        except (KeyError, ValueError) as exc:
            raise InputError(f"safety.break_safe_map: {path} is not a break-safe map (cablebot study "
                             f"break-safe's CSV): {type(exc).__name__} {exc}") from None
        if not caught:
            raise InputError(f"safety.break_safe_map: {path} has no rows")
        xs = np.unique([k[0] for k in caught])
        ys = np.unique([k[1] for k in caught])
        zs = np.unique([k[2] for k in caught])
        safe = np.zeros((zs.size, ys.size, xs.size), dtype=bool)
        uncaught: dict[tuple[int, int, int], list[int]] = {}
        for iz, z in enumerate(zs):
            for iy, y in enumerate(ys):
                for ix, x in enumerate(xs):
                    c = caught.get((float(x), float(y), float(z)))
                    missing = list(range(1, n + 1)) if c is None else [i for i in range(1, n + 1) if i not in c]
                    safe[iz, iy, ix] = not missing
                    if missing:
                        uncaught[(iz, iy, ix)] = missing
        return cls(path, xs, ys, zs, safe, uncaught, v_max)

    @staticmethod
    def _bracket(grid: np.ndarray, v: float, tol: float) -> list[int] | None:
        """The indices of the grid values around v (one when v is on a value), None outside."""
        if v < grid[0] - tol or v > grid[-1] + tol:
            return None
        if v <= grid[0]:
            return [0]
        if v >= grid[-1]:
            return [grid.size - 1]
        j = int(np.searchsorted(grid, v))
        if abs(grid[j] - v) <= _EPS:
            return [j]
        if abs(grid[j - 1] - v) <= _EPS:
            return [j - 1]
        return [j - 1, j]

    def why(self, pose) -> str | None:
        """Why a break at ``pose`` (m, {A}) is not known to be caught, or None when it is."""
        x, y, z = (float(v) for v in pose[:3])
        bx = self._bracket(self.xs, x, _EPS)
        by = self._bracket(self.ys, y, _EPS)
        bz = self._bracket(self.zs, z, Z_TOLERANCE_M)
        if bx is None or by is None or bz is None:
            return (f"outside the break-safe map {Path(self.path).name} (x {self.xs[0]:g}..{self.xs[-1]:g}, "
                    f"y {self.ys[0]:g}..{self.ys[-1]:g}, z {self.zs[0]:g}..{self.zs[-1]:g} m)")
        for iz in bz:
            for iy in by:
                for ix in bx:
                    if not self.safe[iz, iy, ix]:
                        cables = self.uncaught[(iz, iy, ix)]
                        return (f"not break-safe: a break of cable{'s' if len(cables) > 1 else ''} "
                                f"{', '.join(map(str, cables))} at the map's node ({self.xs[ix]:g}, {self.ys[iy]:g}, "
                                f"{self.zs[iz]:g}) m cannot be caught at {self.v_max:g} m/s")
        return None

    def pose_check(self):
        """:meth:`why` as a PoseCheck (controller/loop/trajectory.py)."""
        return self.why

    def path_share(self, traj: Any, step_m: float = 0.25) -> dict[str, Any]:
        """The path's samples (every ``step_m`` and every waypoint) outside the region: their share, and
        the first one's label and reason."""
        n = bad = 0
        first: str | None = None
        for pose, label in traj.samples(step_m):
            n += 1
            w = self.why(np.asarray(pose, dtype=float))
            if w:
                bad += 1
                if first is None:
                    first = f"{label}: {w}"
        return {"map": self.path, "samples": n, "unsafe_samples": bad,
                "unsafe_share": (bad / n) if n else math.nan, "first_unsafe": first, "stale": self.stale}


def made_for(robot: Any) -> dict[str, Any]:
    """What a break-safe map of ``robot`` depends on (the quantities of the reduced model and the
    search's limits: controller/offline/break_safety.py), rounded to 6 significant digits, and their
    fingerprint (sha256 of their canonical JSON, 16 hex digits)."""
    from controller.mechanics.model import RobotModel

    m = RobotModel.from_description(robot)
    d = robot.raw.get("drive", {})

    def r(v: float) -> float | str:
        v = float(v)
        return float(f"{v:.6g}") if math.isfinite(v) else str(v)

    q = {"anchors_m": [[r(v) for v in a] for a in m.anchors], "rope_weight_N_m": r(m.w), "rope_EA_N": r(m.EA),
         "mass_kg": r(m.mass), "g_m_s2": r(m.g), "external_force_N": [r(v) for v in m.external_force],
         "tension_min_N": r(m.Tmin), "tension_max_N": r(m.Tmax), "ground_z_m": r(m.ground_z),
         "drive.max_speed_m_s": r(d.get("max_speed_m_s", 1.0)), "drive.max_accel_m_s2": r(d.get("max_accel_m_s2", 2.0))}
    text = json.dumps(q, sort_keys=True, separators=(",", ":"))
    return {"fingerprint": hashlib.sha256(text.encode()).hexdigest()[:16], "quantities": q}


def staleness(path: str | Path, robot: Any) -> str | None:
    """Why the map at ``path`` may not hold for ``robot`` (its record ``<name>.json`` missing, or made
    for another robot: the first quantity that differs), or None when it was made for this one."""
    side = Path(path).with_suffix(".json")
    try:
        rec = json.loads(side.read_text()).get("made_for")
    except (OSError, ValueError, AttributeError):
        rec = None
    if not isinstance(rec, dict) or "fingerprint" not in rec:
        return f"no record of the robot it was made for ({side.name}, written by cablebot study break-safe)"
    now = made_for(robot)
    if rec["fingerprint"] == now["fingerprint"]:
        return None
    theirs = rec.get("quantities", {}) or {}
    for k, v in now["quantities"].items():
        if theirs.get(k) != v:
            return f"made for another robot: its {k} {theirs.get(k)} against the description's {v}"
    return "made for another robot (its fingerprint differs)"


def resolve_map(name: str, robot: Any) -> Path:
    """A map named in the description: a bare file name packaged beside the robot descriptions
    (protocol/robots/), else a path relative to the description's file (or absolute)."""
    from importlib import resources

    packaged = resources.files("protocol").joinpath("robots", name)
    if "/" not in name and packaged.is_file():
        return Path(str(packaged))
    p = Path(name)
    src = str(getattr(robot, "source", ""))
    if not p.is_absolute() and src and not src.startswith("("):
        p = Path(src).parent / p
    return p


def from_description(robot: Any) -> BreakSafeRegion | None:
    """The region the description names (``[safety] break_safe_map``), or None when it names none."""
    name = str(robot.section("safety").get("break_safe_map") or "")
    if not name:
        return None
    path = resolve_map(name, robot)
    region = BreakSafeRegion.load(path, robot)
    region.stale = staleness(path, robot)
    return region


def refuse_stale(region: BreakSafeRegion) -> None:
    """A required region must be this robot's: InputError naming why the map may not be (staleness)."""
    if region.stale:
        raise InputError(f"safety.require_break_safe: the break-safe map {Path(region.path).name} is stale, "
                         f"{region.stale}: make it anew with `cablebot study break-safe`")


def combined_check(pose_check: Any, region: BreakSafeRegion | None, required: bool):
    """``pose_check`` with the region's check after it when ``required`` (a pose is infeasible when it
    leaves the break-safe region), else ``pose_check`` itself."""
    if region is None or not required:
        return pose_check
    refuse_stale(region)

    def check(pose: np.ndarray) -> str | None:
        return pose_check(pose) or region.why(pose)

    return check
