"""Pose estimator: FPK from the measured lengths (and load-cell tensions), then a Kalman filter.

Each cycle:

1. FPK (:func:`controller.mechanics.fpk.make_fpk` of the controller's method) from the encoder lengths and the
   tower tensions, warm-started from the previous cycle's FPK pose, under an iteration cap. Its pose
   is the measurement ``z`` (frame {A}, m).
2. filterpy :class:`~filterpy.kalman.KalmanFilter` with a constant-velocity model: state
   ``[x, y, z, vx, vy, vz]`` (m, m/s), white-noise acceleration of spectral density ``q_accel``
   (m^2/s^3 per axis), measurement noise ``r_pos`` (m, standard deviation per axis).
   The normalised innovation squared ``nis = y' S^-1 y`` (chi-square with 3 degrees of freedom when
   the filter is consistent) is kept for supervision and the report.

A failed FPK (not converged, non-finite) skips the update: the filter only predicts and ``nis`` is
NaN. A ``LinAlgError`` in the update resets the covariance; P is symmetrised after every update so
round-off cannot make it indefinite (filterpy issues #62, #218, #296 are about exactly that).

The FPK's iterations, residual and convergence of every cycle are kept for the run records.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from filterpy.kalman import KalmanFilter


class PoseEstimator:
    """FPK + constant-velocity Kalman filter. All buffers are allocated here, once."""

    def __init__(self, fpk: Any, dt: float, pose0: Sequence[float], fpk_max_iter: int = 8,
                 q_accel: float = 0.5, r_pos: float = 5e-4, p0_pos: float = 0.05, p0_vel: float = 0.1,
                 ) -> None:
        self.fpk = fpk
        self.dt = float(dt)
        self.fpk_max_iter = int(fpk_max_iter)
        kf = KalmanFilter(dim_x=6, dim_z=3)
        F = np.eye(6)
        F[0, 3] = F[1, 4] = F[2, 5] = dt
        kf.F = F
        H = np.zeros((3, 6))
        H[0, 0] = H[1, 1] = H[2, 2] = 1.0
        kf.H = H
        # Discrete white-noise acceleration per axis (position, velocity coupled), blocks on the diagonal.
        q11, q12, q22 = dt**4 / 4.0, dt**3 / 2.0, dt**2
        Q = np.zeros((6, 6))
        for a in range(3):
            Q[a, a] = q11 * q_accel
            Q[a, a + 3] = Q[a + 3, a] = q12 * q_accel
            Q[a + 3, a + 3] = q22 * q_accel
        kf.Q = Q
        kf.R = np.eye(3) * r_pos**2
        self._P0 = np.diag([p0_pos**2] * 3 + [p0_vel**2] * 3)
        self.kf = kf
        self._R, self._H = kf.R, kf.H
        self._z = np.zeros((3, 1))
        self.pose = np.zeros(3)
        self.velocity = np.zeros(3)
        self.measured_pose = np.full(3, np.nan)
        self.nis = math.nan
        self.fpk_iterations = 0
        self.fpk_residual = math.nan
        self.fpk_converged = False
        self.linalg_errors = 0
        self.fpk_failures = 0
        self.fpk_status = ""
        self._warm: Any = None
        # The loop's FPK state, allocated once (None: the FPK has no warm-step method).
        self._track = fpk.new_track() if hasattr(fpk, "track") and hasattr(fpk, "new_track") else None
        self.reset(pose0)

    def reset(self, pose: Sequence[float]) -> None:
        """Restart at ``pose`` (m), at rest, with the initial covariance."""
        x = np.zeros(6)
        x[:3] = np.asarray(pose, dtype=float)
        self.kf.x = x.reshape(6, 1) if np.ndim(self.kf.x) == 2 else x
        self.kf.P = self._P0.copy()
        self.pose[:] = x[:3]
        self.velocity[:] = 0.0
        self._warm = None
        if self._track is not None:
            self._track.valid = False

    @property
    def covariance(self) -> np.ndarray:
        return self.kf.P

    def measure(self, lengths: np.ndarray, tensions: np.ndarray | None) -> bool:
        """Run the FPK only (warm-started); sets ``measured_pose``. Returns whether it converged.

        An FPK with ``track`` (the loop's warm step, :meth:`controller.mechanics.fpk.ConsistentFPK.track`) fills
        the estimator's preallocated :class:`~controller.mechanics.fpk.FPKTrack`; any other FPK is called
        through ``solve`` with the previous result as its warm start."""
        try:
            if self._track is not None:
                res = self.fpk.track(lengths, tensions, self._track, self.fpk_max_iter)
            else:
                res = self.fpk.solve(lengths, tensions=tensions, warm=self._warm, max_iter=self.fpk_max_iter)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            self.fpk_converged = False
            self.fpk_failures += 1
            self.fpk_iterations = self.fpk_max_iter
            self.fpk_residual = math.nan
            if self._track is not None:
                self._track.valid = False
            return False
        self.fpk_iterations = int(res.iterations)
        self.fpk_residual = float(res.residual)
        self.fpk_status = res.status
        p = res.pose_m
        x, y, z = float(p[0]), float(p[1]), float(p[2])
        ok = bool(res.converged) and math.isfinite(x + y + z)
        self.fpk_converged = ok
        if ok:
            mp = self.measured_pose
            mp[0], mp[1], mp[2] = x, y, z
            self._warm = res
        else:
            self.fpk_failures += 1
        return ok

    def update(self, lengths: np.ndarray, tensions: np.ndarray | None = None) -> bool:
        """One estimator cycle: FPK, predict, update. Returns whether a measurement was used."""
        ok = self.measure(lengths, tensions)
        kf = self.kf
        kf.predict()
        if ok:
            z = self._z
            mp = self.measured_pose
            z[0, 0], z[1, 0], z[2, 0] = mp[0], mp[1], mp[2]
            try:
                # z already a column of the state's shape, R and H passed: filterpy skips reshape_z.
                kf.update(z, self._R, self._H)
                y = np.ravel(kf.y)
                self.nis = float(y @ kf.SI @ y)
            except np.linalg.LinAlgError:
                self.linalg_errors += 1
                kf.P = self._P0.copy()
                self.nis = math.nan
            P = kf.P
            kf.P = 0.5 * (P + P.T)
        else:
            self.nis = math.nan
        x = np.ravel(kf.x)
        self.pose[:] = x[:3]
        self.velocity[:] = x[3:6]
        return ok
