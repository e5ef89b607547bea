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
"""

from __future__ import annotations

import csv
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
                "unsafe_share": (bad / n) if n else math.nan, "first_unsafe": first}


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
    return BreakSafeRegion.load(resolve_map(name, robot), robot) if name else None


def combined_check(pose_check: Any, region: BreakSafeRegion | None, required: bool):
    """``pose_check`` with the region's check after it when ``required`` (a pose is infeasible when it
    leaves the break-safe region), else ``pose_check`` itself."""
    if region is None or not required:
        return pose_check

    def check(pose: np.ndarray) -> str | None:
        return pose_check(pose) or region.why(pose)

    return check
