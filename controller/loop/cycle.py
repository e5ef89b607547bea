"""One control cycle's compute, ros2_control style: read -> update (estimate, plan, allocate, IPK) -> write.

:class:`ControlCycle` holds everything the cycle needs, built once: the IPK and FPK of the chosen
method, the estimator, the trajectory, the scaling, the encoder reference, the preallocated record
row. The bus side (:mod:`controller.loop.can_io`) and the drive state machines (:mod:`controller.loop.supervision`)
are outside it, so the compute can be timed alone (:func:`time_cycle_compute`, for ``cablebot bench``).

Stages and their budgets (``CycleConfig.budgets_us``):

- read:     encoder counts -> lengths (m) with the start-pose reference, load-cell units -> N;
- estimate: FPK (warm-started, capped) + Kalman filter (:class:`controller.loop.estimator.PoseEstimator`;
            with ``mass_estimation`` :class:`controller.loop.estimator.PayloadEstimator`, which also
            carries the end-effector's mass, given the planned acceleration at t_k);
- plan:     the desired pose ``t_{k+1} + lead`` (the CSP pipeline: the target sent after SYNC_k is
            latched at SYNC_{k+1} and the drive interpolates to it over the next period 0x60C2, so it
            is reached at SYNC_{k+2}; with ``lead`` = one period the plant's pose at t matches
            p_des(t)). Nothing else about the drives' loops is assumed: a CSP drive follows its
            interpolated demand with its own velocity feedforward;
- (wrench)  the allocation's wrench b = m (g e_z + a) + M_r a - F with m the estimated mass through a
            low-pass of ``payload.mass_filter_s`` (the model's with ``mass_estimation`` off; ``known_mass_kg``
            when that is set, a study's oracle), M_r the
            ropes' share (``payload.rope_inertia_kg``, default 0: measured on the dynamic plant, 150 kg
            made the tracking worse) and a the planned acceleration at the commanded time (the
            inertial feed-forward; a = 0 with ``feedforward`` off), set on the IPK every cycle. On a
            platform with inertia the cables must accelerate it as well as hold it: without the term
            the commanded lengths are those of static equilibrium and the platform lags and rings
            on its soft vertical mode whenever the path accelerates;
- allocate: the tension allocation of the consistent IPK (piqp under ``qp_max_iter`` at the loop's
            tolerances, :func:`loop_qp`; a capped result is accepted only when its residuals pass,
            otherwise the exact one-redundancy solution replaces it: the fallback cannot overrun);
            the IPK's fused step (``ConsistentIPK.step_allocate``: one compiled kernel, then piqp);
- ipk:      the catenary lengths, warm-started from the last cycle's result: one allocate+finish
            round (one Newton step per cable; ``step_finish``: one kernel), a further one only while
            the equilibrium residual exceeds ``ipk_tol_N``, at most ``ipk_outer_cap`` (the rounds are
            recorded);
- (damping) with ``damping`` (and the payload estimator, whose load-cell gate it trusts): each cable's
            length gains the collocated damper's offset (its load cell's high-passed tension error
            against the allocation's tower tension for the same instant, plus the ropes' vertical
            inertia at the planned acceleration), and the IPK's pose the estimator-velocity
            correction (gain 0 by default); :mod:`controller.loop.damping`, the description's
            ``[damping]``;
- write:    lengths -> drive counts (targets of the RPDOs);
- safety:   closed by :meth:`ControlCycle.supervised` after the runner's safety supervision
            (controller/loop/safety.py) and target clamp, so that ``t_cycle_us`` is the time from the
            readings to the targets that go out.

If the IPK fails (non-finite or not converged within its cap) the previous targets are held and the
cycle's record says so (``ipk_status`` 1). Nothing here allocates arrays of note, writes files or logs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from protocol.units import scaling_from_robot

from controller.mechanics.allocation import make_allocator
from controller.loop.damping import ActiveDamping, CableDamping, DampingParams
from controller.loop.estimator import PayloadEstimator, PayloadParams, PoseEstimator
from controller.loop.rope_identification import RopeIdentifier, RopeIdParams
from controller.mechanics.fpk import make_fpk
from controller.mechanics.ipk import make_ipk
from controller.loop.clock import StageClock
from controller.mechanics.model import RobotModel
from controller.loop.records import STAGES, cycle_columns

ST_READ, ST_EST, ST_PLAN, ST_ALLOC, ST_IPK, ST_WRITE, ST_SAFETY = range(7)


@dataclass
class CycleConfig:
    """Budgets and caps of the cycle."""

    rate_hz: float = 100.0
    method: str = "consistent"
    allocator: str = "qp"
    qp_max_iter: int = 10          # piqp iteration cap in the loop
    qp_tol_eq_N: float = 1e-6      # a capped QP's |A x - b| must be below this to be accepted
    # piqp's tolerances in the loop (N on the scaled allocation, whose tensions are ~1e4 N): 5
    # interior-point iterations instead of the offline solver's 7 (1e-9 / 1e-12), the tensions
    # within ~3e-5 N of those and the lengths within 1e-9 m (bench: the thesis path at 1 kHz), far
    # below the loop's own ipk_tol_N and a count of the encoders (24 um); no Ruiz equilibration.
    # (An ipk_tol_N below ~1e-4 N needs them tighter: the QP's residual enters the equilibrium's.)
    qp_eps_abs: float = 1e-6
    qp_eps_rel: float = 1e-9
    qp_preconditioner_iter: int = 0
    ipk_outer_cap: int = 3         # allocate+finish rounds per cycle (each: 1 Newton step per cable)
    # Equilibrium residual (N) a round's result must reach to be commanded; a further round runs
    # only above it. One round from the last cycle's state (which carries the sensitivities) leaves
    # a residual second order in the pose step: <= 4e-3 N along the thesis path at 100 Hz, where a
    # second round changes the lengths by < 1 um. 1e-2 N is ~4e-6 of the weight on the thesis rig.
    ipk_tol_N: float = 1e-2
    ipk_tol_span_m: float = 1e-9   # the catenaries' own residual a result must reach
    fpk_max_iter: int = 6
    # Look-ahead beyond t_{k+1}: one period for the CSP interpolation (0x60C2) of the drives (the
    # runner sets it); 0 plans for the latching SYNC only.
    lead_s: float = 0.0
    use_tensions: bool = True      # FPK from lengths + load-cell tensions (least squares)
    # The planned acceleration's inertial force m a in the allocation's wrench (consistent method).
    feedforward: bool = False
    # The payload estimator (mass in the Kalman filter, from the load cells; consistent method):
    # its mass feeds the allocation and the IPK every cycle. Off: the model's mass for ever.
    mass_estimation: bool = False
    # Active damping of the platform's modes (controller/loop/damping.py; with the payload estimator
    # only, whose load-cell gate says when the load cells may be fed back): the description's [damping].
    damping: bool = False
    # Online identification of the ropes' EA and weight per metre from the lengths and tensions
    # (controller/loop/rope_identification.py; with mass_estimation): fed to the IPK, the FPKs and
    # the encoder reference every cycle. Off: the model's rope for ever.
    rope_identification: bool = False
    # The pretension calibration before the path (with rope_identification): at rest at the start
    # pose the internal force is raised and lowered, and what it shows of the rope is kept for the
    # identification (rope_identification.py, the description's [rope_identification] pretension_*).
    rope_calibration: bool = False
    # Where the wrench's mass comes from (with mass_estimation): "estimator", the payload estimator's
    # (default); "rope-modes", weighed from the load cells' biases with the ropes' modes as states of a
    # filter of their own (controller/loop/rope_weighing.py; issue 29).
    weighing: str = "estimator"
    # The rope-modes weighing's rebuilds: applied at a fixed cycle, waited for (lockstep: reproducible),
    # or at the first cycle they are ready (False: paced).
    weighing_wait: bool = True
    budgets_us: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.budgets_us:
            period_us = 1e6 / self.rate_hz
            # shares of the period; the rest is the bus (SYNC, TPDO wait, RPDOs) and slack
            share = {"read": 0.02, "estimate": 0.12, "plan": 0.01, "allocate": 0.08, "ipk": 0.08, "write": 0.02,
                     "safety": 0.02}
            self.budgets_us = {k: v * period_us for k, v in share.items()}

    @property
    def iteration_caps(self) -> dict[str, int]:
        return {"qp": self.qp_max_iter, "ipk_outer": self.ipk_outer_cap, "fpk": self.fpk_max_iter}


def loop_qp(n: int, cfg: "CycleConfig"):
    """The loop's piqp allocator: capped at ``qp_max_iter`` (a capped result is accepted when its
    residuals pass ``qp_tol_eq_N``), the loop's tolerances, its workspace set up once. Its
    ``last_code`` / ``last_iterations`` keep piqp's own status of the last call for the records."""
    return make_allocator("qp", n, 3, max_iter=cfg.qp_max_iter, eps_abs=cfg.qp_eps_abs, eps_rel=cfg.qp_eps_rel,
                          accept_capped_tol=cfg.qp_tol_eq_N, preconditioner_iter=cfg.qp_preconditioner_iter)


class ControlCycle:
    """The compute of one cycle (see the module docstring). Build once per run."""

    def __init__(self, robot: Any, cfg: CycleConfig, trajectory: Any = None,
                 model: RobotModel | None = None, columns: Sequence[str] | None = None) -> None:
        self.robot = robot
        self.cfg = cfg
        self.model = model or RobotModel.from_description(robot)
        m = self.model
        self.n = n = m.n
        self.period_s = 1.0 / cfg.rate_hz
        self.scaling = scaling_from_robot(robot)
        self.mpc = self.scaling.metres_per_count
        self.cpm = self.scaling.counts_per_metre
        self.res_N = self.scaling.tension_resolution_N
        self.ipk = make_ipk(m, cfg.method, cfg.allocator)
        self.qp: Any = None
        if cfg.method == "consistent" and cfg.allocator == "qp":
            self.qp = loop_qp(n, cfg)
            self.ipk.loop_qp = self.qp  # (the IPK's solve() keeps its own, tighter allocator)
        self.split = hasattr(self.ipk, "allocate") and hasattr(self.ipk, "finish")
        # The thesis FPK inverts the thesis IPK: with the loop's allocator, so that it inverts the
        # lengths this cycle commands (with another allocator it finds another model's pose).
        self.fpk = make_fpk(m, cfg.method, allocator=cfg.allocator) if cfg.method == "thesis" else make_fpk(m, cfg.method)
        self.start_pose = np.array(robot.start_pose, dtype=float)
        consistent = cfg.method == "consistent" and hasattr(self.ipk, "set_wrench")
        self.feedforward = bool(cfg.feedforward) and consistent
        self.mass_estimation = bool(cfg.mass_estimation) and consistent and cfg.use_tensions
        self.g = float(m.g)
        self.F_ext = tuple(float(v) for v in m.external_force)
        # The effective inertia of the feed-forward beyond the platform's mass (3 x 3, kg, {A}):
        # the share of the ropes' mass that moves with the platform (description: payload.rope_inertia_kg).
        self.payload_params = PayloadParams.from_robot(robot)
        self.rope_inertia = np.asarray(_rope_inertia(robot), dtype=float)
        if self.mass_estimation:
            from controller.mechanics.fpk import ConsistentFPK

            # Its own FPK: soft equilibrium rows (the tensions place the accelerating platform).
            self.est_fpk = ConsistentFPK(m, sigma_F=self.payload_params.force_sigma_N)
            self.estimator: Any = PayloadEstimator(self.est_fpk, self.period_s, self.start_pose, m.mass, m.anchors,
                                                   m.g, m.external_force, self.payload_params,
                                                   fpk_max_iter=cfg.fpk_max_iter)
        else:
            self.estimator = PoseEstimator(self.fpk, self.period_s, self.start_pose, fpk_max_iter=cfg.fpk_max_iter,
                                           mass_kg=m.mass)
        # The rope-modes weighing (cfg.weighing): its mass replaces the estimator's in the wrench.
        self.weigher: Any = None
        self._est_releases = 0             # the estimator's gate releases the weigher has been told of
        if cfg.weighing == "rope-modes" and self.mass_estimation:
            from controller.loop.rope_weighing import RopeModeWeighing

            pp = self.payload_params
            self.weigher = RopeModeWeighing(m, self.period_s, self.start_pose, (pp.mass_min_kg, pp.mass_max_kg),
                                            wait=cfg.weighing_wait)
        self.rope_id: RopeIdentifier | None = None
        if cfg.rope_identification and self.mass_estimation and n == 4 and math.isfinite(m.EA):
            self.rope_id = RopeIdentifier(m, self.period_s, RopeIdParams.from_robot(robot),
                                          hold_s=self.payload_params.load_cell_hold_s)
        # The wrench's damping force (payload.damping_N_s_m, N s/m, default 0: unstable through the
        # estimator at 250 N s/m, see DEFAULT_DAMPING_N_S_M); the pose-shift damping below replaces it.
        self.damping = np.asarray(_damping(robot), dtype=float) if self.mass_estimation else np.zeros(3)
        self.vel_now = [0.0, 0.0, 0.0]     # planned velocity at t_k, m/s
        self.damping_max_N = 0.1 * m.mass * m.g  # bound of the damping force per axis, N
        # Active damping (controller/loop/damping.py), with the payload estimator only: the pose
        # correction from its velocity (gain 0 by default) and the collocated per-cable damper.
        self.damping_params = DampingParams.from_robot(robot)
        ws = robot.section("workspace") if hasattr(robot, "section") else None
        bounds = ([ws["x_m"], ws["y_m"], ws["z_m"]] if ws is not None
                  else [(-math.inf, math.inf)] * 3)
        self.damper = ActiveDamping(self.damping_params, self.period_s, bounds,
                                    enabled=bool(cfg.damping) and self.mass_estimation)
        self.commanded = [0.0, 0.0, 0.0]   # the pose the IPK is solved for: desired + damping shift
        dp = self.damping_params
        self.cable_damper = CableDamping.from_params(n, dp, self.period_s,
                                                     enabled=bool(cfg.damping) and self.mass_estimation)
        # The allocation's tower tensions (N) of the last cycles: the lengths commanded in cycle j are
        # for the pose at t_{j+1} + lead = t_{j+d} (d = (period + lead) / period), so the load cells at
        # t_k are compared with the tensions of cycle k - d, the ring's row d - 1 before its newest
        # (the newest is cycle k - 1's; a ring allocated once).
        self._T_delay = max(0, int(round((self.period_s + cfg.lead_s) / self.period_s)) - 1)
        self._T_ring = [[math.nan] * n for _ in range(self._T_delay + 1)]  # (lists: cheaper per element)
        self._T_k = 0
        self._rope_kz = float(dp.cable_vertical_inertia_N_s2_m)
        self._T_qs = np.zeros(n)           # the tensions less the ropes' vertical inertia (estimate), N
        self._est_kz = float(self.payload_params.tension_inertia_N_s2_m)
        self.accel_des = [0.0, 0.0, 0.0]   # planned acceleration at the commanded time, m/s^2
        self.accel_now = [0.0, 0.0, 0.0]   # planned acceleration at t_k (the estimator's inertia)
        self.mass_used = float(m.mass)     # the mass of this cycle's wrench, kg
        # The end-effector's mass known from outside the loop, kg (NaN: not known, the default). When
        # finite the wrench uses it instead of the estimate's low-pass (the estimator runs on, and its
        # estimate is recorded): the payload-floor study's oracle sets it from the plant's truth every
        # cycle (controller/commands/payload_floor.py), to measure what perfect knowledge of the mass
        # leaves to the ropes' dynamics.
        self.known_mass_kg = math.nan
        # A study's oracle (controller/offline/oracles.py; None in every run): ``before_estimate(cycle)``
        # and ``after_estimate(cycle)`` around the estimate stage, to tell the estimator and the wrench
        # the plant's truth. Only offline studies set it (one attribute test per cycle otherwise).
        self.oracle: Any = None
        tau = float(((getattr(robot, "raw", {}) or {}).get("payload", {}) or {}).get("mass_filter_s", DEFAULT_MASS_FILTER_S))
        self._mass_alpha = 1.0 if tau <= 0.0 else 1.0 - math.exp(-self.period_s / tau)
        # The pretension calibration before the path (rope_identification.py, RopeIdParams.pretension_N):
        # its duration, s (0 without it or the rope identification), its amplitude, N, its start on the
        # loop's clock, s, and the allocation's reference tensions it sets, N (a buffer).
        rp = self.rope_id.p if self.rope_id is not None else None
        on = rp is not None and cfg.rope_calibration and rp.pretension_N > 0.0
        self.cal_s = float(rp.pretension_s) if on else 0.0
        self.cal_N = float(rp.pretension_N) if rp is not None else 0.0
        self._cal_t0 = 0.0
        self._cal_ref = np.zeros(n)
        self._cal_mass0 = math.nan         # the mass weighed at rest when the calibration's hold began, kg
        self.calibrating = False
        self.trajectory = trajectory
        self.t_run0 = 0.0                  # trajectory time origin (s on the loop's grid)
        self.moving = False
        self._t_now = 0.0
        self.fresh = True  # every TPDO of this cycle arrived (compute)
        # state
        self.offset_m = [0.0] * n          # length = counts * mpc + offset (start-pose reference)
        self.lengths = np.zeros(n)
        self.tensions = np.zeros(n)
        self.target_counts = [0] * n
        self.length_cmd = np.full(n, np.nan)
        self.desired = [0.0, 0.0, 0.0]     # pose for the next SYNC (what this cycle commands)
        self.desired_now = [0.0, 0.0, 0.0]  # p_des(t_k): the pose the plant should have at this SYNC
        self.prev: Any = None              # last IPKResult (warm start)
        self.ipk_status = 0
        self.ipk_outer = 0
        self.qp_fallback = 0
        self.fallbacks = 0
        self.ipk_failures = 0
        self.last_sol: Any = None
        self.clock = StageClock(len(STAGES))
        cols = list(columns) if columns is not None else cycle_columns(n)
        self.col = {c: i for i, c in enumerate(cols)}
        self.row = np.full(len(cols), np.nan)

    # ---- reference ---------------------------------------------------------------------------------
    def set_reference(self, counts: Sequence[int], pose: Sequence[float] | None = None,
                      mass_kg: float | None = None) -> np.ndarray:
        """Map the encoder counts at rest at ``pose`` (default: the configured start pose) to the
        controller's IPK lengths there: ``length_i = counts_i * mpc + offset_i``. Returns the lengths.

        ``mass_kg``: the end-effector's mass at rest there (default the model's): a platform heavier
        than the model hangs on longer cables at the same pose (the payload estimator weighs it first)."""
        pose = self.start_pose if pose is None else np.asarray(pose, dtype=float)
        if hasattr(self.ipk, "set_wrench"):
            m = self.model.mass if mass_kg is None else float(mass_kg)
            Fe = self.F_ext
            self.ipk.set_wrench(-Fe[0], -Fe[1], m * self.g - Fe[2])
        res = self.ipk.solve(pose)
        if not res.converged:
            raise RuntimeError(f"IPK at the reference pose {tuple(pose)} failed: {res.status}")
        for i in range(self.n):
            self.offset_m[i] = float(res.lengths_m[i]) - counts[i] * self.mpc
        self.prev = res
        self.length_cmd[:] = res.lengths_m
        return np.array(res.lengths_m, dtype=float)

    def lengths_to_counts(self, lengths: Sequence[float], out: list[int]) -> None:
        cpm, off = self.cpm, self.offset_m
        L = lengths.tolist() if hasattr(lengths, "tolist") else lengths  # (floats: numpy's scalars cost more)
        for i in range(self.n):
            out[i] = int(round((L[i] - off[i]) * cpm))

    def counts_to_lengths(self, counts: Sequence[int]) -> list[float]:
        """Drive counts -> the controller's lengths (m), the inverse of :meth:`lengths_to_counts`."""
        mpc, off = self.mpc, self.offset_m
        return [counts[i] * mpc + off[i] for i in range(self.n)]

    # ---- stages ----------------------------------------------------------------------------------------
    def read(self, positions: Sequence[int], tension_units: Sequence[int]) -> None:
        mpc, res = self.mpc, self.res_N
        for i in range(self.n):
            self.lengths[i] = positions[i] * mpc + self.offset_m[i]
            self.tensions[i] = tension_units[i] * res

    def estimate(self) -> None:
        # Load-cell tensions only help the consistent model: the thesis and straight models predict
        # tensions the real cables do not have, and their FPK would be pulled off by them.
        use = self.cfg.use_tensions and self.cfg.method == "consistent"
        oracle = self.oracle
        if oracle is not None:
            oracle.before_estimate(self)
        if self.mass_estimation:
            a = self.accel_now
            if self.moving and self.trajectory is not None:
                # (max: the path waits at its start while the pretension calibration runs)
                self.trajectory.accel_at(max(self._t_now - self.t_run0, 0.0), a)
            else:
                a[0] = a[1] = a[2] = 0.0
            T = self.tensions
            if self._est_kz > 0.0:
                # The tower tensions less what the ropes' own vertical inertia adds at the planned
                # acceleration (payload.tension_inertia_N_s2_m, off by default: PayloadParams).
                Tq = self._T_qs
                kz = self._est_kz * a[2]
                for i in range(self.n):
                    Tq[i] = T[i] - kz
                T = Tq
            est = self.estimator
            w = self.weigher
            if w is not None:
                # The weighed mass is the estimator's too: its load-cell gate and its pose then judge the
                # tensions with the mass the commanded lengths were solved for (with its own, held while
                # it rejects the load cells, the gate rejected them along the sweep and the dampers,
                # which trust only that gate, were off for most of 330-480 s).
                # While the gate has let the tensions in after a long rejection (a payload put on or
                # taken off), the estimator's mass moves to the new one on its own and the weigher is
                # released too (its biases' random walk alone is slow to follow a payload).
                if est.innovation_releases != self._est_releases:
                    self._est_releases = est.innovation_releases
                    w.release(est.params.innovation_release_kg)
                m = w.step(self.lengths, self.tensions, self.fresh)
                if math.isfinite(m) and not est.releasing:
                    est.set_mass(m)
            est.update(self.lengths, T, a, self.fresh)
            rid = self.rope_id
            if rid is not None and self.fresh and rid.step(est, self.lengths, T, a, self.g, self.F_ext, self.moving):
                self._apply_rope()
                if est.hold_mass and rid.mass_known == rid.mass_known:
                    # The calibration with the known mass applies the rope at rest: the held mass is
                    # what the same readings weigh with it (a heavier rope than the model: less of the
                    # weighed mass is payload), so the commanded lengths at the start pose stay put,
                    # and it is the known mass once the rope is right.
                    m = self._cal_mass0 + rid.weighed_shift(self.g)
                    est.set_mass(m)
                    self.mass_used = est.mass_estimate
        else:
            self.estimator.update(self.lengths, self.tensions if use else None, None, self.fresh)
        if oracle is not None:
            oracle.after_estimate(self)

    def mass_estimate(self) -> float:
        """The end-effector's mass this cycle's wrench follows, kg: the rope-modes weighing's once it has
        weighed (cfg.weighing), else the payload estimator's."""
        w = self.weigher
        if w is not None and w.mass_kg == w.mass_kg:
            return w.mass_kg
        return self.estimator.mass_estimate

    def close(self) -> None:
        """Release what the cycle started beside it (the weighing's helper thread)."""
        if self.weigher is not None:
            self.weigher.close()

    def start_motion(self, t_s: float, trajectory: Any) -> None:
        """Begin the trajectory at loop time ``t_s`` (its first waypoint is the estimated start)."""
        self.trajectory = trajectory
        # With the pretension calibration the path starts cal_s later: the platform is held at the
        # start pose meanwhile (the trajectory's time is clamped at 0) and the run lasts that longer.
        self.t_run0 = t_s + self.cal_s
        self._cal_t0 = t_s
        self.calibrating = self.cal_s > 0.0
        self.moving = True
        if self.mass_estimation:
            # the wrench's (low-passed) mass starts at the estimate weighed at rest, not the model's
            self.mass_used = float(self.mass_estimate())
        # The dampers start from rest: the tensions allocated before (for the model's mass, before the
        # robot was weighed) are no reference for the motion's (a step of the reference would be read
        # as a tension change and paid out); the ring refills within (period + lead) / period cycles.
        self.cable_damper.reset()
        self.damper.reset()
        for row in self._T_ring:
            for i in range(self.n):
                row[i] = math.nan
        if self.rope_id is not None:
            # the encoder reference as it stands (at rest, the start pose) is the model's rope's
            H0 = self.prev.H_N if self.prev is not None else [0.5 * float(t) for t in self.tensions]
            self.rope_id.start(self.start_pose, self.tensions, self.offset_m, H0)

    def _apply_rope(self) -> None:
        """The identified rope (weight per metre, compliance) into the IPK and the FPKs, and the
        encoder reference moved with it (rope_identification.py): parameters in place, nothing built."""
        rid = self.rope_id
        w, ie = rid.w, rid.inv_EA
        self.ipk.set_rope(w, ie)
        self.fpk.set_rope(w, ie)
        self.est_fpk.set_rope(w, ie)
        ref = rid.offset_ref
        for i in range(self.n):
            self.offset_m[i] = ref[i] + rid.reference_shift(i)

    def plan(self, t_s: float) -> None:
        """Desired pose for the next SYNC: p_des(t_{k+1} + lead) (hold the start pose until moving)."""
        d = self.desired
        ad = self.accel_des
        if self.moving and self.trajectory is not None:
            # (clamped at 0: before the path's start, the pretension calibration, the start pose held)
            tc = max(t_s + self.period_s + self.cfg.lead_s - self.t_run0, 0.0)
            tn = max(t_s - self.t_run0, 0.0)
            self.trajectory.pose_at(tc, d)
            if self.feedforward:
                self.trajectory.accel_at(tc, ad)
            # the pose the plant should have now: what tracking is measured against
            self.trajectory.pose_at(tn, self.desired_now)
            if self.mass_estimation:
                self.trajectory.velocity_at(tn, self.vel_now)
        elif self.trajectory is not None:
            self.trajectory.pose_at(0.0, d)
            self.trajectory.pose_at(0.0, self.desired_now)
            ad[0] = ad[1] = ad[2] = 0.0
            vn = self.vel_now
            vn[0] = vn[1] = vn[2] = 0.0
        c = self.commanded
        c[0], c[1], c[2] = d[0], d[1], d[2]
        dm = self.damper
        cd = self.cable_damper
        if dm.enabled or cd.enabled:
            # Both dampers are fed back only on a measured pose with the load cells in (the Newton
            # model's velocity is otherwise a prediction from the plan), and only once the motion has
            # started. (A cycle with a TPDO missing keeps the trust: its readings are a cycle old, not wrong.)
            est = self.estimator
            trusted = (self.moving and (est.measured or not self.fresh) and est.load_cells_consistent
                       and not est.load_cells_latched)
        if dm.enabled and self.trajectory is not None:
            dm.update(est.pose, est.velocity, self.desired_now, self.vel_now, trusted)
            dm.apply(c)
        if cd.enabled:
            ring = self._T_ring
            # The reference: the allocation's tower tensions for t_k, plus what the ropes' own vertical
            # inertia adds at the planned acceleration (the allocation, a force on the platform, leaves
            # it out). (A reference scaled by the mass the estimator sees before the wrench's low-pass does, so
            # that the payload's arrival is not yielded to, was measured: the peak drop 177 mm instead
            # of 221, but the estimate swings with the ringing and the damping halved: 7.9 mm rms
            # from 3 s after the ramp instead of 3.3. Not used.)
            cd.update(self.tensions.tolist(), ring[(self._T_k - self._T_delay) % len(ring)], trusted,
                      self._rope_kz * self.accel_now[2])

    def set_wrench(self) -> None:
        """The allocation's wrench for this cycle: b = m (g e_z + a) + M_r a - F (see the module docstring)."""
        km = self.known_mass_kg
        if km == km:  # a mass known from outside (not NaN)
            m = km
        elif self.mass_estimation:
            # The wrench's mass: the estimate through a first-order low-pass (payload.mass_filter_s).
            # Fed back at the estimator's own bandwidth the mass closes a loop through the ropes'
            # dynamics (IPK -> lengths -> platform and ropes -> tower tensions -> mass) that the
            # dynamic plant showed to be unstable; below it the loop only follows the payload.
            m = self.mass_used + self._mass_alpha * (self.mass_estimate() - self.mass_used)
        else:
            m = self.model.mass
        self.mass_used = m
        if not (self.feedforward or self.mass_estimation):
            return  # the model's own b (set at construction), as before
        Fe = self.F_ext
        if self.feedforward:
            a0, a1, a2 = self.accel_des
            M = self.rope_inertia
            bx = m * a0 + M[0, 0] * a0 + M[0, 1] * a1 + M[0, 2] * a2 - Fe[0]
            by = m * a1 + M[1, 0] * a0 + M[1, 1] * a1 + M[1, 2] * a2 - Fe[1]
            bz = m * (self.g + a2) + M[2, 0] * a0 + M[2, 1] * a1 + M[2, 2] * a2 - Fe[2]
        else:
            bx, by, bz = -Fe[0], -Fe[1], m * self.g - Fe[2]
        C = self.damping
        if self.mass_estimation and self.estimator.measured:
            # (only on a measured velocity; each axis' force bounded: a bad estimate cannot throw the platform)
            vp, ve = self.vel_now, self.estimator.velocity
            fmax = self.damping_max_N
            for k in range(3):
                f = -C[k] * (float(ve[k]) - vp[k])
                f = fmax if f > fmax else (-fmax if f < -fmax else f)
                if k == 0:
                    bx += f
                elif k == 1:
                    by += f
                else:
                    bz += f
        self.ipk.set_wrench(bx, by, bz)

    def allocate_and_ipk(self) -> None:
        """Allocation then IPK (split for the consistent method, timed as two stages)."""
        p = self.commanded
        ipk = self.ipk
        if self.calibrating:
            self._pretension(ipk)
        self.set_wrench()
        if self.split:
            # (the consistent IPK's fused step: one kernel and piqp, then one kernel; see ipk.py)
            ipk.step_allocate(p, self.prev)
            self.clock.mark(ST_ALLOC)
            res = ipk.step_finish(p)
            sol = res.allocation
            outer = 1
            cap, tol = self.cfg.ipk_outer_cap, self.cfg.ipk_tol_N
            stol = self.cfg.ipk_tol_span_m
            while outer < cap and (res.equilibrium_residual_N > tol or res.span_residual_m > stol) and sol.ok:
                sol = ipk.allocate(p, None, _keep_state=True, allocator=self.qp)
                res = ipk.finish(p, sol)
                outer += 1
            # Accepted at the loop's tolerance (the IPK's own ``converged`` is its offline one, 1e-6 N).
            accepted = res.converged or (res.equilibrium_residual_N <= tol and res.span_residual_m <= stol
                                         and sol.ok)
        else:
            self.clock.mark(ST_ALLOC)  # allocation is inside the method's solve
            res = ipk.solve(p, self.prev)
            sol = res.allocation
            outer = int(getattr(res, "outer_iterations", 1) or 1)
            accepted = res.converged
        self.ipk_outer = outer
        self.last_sol = sol
        fb = 1 if (sol is not None and self.qp is not None and getattr(sol, "solver", "qp") != "qp") else 0
        self.qp_fallback = fb
        self.fallbacks += fb
        L = res.lengths_m
        Ll = L.tolist()  # (floats: numpy's scalars cost more per element)
        if accepted and math.isfinite(sum(Ll)):
            self.prev = res
            self.ipk_status = 0
            if self.cable_damper.enabled:
                self._T_k += 1
                self._T_ring[self._T_k % len(self._T_ring)][:] = res.tensions_tower_N.tolist()
                self.cable_damper.apply(Ll)
            self.length_cmd[:] = Ll
        else:
            self.ipk_status = 1       # hold the previous lengths; the record says so
            self.ipk_failures += 1
            if math.isfinite(float(np.sum(L))) and self.split:
                self.prev = res       # keep the Newton state moving towards the new pose
        self.last_res = res

    def _pretension(self, ipk: Any) -> None:
        """The pretension calibration's reference tension for this cycle (RopeIdParams.pretension_N):
        the allocation's objective |T_e - r|^2 with r = pretension_N x s(t) x (+1, -1, +1, -1), s a
        smooth 0 -> 1 -> 0 over the middle three fifths of ``cal_s`` (at rest before and after); the model's
        objective (r = None, the same as r = 0) once it is over. At a fixed pose the 4 tensions have
        one free combination, the internal force; with the towers above the platform it is not
        "all up" (that would lift it) but alternates around the frame: the cables in the
        description's order around it, 1 and 3 up, 2 and 4 down. The allocation projects r on it.
        For the commanded time (t_{k+1} + lead): the lengths the drives reach then."""
        u = (self._t_now + self.period_s + self.cfg.lead_s - self._cal_t0) / self.cal_s
        rid, est = self.rope_id, self.estimator
        if u >= 1.0:
            ipk.ref = None
            self.calibrating = False
            est.hold_mass = False
            rid.end_calibration()
            return
        # Five fifths: at rest, up, held, down, at rest. The first at rest with the load cells' gate
        # as on the path: a bad cell shows there (a rope the model has wrong does not: the encoder
        # reference was taken there) and the supervision stops the run; from the second on the gate
        # is off and the mass held (the disagreement is the calibration's signal). The ramps are
        # raised cosines: their rate is continuous, so they do not ring the ropes.
        first = u < 0.2
        if not first and not est.hold_mass:
            self._cal_mass0 = est.mass_estimate  # (the mass weighed at rest, the model's rope)
        rid.calibrating = not first
        est.hold_mass = not first
        if first or u >= 0.8:
            s = 0.0
        elif u < 0.4:
            s = 0.5 - 0.5 * math.cos(5.0 * math.pi * (u - 0.2))
        elif u < 0.6:
            s = 1.0
        else:
            s = 0.5 + 0.5 * math.cos(5.0 * math.pi * (u - 0.6))
        a = s * self.cal_N
        r = self._cal_ref
        for i in range(self.n):
            r[i] = a if i % 2 == 0 else -a
        ipk.ref = r

    def write(self) -> None:
        self.lengths_to_counts(self.length_cmd, self.target_counts)

    def supervised(self) -> float:
        """Close the safety stage (the supervision and the target clamp, run by the loop after
        :meth:`compute`): the cycle's compute time from read to the final targets, us."""
        c = self.clock
        c.mark(ST_SAFETY)
        return c.end()

    def hold_actual(self, positions: Sequence[int]) -> None:
        """Targets := actual positions (enabling: no jump when the drive starts following)."""
        for i in range(self.n):
            self.target_counts[i] = int(positions[i])

    def compute(self, t_s: float, positions: Sequence[int], tension_units: Sequence[int], fresh: bool = True) -> float:
        """read -> estimate -> plan -> allocate -> IPK -> write; returns the compute time, us.
        ``fresh``: every drive's TPDO of this cycle arrived (False: some reading is a cycle or more old)."""
        c = self.clock
        c.begin()
        self._t_now = t_s
        self.fresh = fresh
        self.read(positions, tension_units)
        c.mark(ST_READ)
        self.estimate()
        c.mark(ST_EST)
        self.plan(t_s)
        c.mark(ST_PLAN)
        self.allocate_and_ipk()
        c.mark(ST_IPK)
        self.write()
        c.mark(ST_WRITE)
        return c.end()

    # ---- record row ------------------------------------------------------------------------------------
    def fill_row(self) -> np.ndarray:
        """Write this cycle's solver and pose fields into the preallocated record row."""
        r, col = self.row, self.col
        res = self.last_res if hasattr(self, "last_res") else None
        t = self.clock.times_us
        for k, s in enumerate(STAGES):
            r[col[f"t_{s}_us"]] = t[k]
        r[col["t_cycle_us"]] = self.clock.total_us
        if res is not None:
            it = res.iterations
            r[col["ipk_iterations_max"]] = max(it) if len(it) else 0
            r[col["ipk_iterations_sum"]] = sum(it)
            r[col["ipk_residual"]] = res.equilibrium_residual_N
        r[col["ipk_status"]] = self.ipk_status
        r[col["ipk_outer"]] = self.ipk_outer
        est = self.estimator
        r[col["fpk_iterations"]] = est.fpk_iterations
        r[col["fpk_residual"]] = est.fpk_residual
        sol = self.last_sol
        if self.qp is not None:
            r[col["qp_iterations"]] = self.qp.last_iterations
            r[col["qp_status"]] = self.qp.last_code
        elif sol is not None:
            r[col["qp_iterations"]] = sol.iterations
            r[col["qp_status"]] = sol.code
        if sol is not None:
            r[col["qp_residual"]] = sol.eq_residual
        r[col["qp_fallback"]] = self.qp_fallback
        r[col["nis"]] = est.nis
        if "estimate_source" in col:
            r[col["estimate_source"]] = est.source
        if "mass_est_kg" in col:
            r[col["mass_est_kg"]] = est.mass_estimate
        if "mass_weighed_kg" in col and self.weigher is not None:
            r[col["mass_weighed_kg"]] = self.weigher.mass_kg
        if "ea_scale" in col:
            rid = self.rope_id
            r[col["ea_scale"]] = rid.ea_scale if rid is not None else 1.0
            r[col["rope_weight_scale"]] = rid.omega if rid is not None else 1.0
        dn = self.desired_now
        r[col["desired_x"]], r[col["desired_y"]], r[col["desired_z"]] = dn[0], dn[1], dn[2]
        p = est.pose
        r[col["est_x"]], r[col["est_y"]], r[col["est_z"]] = p[0], p[1], p[2]
        n = self.n
        Tcmd = res.tensions_N if res is not None else None
        for i in range(n):
            j = i + 1
            if Tcmd is not None:
                r[col[f"tension_cmd_{j}"]] = Tcmd[i]
            r[col[f"tension_meas_{j}"]] = self.tensions[i]
            r[col[f"length_cmd_{j}"]] = self.length_cmd[i]
            r[col[f"length_meas_{j}"]] = self.lengths[i]
        cd = self.cable_damper
        if "damping_active" in col:
            off = cd.offset
            for i in range(n):
                r[col[f"damping_dl_{i + 1}"]] = off[i]
            r[col["damping_active"]] = 1.0 if (cd.active or self.damper.active) else 0.0
        return r


class _DriveImage:
    """What the bus adapter (controller.loop.can_io.CanIO) holds of the drives' TPDOs, for
    :func:`time_cycle_compute`'s safety stage: every drive answered this cycle, in OPERATION ENABLED
    and following, at the counts and tension units of the perfect servo (the lists given)."""

    def __init__(self, n: int, statusword: int, position: list, tension: list) -> None:
        self.statusword = [statusword] * n
        self.position = position
        self.tension = tension
        self.tpdo_cycle = [0] * n
        self.tpdo_rejected = [0] * n
        self.tpdo_bad_length = [0] * n
        self.bad_frames = 0


def _rope_inertia(robot: Any) -> np.ndarray:
    """payload.rope_inertia_kg of the description: a number (isotropic, kg), 3 numbers (the
    diagonal) or 3 x 3 (kg, frame {A}); default 0."""
    raw = getattr(robot, "raw", {}) or {}
    v = (raw.get("payload", {}) or {}).get("rope_inertia_kg", 0.0)
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        return np.eye(3) * float(a)
    if a.shape == (3,):
        return np.diag(a)
    return a.reshape(3, 3)


def _damping(robot: Any) -> list[float]:
    """payload.damping_N_s_m of the description (3 numbers, N s/m, frame {A}); default
    DEFAULT_DAMPING_N_S_M."""
    raw = getattr(robot, "raw", {}) or {}
    v = (raw.get("payload", {}) or {}).get("damping_N_s_m", DEFAULT_DAMPING_N_S_M)
    return [float(x) for x in v]


#: Time constant of the low-pass between the mass estimate and the wrench, s (payload.mass_filter_s).
#: Measured on the dynamic plant: 0 (the estimate itself) ran away; 1 and 2 s track alike after a
#: payload; 6 s tracks best without one (0.63 / 2.07 mm against 0.82 / 2.89 at 2 s). A fast path for
#: large changes (0.1 s beyond 8 kg) made the ringing after a +100 kg payload a limit cycle.
DEFAULT_MASS_FILTER_S = 2.0

#: Active damping gains (N s/m, x y z) when the description has none: 0. Measured on the dynamic plant
#: (MoorDyn, 20 segments), 250 N s/m on z alone (0.1 of critical for the 0.81 Hz mode) or 800 on z
#: with 400 on x, y made the loop unstable: a change of the lengths reaches the platform through the
#: ropes (their transverse waves take ~0.9 s along 56 m), so the velocity feedback arrives late.
DEFAULT_DAMPING_N_S_M = (0.0, 0.0, 0.0)


def time_cycle_compute(robot: Any, rate_hz: float = 250.0, n_cycles: int = 2000, method: str = "consistent",
                       trajectory: str = "thesis", warmup: int = 200, freeze_gc: bool = True,
                       cfg: CycleConfig | None = None) -> dict[str, Any]:
    """Time one whole cycle's compute (read -> write -> safety) along a trajectory, without a bus.

    The feedback of cycle k is the counts commanded in cycle k-1 (a perfect servo) and the allocated
    tower tensions, so the estimator, allocation and IPK see what they see on the rig; the safety
    supervision (controller.loop.safety, the description's thresholds) reads them as the drives
    would report them (fresh every cycle, OPERATION ENABLED and following) and clamps the targets,
    as the loop's runner does. Returns ``{"p50_us", "p99_us", "max_us", "mean_us", "cycles",
    "ipk_iterations": {"mean", "max"}, "qp_fallbacks", "stages_p50_us": {...}, "safety_detections"}``.
    For ``cablebot bench`` and the benchmark script.
    """
    import gc

    from protocol import cia402

    from controller.loop.safety import CapacityTable, SafetyLimits, SafetyMonitor
    from controller.loop.trajectory import load_trajectory

    # As `cablebot run` runs it: feed-forward, the payload estimator and the active damping on
    # (consistent method), the description's jerk limit.
    cfg = cfg or CycleConfig(rate_hz=rate_hz, method=method, feedforward=True, mass_estimation=True, damping=True)
    cyc = ControlCycle(robot, cfg)
    j_max = (getattr(robot, "raw", {}) or {}).get("motion", {}).get("max_jerk_m_s3")
    traj = load_trajectory(trajectory, j_max=None if j_max is None else float(j_max)).with_start(cyc.start_pose)
    cyc.trajectory = traj
    counts0 = [int(round(v * cyc.cpm)) for v in cyc.ipk.solve(cyc.start_pose).lengths_m]
    cyc.set_reference(counts0)
    cyc.start_motion(0.0, traj)
    pos = list(counts0)
    ten = [0] * cyc.n
    period = 1.0 / rate_hz
    safety = SafetyMonitor(robot.node_ids, SafetyLimits.from_robot(robot, period), cyc.model,
                           CapacityTable(cyc.model, method, traj))
    sw = (cia402.SW_READY_TO_SWITCH_ON | cia402.SW_SWITCHED_ON | cia402.SW_OPERATION_ENABLED
          | cia402.SW_VOLTAGE_ENABLED | cia402.SW_QUICK_STOP | cia402.SW_FOLLOWS_COMMAND)
    drives = _DriveImage(cyc.n, sw, pos, ten)
    detections = 0
    total = warmup + n_cycles
    times = np.zeros(n_cycles)
    stages = np.zeros((n_cycles, len(STAGES)))
    iters = np.zeros((n_cycles, cyc.n))
    fb = 0
    was = gc.isenabled()
    try:
        for k in range(total):
            if k == warmup and freeze_gc:
                gc.collect()
                gc.freeze()
                gc.disable()
            drives.tpdo_cycle[:] = [k] * cyc.n
            cyc.compute(k * period, pos, ten)
            detections += safety.step(k, True, drives, cyc, k * period) is not None
            targets = safety.clamp(cyc.target_counts, True)
            safety.record_targets(k, targets)
            us = cyc.supervised()
            pos[:] = targets
            T = cyc.last_res.tensions_tower_N
            for i in range(cyc.n):
                ten[i] = int(round(float(T[i]) / cyc.res_N)) if math.isfinite(float(T[i])) else 0
            if k >= warmup:
                j = k - warmup
                times[j] = us
                stages[j] = cyc.clock.times_us
                iters[j] = cyc.last_res.iterations
                fb += cyc.qp_fallback
    finally:
        if freeze_gc:
            gc.unfreeze()
            if was:
                gc.enable()
        cyc.close()
    return {
        "p50_us": float(np.percentile(times, 50)), "p99_us": float(np.percentile(times, 99)),
        "max_us": float(times.max()), "mean_us": float(times.mean()), "cycles": n_cycles,
        "rate_hz": rate_hz, "method": method, "trajectory": trajectory,
        "ipk_iterations": {"mean": float(iters.mean()), "max": int(iters.max())},
        "qp_fallbacks": fb, "safety_detections": detections,
        "stages_p50_us": {s: float(np.percentile(stages[:, k], 50)) for k, s in enumerate(STAGES)},
    }
