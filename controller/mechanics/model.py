"""The constant robot model the mechanics work on (Pinocchio-style: built once, never changed).

Everything is in SI units and frame {A} (origin at the centre of the pond surface, z up, gravity
along -z). Solvers keep their own preallocated workspaces; this object only holds constants.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from protocol.robot import RobotDescription


@dataclass(frozen=True)
class RobotModel:
    """Constant model of a point-mass cable robot with sagging cables.

    anchors: (n, 3) cable drawing points (tower tops) in {A}, m, in the thesis' cable order.
    w: cable weight per metre, N/m. EA: axial stiffness, N (``math.inf`` = inextensible).
    mass: end-effector mass, kg. g: gravitational acceleration, m/s^2 (positive).
    external_force: force on the end-effector besides gravity, N, {A}.
    Tmin, Tmax: bounds on the largest tension along each cable, N (Tmax may be inf).
    """

    anchors: np.ndarray
    w: float
    EA: float
    mass: float
    g: float
    external_force: tuple[float, float, float]
    Tmin: float
    Tmax: float
    linear_density: float = 0.0
    workspace: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None
    ground_z: float = -math.inf

    @property
    def n(self) -> int:
        """Number of cables."""
        return int(self.anchors.shape[0])

    @property
    def wrench_target(self) -> tuple[float, float, float]:
        """b of the equilibrium sum_i f_i = b that the cables must supply: -F - m g_vec, N."""
        fx, fy, fz = self.external_force
        return (-fx, -fy, self.mass * self.g - fz)

    @property
    def weight(self) -> float:
        """m g, N."""
        return self.mass * self.g

    @classmethod
    def from_description(cls, robot: RobotDescription) -> "RobotModel":
        anchors = np.array(robot.anchors, dtype=float)
        anchors.setflags(write=False)
        ws = robot.raw.get("workspace", {})
        box = None
        if all(k in ws for k in ("x_m", "y_m", "z_m")):
            box = tuple((float(ws[k][0]), float(ws[k][1])) for k in ("x_m", "y_m", "z_m"))
        return cls(
            anchors=anchors,
            w=robot.cable_weight,
            EA=robot.axial_stiffness,
            mass=robot.mass,
            g=robot.gravity,
            external_force=tuple(float(v) for v in robot.external_force),  # type: ignore[arg-type]
            Tmin=robot.tension_min,
            Tmax=robot.tension_max,
            linear_density=robot.linear_density,
            workspace=box,  # type: ignore[arg-type]
            ground_z=float(ws.get("ground_z_m", -math.inf)),
        )

    def replace(self, **changes) -> "RobotModel":
        """A copy with some constants changed (e.g. ``w=...``, ``EA=math.inf``) for studies and tests."""
        return dataclasses.replace(self, **changes)

    def pose_problem(self, pose) -> str | None:
        """Why a pose is outside the geometric workspace (None if inside).

        The end-effector must lie below every anchor and strictly inside the anchors' horizontal
        convex hull (otherwise no set of pulling cables can hold it).
        """
        x, y, z = (float(v) for v in pose)
        if not all(math.isfinite(v) for v in (x, y, z)):
            return f"pose ({x}, {y}, {z}) is not finite"
        zmin = float(self.anchors[:, 2].min())
        if not z < zmin:
            return f"pose z = {z} m is not below the lowest anchor ({zmin} m)"
        if z <= self.ground_z:
            return f"pose z = {z} m is at or below the ground ({self.ground_z} m)"
        # Horizontal hull: anchors are listed around the rectangle; test every edge's side.
        pts = self.anchors[:, :2]
        c = pts.mean(axis=0)
        order = np.argsort(np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0]))
        ring = pts[order]
        for k in range(len(ring)):
            a, b = ring[k], ring[(k + 1) % len(ring)]
            cross = (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])
            if cross <= 1e-9:
                return f"pose ({x}, {y}, {z}) lies outside the anchors' horizontal hull"
        return None
