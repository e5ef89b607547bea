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
:class:`PoseEstimator` uses the model's mass for ever (``--mass-estimation off``: today's estimator);
``mass_estimate`` is that constant.

Payload estimation (:class:`PayloadEstimator`, ``--mass-estimation on``)
------------------------------------------------------------------------

The end-effector's mass m (kg: platform + payload) is a state of the same filterpy
``KalmanFilter``, which then carries Newton's law instead of a constant-velocity model:

    state       x = [p (3, m, {A}), v (3, m/s), theta = 1/m (1/kg)]
    process     v_k+1 = v_k + dt (theta u - g e_z) + w_v,   p_k+1 = p_k + dt v_k + dt^2/2 (theta u - g e_z)
                theta_k+1 = theta_k + w_theta              (a random walk: the payload grows, or is dropped)
    input       u = sum_i f_i + F: the cables' force on the end-effector (N, {A}), from the FPK's
                catenaries at the measured lengths and tower tensions (f_i = H_i u_i + V_i e_z; the
                loop passes the tensions less k_z a_z per tower when ``tension_inertia_N_s2_m`` =
                k_z > 0, the ropes' own vertical inertia at the planned acceleration, which the
                quasi-static catenaries do not explain: cycle.py; off by default), plus
                the known external force F; the mean of this and the last cycle's (the force acting
                over the step)
    measurement z = FPK pose (3), H = [I 0 0], R = r_pos^2 I

With theta = 1/m as the state the model is linear in x for the measured u (F_k has the column
dt u for theta), so filterpy's linear filter is exact, no EKF. The mass is observed through the
motion: a platform heavier than believed falls behind theta u - g (mm within a tenth of a second
per kg), at rest and in motion alike. The inertial term is in the model: an accelerating or
oscillating platform is explained by u, so neither the 0.81 Hz vertical mode nor the planned
acceleration reads as a mass (a mass measured as u_z / g would: fed to the IPK, it is a force in
phase with the acceleration, delayed by the filter, which removes more damping from the vertical mode
than the plant has).

The FPK (the measurement) is the consistent FPK with lengths and tensions whose equilibrium rows
hold b = m_hat (g e_z + a) - F with the current mass estimate and the planned acceleration a, as
soft rows (``force_sigma_N``): the tower tensions then place the platform where it is, accelerating
or not, instead of where statics would put it (a pose error the acceleration would otherwise cause).

Guards, so that a bad load cell cannot command a wild mass (parameters: :class:`PayloadParams`, the
robot description's ``[payload]`` table):

- bounds: theta is clamped to [1/mass_max_kg, 1/mass_min_kg] after every update;
- rate limit: the mass estimate moves by at most ``mass_rate_kg_s`` x dt per cycle;
- consistency gate: with the lengths, the four tower tensions over-determine the pose (one redundant
  cell). Their residual at the FPK pose along the direction no pose change explains (the left null
  vector of dT/dp), in standard deviations of a reading, averaged over ``load_cell_window_s``
  (the ropes' dynamics make it swing both ways; a miscalibrated cell pushes it one way), is
  ``load_cell_stat``; a wrong mass or acceleration moves the pose and does not show there. When it
  exceeds ``load_cell_gate`` (6: a cell reading 20 % high shows 10-50 standard deviations, depending
  on the pose and the cell), what the mass moved since the mean was last well inside the gate is
  rolled back, and the tensions are not used this cycle and for ``load_cell_hold_s`` after: the pose is measured by the
  FPK from the lengths alone (with the held mass and the planned inertia) and the mass is held. A
  disagreement lasting ``load_cell_hold_s`` latches (``load_cells_latched``): the tensions stay out
  for the rest of the run (how much one bad cell shows depends on the pose, so along a path it
  would come and go, and a mass fed from it ran away on the dynamic plant). ``load_cell_rejects`` counts those
  cycles and ``load_cells_consistent`` says whether this one passed (for supervision). While the
  loop's pretension calibration raises the internal force (``hold_mass``, cycle.py; off otherwise) the
  gate is not applied and the pose comes from the lengths with the mass held: the disagreement a rope
  the model has wrong shows then is the calibration's signal (a bad cell is caught before, at rest).

Validation gate (``innovation_gate``, ``innovation_release_s``, ``innovation_release_kg``): before the
update, the pose with the tensions is tested against the prediction, its normalised innovation
squared y' S^-1 y (3 degrees of freedom; a consistent filter passes 25 with probability 1 - 1.5e-5
per cycle). Above the gate it is an outlier, the ropes' own waves in the tower tensions (the known
limit below), and the cycle is measured as a gated one: the prediction redone with the planned
motion, the pose from the lengths alone, the mass held. A rejection that lasts
``innovation_release_s`` is no wave: the platform has changed (a payload put on or dropped at once);
the tensions are then let in with the mass's standard deviation raised to ``innovation_release_kg``,
so that the filter moves to the new mass. ``innovation_rejects`` and ``innovation_releases`` count
them (run.json's summary).

``mass_estimate`` (kg) is what the allocation and the IPK use every cycle, through a low-pass in the
cycle (controller/loop/cycle.py, ``payload.mass_filter_s``). On the dynamic plant the tower tensions
lag the platform (the ropes' own waves), and the quasi-static catenaries of the measurement with them:
along the thesis path the estimate stays within 5 kg of the truth (measured), and fed back at its own
bandwidth it made the loop through the ropes run away, hence the low-pass.

Known limit on the dynamic plant (measured in offline replays of recorded runs and in lockstep runs):
the tower tensions differ from the quasi-static catenaries at the platform's true pose by 60-170 N rms
along the sweep and up to 480 N while a payload rings the platform (the ropes weigh twice the platform;
their waves, not the platform's acceleration, carry most of it: a regression on the platform's
acceleration and its lags leaves 40-130 N), while the platform-end force of those catenaries at the
true pose matches m (a + g) within 15-34 N rms vertically. The model above believes the tensions to
5 N and u to ~12 N (``accel_process``): at the sweep's far corners, where a kilogram moves a tension
by only 5-18 N and the lengths put the platform 2.4 mm lower per kg, the mass wanders by 20-40 kg, the
load-cell gate trips (its statistic in 5 N units), the held mass is stale and the lengths-only pose
50-80 mm off: the safety supervision's NIS window then stopped the sweep after 62-77 s (with or
without a scenario; later, with the damping, after 151-246 s, when the FPK with the tensions
re-converged tens of mm from the lengths' pose). A tension noise of 100 N with a slower mass held the pose within 4 mm for the first 72 s
and then followed the four tensions' common 2.5 Hz swing at (-35, -21) m; a separate vertical filter
[z, vz, m] on the tensions' residuals reached 130 s and broke the weighing at rest. What is missing is
a model of the ropes' own tension dynamics (a state per rope mode).
Since the validation gate those outliers no longer reach the filter: the whole sweep (929 s) with a
300 N gust or +50 kg runs to the end without a fault, the estimate within 31-34 mm of the truth there
(the lengths' pose with a mass held a few kg off; tests/test_safety_no_false_alarm.py). The ropes'
tension dynamics remain unmodelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from filterpy.kalman import KalmanFilter

from controller.mechanics import kernels

# PoseEstimator.source: what a cycle's pose measurement was
SOURCE_NONE, SOURCE_LENGTHS, SOURCE_TENSIONS, SOURCE_REJECTED = 0, 1, 2, 3


class PoseEstimator:
    """FPK + constant-velocity Kalman filter. All buffers are allocated here, once."""

    def __init__(self, fpk: Any, dt: float, pose0: Sequence[float], fpk_max_iter: int = 8,
                 q_accel: float = 0.5, r_pos: float = 5e-4, p0_pos: float = 0.05, p0_vel: float = 0.1,
                 mass_kg: float = math.nan) -> None:
        #: The end-effector's mass the controller uses, kg (here: the model's, constant).
        self.mass_estimate = float(mass_kg)
        self.load_cells_consistent = True
        self.load_cells_latched = False
        self.load_cell_rejects = 0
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
        # The arithmetic in controller.mechanics.kernels (the load cells' consistency, the 3 x 3 inverse):
        # compiled unless the JIT is off (kernels.jit_off_reason), as the FPK's and the IPK's.
        kern = kernels.compiled()
        self._kjit = kern is not None
        self._k = kern if kern is not None else kernels.PYTHON
        kf.inv = self._inv3
        self.kf = kf
        self._R, self._H = kf.R, kf.H
        self._z = np.zeros((3, 1))
        self._kf_buffers(6)
        self._u_pred = None  # predict() without a control input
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
        #: What this cycle's measurement was (records: ``estimate_source``): SOURCE_NONE (predicted
        #: only), SOURCE_LENGTHS, SOURCE_TENSIONS (lengths and tower tensions), SOURCE_REJECTED (the
        #: lengths alone, the pose with the tensions having failed the validation gate).
        self.source = SOURCE_NONE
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

    def _update_measured(self, ok: bool) -> None:
        """The measurement update with this cycle's FPK pose when ``ok``; else no update (nis NaN)."""
        if not ok:
            self.nis = math.nan
            return
        z = self._z
        mp = self.measured_pose
        z[0, 0], z[1, 0], z[2, 0] = mp[0], mp[1], mp[2]
        self._update_position()

    def _update_position(self) -> None:
        """The filter's measurement update with the position in ``self._z``, P symmetrised after it;
        sets ``nis``. A singular innovation covariance restarts P at the prior (counted).

        Compiled (kernels.kf_update_position): filterpy's own update formula (Joseph form) in one
        call on the filter's x and P, and the y, S, SI, K it keeps; this step bypasses
        KalmanFilter.update because for 3 measurements and 6-7 states its eight numpy products, the
        deepcopy of z and the copies of x and P cost ~15 us around a few hundred flops (x_post, P_post
        and z, which nothing here reads, are not kept). filterpy stays the filter: its state, its
        predict. With the JIT off: KalmanFilter.update itself (the kernel's loops in plain Python
        would cost far more); tests/test_kernels.py checks that the two agree to rounding."""
        kf = self.kf
        if self._kjit:
            x, P = kf.x, kf.P
            if not (x.flags.c_contiguous and P.flags.c_contiguous):
                kf.x = x = np.ascontiguousarray(x)
                kf.P = P = np.ascontiguousarray(P)
            nis = self._k.kf_update_position(x, P, self._z, self._R, self._kf_y, self._kf_S, self._kf_SI,
                                             self._kf_K, self._kf_T)
            if nis == nis:
                kf.y, kf.S, kf.SI, kf.K = self._kf_y, self._kf_S, self._kf_SI, self._kf_K
                self.nis = float(nis)
                return
            self.linalg_errors += 1
            kf.P = self._P0.copy()
            self.nis = math.nan
            return
        try:
            # z already a column of the state's shape, R and H passed: filterpy skips reshape_z.
            kf.update(self._z, self._R, self._H)
            y = np.ravel(kf.y)
            self.nis = float(y @ kf.SI @ y)
        except np.linalg.LinAlgError:
            self.linalg_errors += 1
            kf.P = self._P0.copy()
            self.nis = math.nan
        P = kf.P
        kf.P = 0.5 * (P + P.T)

    def _predict(self) -> None:
        """The filter's prediction (F, Q, B and the control input u as set on the filter).

        Compiled (kernels.kf_predict): filterpy's formula on the filter's own x and P in place, in
        one call, for the reason given in :meth:`_update_position` (x_prior and P_prior, which
        nothing here reads, are not kept). With the JIT off: KalmanFilter.predict itself."""
        kf = self.kf
        u = self._u_pred
        if not self._kjit:
            kf.predict() if u is None else kf.predict(u=u)
            return
        x, P = kf.x, kf.P
        if not (x.flags.c_contiguous and x.flags.writeable and P.flags.c_contiguous and P.flags.writeable):
            kf.x = x = np.array(x, dtype=float, order="C")
            kf.P = P = np.array(P, dtype=float, order="C")
        B = self._B0 if u is None else kf.B
        self._k.kf_predict(kf.F, B, self._u1 if u is None else u, kf.Q, x, P, self._kf_T, self._kf_xn)

    def _kf_buffers(self, nx: int) -> None:
        """The compiled update's outputs and scratch for a filter of nx states (allocated once)."""
        self._kf_xn = np.zeros(nx)
        self._B0 = np.zeros((nx, 1))  # no control input (PoseEstimator): F x + 0
        self._u1 = np.ones((1, 1))
        self._kf_y = np.zeros((3, 1))
        self._kf_S = np.zeros((3, 3))
        self._kf_SI = np.zeros((3, 3))
        self._kf_K = np.zeros((nx, 3))
        self._kf_T = np.zeros((nx, nx))

    def _inv3(self, S: np.ndarray) -> np.ndarray:
        """The innovation covariance's inverse for filterpy (its documented ``inv`` attribute, numpy's
        inv by default): S is 3 x 3 (3 position measurements), inverted by its adjugate
        (kernels.inv3) instead of a LAPACK call with numpy's checks around it. A singular S raises
        LinAlgError, as numpy's inv does (the cycle catches it)."""
        out = np.empty((3, 3))
        if not self._k.inv3(S, out):
            raise np.linalg.LinAlgError("singular innovation covariance")
        return out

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

    def update(self, lengths: np.ndarray, tensions: np.ndarray | None = None, accel: Any = None,
               fresh: bool = True) -> bool:
        """One estimator cycle: FPK, predict, update. Returns whether a measurement was used.
        (``accel``, the planned acceleration, is not used by this static estimator.) ``fresh``
        False: a drive's TPDO of this cycle is missing, its reading a cycle or more old; the filter
        then only predicts (a stale length is a pose error of up to a cycle's motion)."""
        if not fresh:
            self._predict()
            self.nis = math.nan
            self.source = SOURCE_NONE
            self._store_state()
            return False
        ok = self.measure(lengths, tensions)
        self.source = SOURCE_NONE if not ok else SOURCE_LENGTHS if tensions is None else SOURCE_TENSIONS
        self._predict()
        self._update_measured(ok)
        self._store_state()
        return ok

    def _store_state(self) -> None:
        """pose, velocity := the filter's state."""
        x = np.ravel(self.kf.x)
        self.pose[:] = x[:3]
        self.velocity[:] = x[3:6]


@dataclass
class PayloadParams:
    """Parameters of the payload estimator (the robot description's optional ``[payload]`` table).

    mass_min_kg, mass_max_kg: bounds of the estimate, kg (default 0.5x and 3x the model's mass).
    mass_rate_kg_s: the most the estimate moves per second, kg/s.
    mass_process_kg: random-walk density of the mass, kg/sqrt(s) (how fast a payload may appear).
    mass_sigma0_kg: standard deviation of the model's mass as the prior, kg.
    accel_process: white-noise acceleration density of the forces the model leaves out (damping,
        drag, the ropes' dynamics), m^2/s^3.
    r_pos_m: standard deviation of the FPK pose per axis, m.
    force_sigma_N: standard deviation of the FPK's equilibrium rows, N (soft: the tensions show
        where the platform is while it accelerates).
    load_cell_hold_s: how long the tensions stay out after a disagreement, s (and how long one
        latches them out for the run).
    load_cell_window_s: time constant of the mean of the disagreement the gate looks at, s.
    load_cell_gate: the load cells' disagreement (standard deviations of one reading, along what no
        pose explains) above which the tensions are not used (see the module docstring).
    tension_inertia_N_s2_m: taken off each tower tension per m/s^2 of planned vertical acceleration
        before the FPK, N s^2/m (the ropes' own vertical inertia; 0: off, the default). Measured on the
        dynamic plant with 450 (the cable damper's identified value): the pose estimate 0.60 / 1.54 mm
        rms / max off the truth along the thesis path instead of 2.05 / 6.27, the mass within 2.1 kg
        instead of 4.8; but the tracking worse where the biased mass had been a (lagged) feed-forward
        of the ropes' inertia: 100 kg heavier robot 0.94 / 2.74 mm instead of 0.47 / 1.55, 250 Hz
        1.41 / 3.73 instead of 0.95 / 2.51 (100 Hz default 0.87 / 2.57 against 0.84 / 2.82).
    innovation_gate: the validation gate on the pose with the tensions, its normalised innovation
        squared (3 dof; 0: no gate); innovation_release_s: how long a rejection lasts before it is
        taken for a change of the platform, s; innovation_release_kg: the mass's standard deviation
        then, kg (the module docstring).
    """

    mass_min_kg: float = math.nan
    mass_max_kg: float = math.nan
    mass_rate_kg_s: float = 150.0
    mass_process_kg: float = 5.0
    mass_sigma0_kg: float = 5.0
    accel_process: float = 2e-3
    # 2 mm: the quasi-static FPK's pose error on the dynamic plant (measured 1-8 mm against the
    # truth along the sweep); 0.3 mm made the filter overconfident, its NIS 10-40x its chi-square
    # mean on a swinging platform (a false `estimator` stop after a 300 N gust on the sweep).
    r_pos_m: float = 2e-3
    force_sigma_N: float = 25.0
    tension_inertia_N_s2_m: float = 0.0
    innovation_gate: float = 25.0
    innovation_release_s: float = 0.5
    innovation_release_kg: float = 50.0
    load_cell_gate: float = 6.0
    load_cell_hold_s: float = 1.0
    load_cell_window_s: float = 0.5

    @classmethod
    def from_robot(cls, robot: Any) -> "PayloadParams":
        raw = getattr(robot, "raw", {}) or {}
        tab = raw.get("payload", {}) or {}
        m = float(robot.mass)
        p = cls(**{k: float(v) for k, v in tab.items() if k in cls.__dataclass_fields__})
        if not math.isfinite(p.mass_min_kg):
            p.mass_min_kg = 0.5 * m
        if not math.isfinite(p.mass_max_kg):
            p.mass_max_kg = 3.0 * m
        return p


class PayloadEstimator(PoseEstimator):
    """Pose, velocity and mass in one filterpy KalmanFilter with Newton's law (module docstring).

    ``fpk`` must be the consistent FPK (``set_wrench``, ``track`` with H_N / V_N); ``anchors``
    (n, 3) the drawing points, ``gravity`` m/s^2, ``external_force`` N ({A}). All buffers here."""

    def __init__(self, fpk: Any, dt: float, pose0: Sequence[float], mass_kg: float, anchors: Any,
                 gravity: float, external_force: Sequence[float], params: PayloadParams | None = None,
                 fpk_max_iter: int = 8, p0_pos: float = 0.05, p0_vel: float = 0.1) -> None:
        pp = params or PayloadParams(mass_min_kg=0.5 * mass_kg, mass_max_kg=3.0 * mass_kg)
        self.params = pp
        self.g = float(gravity)
        self.F_ext = [float(v) for v in external_force]
        self.anchors = [tuple(float(v) for v in a) for a in anchors]
        self.mass_model = float(mass_kg)
        super().__init__(fpk, dt, pose0, fpk_max_iter=fpk_max_iter, r_pos=pp.r_pos_m, p0_pos=p0_pos,
                         p0_vel=p0_vel, mass_kg=mass_kg)
        if not hasattr(fpk, "set_wrench"):
            raise TypeError("PayloadEstimator needs an FPK with set_wrench (the consistent FPK)")
        self.theta_min = 1.0 / pp.mass_max_kg
        self.theta_max = 1.0 / pp.mass_min_kg
        self.rate_kg = pp.mass_rate_kg_s * self.dt
        kf = KalmanFilter(dim_x=7, dim_z=3)
        dt = self.dt
        F = np.eye(7)
        F[0, 3] = F[1, 4] = F[2, 5] = dt
        kf.F = F
        H = np.zeros((3, 7))
        H[0, 0] = H[1, 1] = H[2, 2] = 1.0
        kf.H = H
        q = pp.accel_process
        Q = np.zeros((7, 7))
        for a in range(3):
            Q[a, a] = dt**3 / 3.0 * q
            Q[a, a + 3] = Q[a + 3, a] = dt**2 / 2.0 * q
            Q[a + 3, a + 3] = dt * q
        # theta = 1/m: a mass random walk of density s_m (kg/sqrt(s)) is one of s_m / m^2 in theta.
        Q[6, 6] = dt * (pp.mass_process_kg / mass_kg**2) ** 2
        kf.Q = Q
        kf.R = np.eye(3) * pp.r_pos_m**2
        # Gravity as the control input: x += B (B = the -g e_z terms of p and v), u = [[1]].
        B = np.zeros((7, 1))
        B[2, 0] = -0.5 * dt * dt * self.g
        B[5, 0] = -dt * self.g
        kf.B = B
        self._u1 = np.ones((1, 1))
        self._P0 = np.diag([p0_pos**2] * 3 + [p0_vel**2] * 3 + [(pp.mass_sigma0_kg / mass_kg**2) ** 2])
        kf.inv = self._inv3
        self.kf = kf
        self._R, self._H = kf.R, kf.H
        self._kf_buffers(7)
        self._u_pred = self._u1  # gravity through B, u = [[1]]
        self._force = [0.0, 0.0, 0.0]        # this cycle's measured cable force + F, N
        self._force_prev = [math.nan] * 3    # last cycle's
        self.force_N = np.zeros(3)            # (for records and tests)
        self.acceleration = np.zeros(3)       # theta u - g e_z of the last step, m/s^2
        self._theta = 1.0 / mass_kg
        self._track_L = fpk.new_track()      # the lengths-only FPK's warm state (gated cycles)
        cols = [[a[c] for a in self.anchors] for c in range(2)]
        self._AX, self._AY = (np.array(c) for c in cols) if self._kjit else cols
        self._Lbuf = np.zeros(len(self.anchors))
        self._Tbuf = np.zeros(len(self.anchors))
        self.load_cell_stat = 0.0             # the load cells' disagreement, standard deviations
        # Set by the loop while the pretension calibration runs (cycle.py): the pose from the lengths
        # alone, the mass held, the load cells' disagreement not gated (it is the calibration's signal).
        self.hold_mass = False
        self._hold_cycles = max(1, int(round(pp.load_cell_hold_s / self.dt)))
        self._bad_left = 0
        self._bad_run = 0                     # consecutive disagreeing cycles
        self._stat_mean = 0.0
        self._mass_trusted = float(mass_kg)   # the estimate when the load cells last agreed well
        self._stat_alpha = 1.0 - math.exp(-self.dt / max(pp.load_cell_window_s, self.dt))
        self.load_cells_latched = False       # the load cells disagreed for load_cell_hold_s: out for the run
        self.measured = False                 # this cycle's pose was measured (else only predicted)
        self.innovation_rejected = False      # this cycle's pose with the tensions failed the validation gate
        self.innovation_rejects = 0
        self.innovation_releases = 0
        self._reject_run = 0
        self._open_left = 0
        self._release_cycles = max(1, int(round(pp.innovation_release_s / self.dt)))
        self._release_var = (pp.innovation_release_kg / mass_kg**2) ** 2
        self._x_save = np.zeros((7, 1))
        self._P_save = np.zeros((7, 7))
        self.reset(pose0, mass_kg=mass_kg)

    def reset(self, pose: Sequence[float], mass_kg: float | None = None) -> None:
        """Restart at ``pose`` (m), at rest; the mass estimate and its variance are kept unless
        ``mass_kg`` is given (then it restarts there with the prior's variance)."""
        if not hasattr(self, "_theta"):
            return super().reset(pose)  # (PoseEstimator's constructor: the 6-state filter)
        keep_mass = mass_kg is None
        theta = self._theta if keep_mass else 1.0 / float(mass_kg)
        pth = float(self.kf.P[6, 6]) if keep_mass else self._P0[6, 6]
        x = np.zeros((7, 1))
        x[:3, 0] = np.asarray(pose, dtype=float)
        x[6, 0] = theta
        self.kf.x = x
        P = self._P0.copy()
        P[6, 6] = pth
        self.kf.P = P
        self.pose[:] = x[:3, 0]
        self.velocity[:] = 0.0
        self._theta = theta
        self.mass_estimate = 1.0 / theta
        self._force_prev[0] = math.nan
        self._warm = None
        self._track.valid = False
        self._track_L.valid = False

    @property
    def releasing(self) -> bool:
        """The validation gate has let the tensions in after a rejection of ``innovation_release_s``
        (a changed platform) and the mass is on its way to the new one: True for as long again."""
        return self._open_left > 0

    def set_mass(self, mass_kg: float) -> None:
        """The end-effector's mass is known (kg; the pretension calibration with a known mass,
        cycle.py): the estimate is set there (within the bounds), its variance kept."""
        th = min(max(1.0 / float(mass_kg), self.theta_min), self.theta_max)
        self._theta = th
        self.kf.x[6, 0] = th
        self.mass_estimate = self._mass_trusted = 1.0 / th

    def _measure_lengths(self, lengths: np.ndarray) -> bool:
        """The FPK from the lengths alone (its own warm state): ``measured_pose``; converged?"""
        tr = self._track_L
        try:
            self.fpk.track(lengths, None, tr, self.fpk_max_iter)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            tr.valid = False
            self.fpk_failures += 1
            return False
        p = tr.pose_m
        ok = bool(tr.converged) and math.isfinite(float(p[0] + p[1] + p[2]))
        if ok:
            self.measured_pose[:] = p
        else:
            self.fpk_failures += 1
        return ok

    def _consistency(self, lengths: np.ndarray, tensions: np.ndarray, tr: Any) -> float:
        """How far the tower tensions disagree among themselves, in standard deviations.

        With the lengths, the tensions at a pose are T(p, L): 4 readings of 3 coordinates. The
        readings' residual at the FPK pose along the left null vector n of G = dT/dp (4 x 3) is
        what no pose explains: n'(T_meas - T(p, L)) / (sigma_T |n|). A mass or acceleration the
        model gets wrong moves the pose (G's range) and does not show here; one cell off does.
        G per cable from its catenary: dT/dp = (dT/dH, dT/dV) (-J_HV^-1 J_p) of its span equations.
        ``tr``: the FPK track whose pose and cable forces it is evaluated at."""
        if len(self.anchors) != 4:
            return 0.0
        fpk = self.fpk
        p = tr.pose_m
        if self._kjit:
            Lb, Tb = self._Lbuf, self._Tbuf
            Lb[:] = lengths
            Tb[:] = tensions
            ok, v = self._k.tension_consistency(tr.H_N, tr.V_N, Lb, Tb, self._AX, self._AY, float(p[0]),
                                                float(p[1]), fpk.w, fpk.inv_EA)
        else:
            ok, v = self._k.tension_consistency(tr.H_N.tolist(), tr.V_N.tolist(), [float(x) for x in lengths],
                                                [float(x) for x in tensions], self._AX, self._AY, float(p[0]),
                                                float(p[1]), fpk.w, fpk.inv_EA)
        if not ok:
            return 0.0
        stat = v / fpk.sigma_T
        if not math.isfinite(stat):
            return math.inf
        # The mean over load_cell_window_s: the ropes' dynamics make the quasi-static tensions disagree
        # by tens of sigma back and forth on the dynamic plant; a miscalibrated cell does so one way.
        # (n is fixed in sign by its cofactor formula, so a cell's bias keeps its sign along a path.)
        self._stat_mean += self._stat_alpha * (stat - self._stat_mean)
        return abs(self._stat_mean)

    def _cable_force(self) -> bool:
        """u := the FPK's cables' force on the end-effector + F (N); False if not finite."""
        tr = self._track
        p = tr.pose_m
        px, py = float(p[0]), float(p[1])
        H, V = tr.H_N.tolist(), tr.V_N.tolist()
        fx = fy = fz = 0.0
        hyp = math.hypot
        for i, (ax, ay, _) in enumerate(self.anchors):
            dx, dy = ax - px, ay - py
            s = hyp(dx, dy)
            fx += H[i] * dx / s
            fy += H[i] * dy / s
            fz += V[i]
        Fe = self.F_ext
        u = self._force
        u[0], u[1], u[2] = fx + Fe[0], fy + Fe[1], fz + Fe[2]
        return math.isfinite(fx + fy + fz)

    def _set_input(self, use_mass: bool, ax: float, ay: float, az: float) -> None:
        """The prediction's force column of theta (F[:, 6]): the measured cable force (the mean of
        this and the last cycle's) when ``use_mass``, else the planned motion with the held mass."""
        F = self.kf.F
        u, up = self._force, self._force_prev
        dt = self.dt
        if use_mass:
            if up[0] != up[0]:  # first force: no mean yet
                up[0], up[1], up[2] = u[0], u[1], u[2]
            for a in range(3):
                um = 0.5 * (u[a] + up[a])
                F[a, 6] = 0.5 * dt * dt * um
                F[a + 3, 6] = dt * um
                up[a] = u[a]
            self.force_N[:] = u
        else:
            # No force measured: the planned motion stands in for it (theta u - g = a, with the held mass).
            m = 1.0 / self._theta
            acc = (ax, ay, az + self.g)
            for a in range(3):
                um = m * acc[a]
                F[a, 6] = 0.5 * dt * dt * um
                F[a + 3, 6] = dt * um
            up[0] = math.nan

    def update(self, lengths: np.ndarray, tensions: np.ndarray | None = None, accel: Any = None,
               fresh: bool = True) -> bool:
        """One cycle: FPK (equilibrium with m_hat (g + a)), predict with Newton's law, update.

        ``accel``: the planned acceleration now (m/s^2, {A}; None = 0). Returns whether a pose
        measurement was used. ``fresh`` False (a drive's TPDO of this cycle missing, its length and
        tension a cycle or more old): the filter predicts with the planned motion and the mass held,
        nothing is measured, and the load cells' verdicts (consistent, latched, the hold) stay as
        they were: one stale reading would otherwise show as a disagreement of hundreds of newtons
        (a rope's stiffness is ~360 N per mm) and hold the load cells out for load_cell_hold_s."""
        ax = ay = az = 0.0
        if accel is not None:
            ax, ay, az = float(accel[0]), float(accel[1]), float(accel[2])
        if not fresh:
            kf = self.kf
            self._set_input(False, ax, ay, az)
            p66 = float(kf.P[6, 6])
            self._predict()
            P = kf.P
            P[6, :] = 0.0
            P[:, 6] = 0.0
            P[6, 6] = p66
            kf.x[6, 0] = self._theta
            self.nis = math.nan
            self.innovation_rejected = False
            self.source = SOURCE_NONE
            self._store_state()
            return False
        m = self.mass_estimate
        Fe = self.F_ext
        fpk = self.fpk
        fpk.set_wrench(m * ax - Fe[0], m * ay - Fe[1], m * (self.g + az) - Fe[2])
        cells = tensions is not None and not self.load_cells_latched
        ok = cells and self.measure(lengths, tensions)
        lengths_done = lengths_ok = False
        if ok:
            self.load_cell_stat = self._consistency(lengths, tensions, self._track)
        elif cells:
            # The FPK with the tensions found no pose within its cap: near the pond's edge the ropes'
            # own dynamics can keep it from converging for seconds while every reading is right
            # (measured on the sweep at y = -22 m: its residual 13-80 at the cap). Whether the load cells
            # disagree is judged at the lengths' pose, not by that; the mass is not measured this cycle.
            lengths_done = True
            lengths_ok = self._measure_lengths(lengths)
            self.load_cell_stat = self._consistency(lengths, tensions, self._track_L) if lengths_ok else math.inf
        else:
            self.load_cell_stat = math.inf
        rejected = not self.load_cell_stat <= self.params.load_cell_gate
        if self.hold_mass:
            # The pretension calibration (cycle.py): the disagreement is what it provokes (a rope the
            # model has wrong shows there), not a bad cell; the tensions place neither pose nor mass.
            rejected = False
        consistent = ok and not rejected
        # Hysteresis: after a disagreement the tensions stay out for load_cell_hold_s (a cell that
        # is off now and then must not switch the measurement back and forth every cycle). A
        # disagreement that lasts load_cell_hold_s latches: the load cells are out for the run (how
        # much one bad cell shows depends on the pose; along a path it would come and go).
        if ok and self.load_cell_stat <= 0.25 * self.params.load_cell_gate:
            self._mass_trusted = self.mass_estimate  # (the mean is still well inside the gate)
        if not consistent:
            if self._bad_left == 0 and self._mass_trusted == self._mass_trusted:
                # Tripped: what the cells moved the mass by while their disagreement built up is undone.
                self._theta = 1.0 / self._mass_trusted
                self.kf.x[6, 0] = self._theta
                self.mass_estimate = self._mass_trusted
            self._bad_left = self._hold_cycles
            if not rejected:
                self._bad_run = 0  # (no pose with the tensions, but the cells agree at the lengths' pose)
            elif tensions is not None:
                self.load_cell_rejects += 1
                self._bad_run += 1
                if self._bad_run >= self._hold_cycles:
                    self.load_cells_latched = True
        else:
            self._bad_run = 0
            if self._bad_left > 0:
                self._bad_left -= 1
        use_mass = consistent and self._bad_left == 0 and not self.hold_mass
        # (False too in a cycle whose FPK with the tensions did not converge: the tensions were not used,
        # and the supervision's innovation window and the dampers treat it as they treat a gated one)
        self.load_cells_consistent = consistent
        if not use_mass:
            # Without the tensions: the pose from the lengths (held mass, planned inertia), mass held.
            ok = lengths_ok if lengths_done else self._measure_lengths(lengths)
        self.measured = ok
        if use_mass:
            use_mass = self._cable_force()
        kf = self.kf
        self._set_input(use_mass, ax, ay, az)
        theta_before = self._theta
        p66 = float(kf.P[6, 6])
        gate = self.params.innovation_gate
        check = use_mass and ok and gate > 0.0
        if check:
            self._x_save[:] = kf.x
            self._P_save[:] = kf.P
        self._predict()
        self.innovation_rejected = False
        if check:
            z, mp = self._z, self.measured_pose
            z[0, 0], z[1, 0], z[2, 0] = mp[0], mp[1], mp[2]
            nis_T = self._k.position_nis(kf.x, kf.P, z, self._R, self._kf_S, self._kf_SI)
            if self._open_left > 0:
                self._open_left -= 1  # (released: the gate stays open while the filter re-acquires)
            elif nis_T <= gate:
                self._reject_run = 0
            elif self._reject_run >= self._release_cycles:
                # Rejected for innovation_release_s in a row: no wave lasts that long, the platform has
                # changed (a payload put on or dropped at once). The tensions are let in, for as long
                # again, with the mass's variance raised to the release's, so that the filter moves
                # to the new mass.
                self._reject_run = 0
                self._open_left = self._release_cycles
                self.innovation_releases += 1
                P = kf.P
                P[6, 6] = max(float(P[6, 6]), self._release_var)
            else:
                self._reject_run += 1
                # The pose with the tensions is an outlier against the prediction (the ropes' waves
                # in the tower tensions, see the module docstring): this cycle is measured from the
                # lengths alone with the mass held, as a gated one.
                self.innovation_rejected = True
                self.innovation_rejects += 1
                kf.x[:] = self._x_save
                kf.P[:] = self._P_save
                use_mass = False
                self._set_input(False, ax, ay, az)
                self._predict()
                ok = lengths_ok if lengths_done else self._measure_lengths(lengths)
                self.measured = ok
        self._update_measured(ok)
        self.source = (SOURCE_NONE if not ok else SOURCE_TENSIONS if use_mass
                       else SOURCE_REJECTED if self.innovation_rejected else SOURCE_LENGTHS)
        x = kf.x
        th = float(x[6, 0])
        if not use_mass:
            # hold the mass (and its variance): nothing measured it this cycle
            th = theta_before
            P = kf.P
            P[6, :] = 0.0
            P[:, 6] = 0.0
            P[6, 6] = p66
        # Guards: the rate limit (in kg per cycle), then the bounds.
        m_new = 1.0 / th if th > 0.0 else math.inf
        m_old = 1.0 / theta_before
        lim = self.rate_kg
        if m_new > m_old + lim:
            m_new = m_old + lim
        elif m_new < m_old - lim:
            m_new = m_old - lim
        th = 1.0 / m_new
        if th < self.theta_min:
            th = self.theta_min
        elif th > self.theta_max:
            th = self.theta_max
        if not math.isfinite(th):
            th = theta_before
        x[6, 0] = th
        self._theta = th
        self.mass_estimate = 1.0 / th
        self._store_state()
        return ok
