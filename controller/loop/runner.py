"""The main job on any python-can bus: configure the drives, enable them, run the fixed-rate cycle.

:class:`Controller` composes the pieces: :class:`~controller.loop.can_io.CanIO` (bus side),
:class:`~controller.loop.supervision.DriveGroup` (CiA 402 master), :class:`~controller.loop.cycle.ControlCycle`
(compute), :class:`~controller.loop.clock.FixedRateLoop` (timing) and :class:`~controller.loop.recorder.Recorder`
(run folder). It knows nothing about the emulator: the embedded rig of ``cablebot run`` passes a
``truth`` callable (the plant's truth at the last SYNC: an object with ``pose_m``, ``velocity_m_s``,
``tensions_tower_N`` and ``mass_kg``, or a bare pose) and nothing else.

Order of a run:
1. the trajectory is checked against the workspace and tension bounds with the IPK (refused with an
   InputError before any frame is sent);
2. configuration phase over SDO (blocking is fine: nothing moves);
3. a few SYNCs with the drives disabled: the start-pose reference maps the encoder counts to the
   IPK lengths, and the estimator finds the start pose; the move from it to the first waypoint is
   checked too;
4. warm-up computes, then the real-time settings and a frozen GC;
5. the cyclic phase: enabling (targets := actual), running, then a controlled stop (shutdown at the
   end, quick stop of all drives on any fault, shutdown on SIGINT / SIGTERM); after a fault stop, with
   the plant's truth, the cycles go on until the platform is at rest (controller/loop/post_fault.py).
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from protocol.errors import ConfigurationError, InputError

from controller.loop import realtime
from controller.loop.can_io import CanIO
from controller.loop.cycle import ControlCycle, CycleConfig
from controller.loop.clock import FixedRateLoop
from controller.loop.mcap_log import mcap_process_for_run
from controller.loop.post_fault import LIMIT_S as POST_FAULT_LIMIT_S, PostFaultRecording
from controller.loop.recorder import Recorder, machine_description, new_run_id
from controller.loop.records import cycle_columns
from controller.loop.safety import CapacityTable, SafetyLimits, SafetyMonitor
from controller.loop.damping import CableDamping
from controller.loop.recovery import RECOVER, RECOVERED, CableBreakRecovery, RecoveryParams
from controller.loop.supervision import (DONE, ENABLING, QUICK_STOP, RECOVERY, RUNNING, SHUTDOWN, DriveGroup, Fault, Limits,
                                        configure_drives, cycles_of, drive_config_from_robot, tpdo_limits)
from controller.loop.trajectory import DEFAULT_A_MAX, DEFAULT_V_MAX, check_feasible, ipk_pose_check, load_trajectory

PHASE_CODES = {ENABLING: 0, RUNNING: 1, QUICK_STOP: 2, SHUTDOWN: 3, DONE: 4, RECOVERY: 5}
SUMMARY_COLUMNS = ("t_cycle_us", "tracking_error_mm", "pose_error_mm", "ipk_iterations_max", "ipk_iterations_sum",
                   "qp_fallback", "phase", "lateness_us", "mass_est_kg", "mass_weighed_kg")


@dataclass
class RunOptions:
    rate_hz: float = 100.0
    duration_s: float | None = None  # None: the trajectory's duration + settle_s
    settle_s: float = 0.5           # after the trajectory's end: the plant comes to rest at its last pose
    trajectory: str = "thesis"
    method: str = "consistent"
    interface: str | None = None
    channel: str | None = None
    log_dir: str = "logs"
    paced: bool = True              # real-time pacing (False: lockstep as fast as possible)
    realtime: bool = True           # try SCHED_FIFO / mlockall / gc freeze
    cpus: list[int] | None = None
    tpdo_wait_share: float = 0.6    # TPDO deadline as a share of the period (paced)
    tpdo_wait_lockstep_s: float = 0.5
    lead_s: float | None = None     # extra look-ahead of the plan, s
    v_max: float = DEFAULT_V_MAX    # path speed limit, m/s
    a_max: float = DEFAULT_A_MAX    # path acceleration limit, m/s^2
    sync_time: bool = False         # motion time = SYNC count x period (the embedded lockstep rig)
    # After a fault stop, with the plant's truth: the cycles go on until the platform is at rest, at
    # most this long (s of plant time; 0 = end when the drives have stopped; post_fault.py).
    post_fault_limit_s: float = POST_FAULT_LIMIT_S
    # Inertial feed-forward and online payload mass (cli.md: `cablebot run` defaults both on; the
    # library default keeps the static controller, which the static plant's tests measure).
    feedforward: bool = False
    mass_estimation: bool = False
    # Active damping (controller/loop/damping.py; cli.md: `cablebot run --damping`, default on).
    damping: bool = False
    rope_identification: bool = False  # the ropes' EA and weight identified online (cli.md: default on)
    # the pretension calibration at rest before the path (with rope_identification; default off)
    rope_calibration: bool = False
    # the wrench's mass: "estimator" (the payload estimator's) or "rope-modes" (rope_weighing.py)
    weighing: str = "estimator"
    run_id: str | None = None
    command: str = "cablebot run"
    plant: str | None = None        # the embedded rig's plant kind (recorded; None on a bus)
    plant_robot: dict[str, Any] | None = None  # the plant's raw description (recorded)
    scenario: dict[str, Any] | None = None     # the scenario played on the rig (recorded)
    extra: dict[str, Any] = field(default_factory=dict)


#: Where the wrench's mass comes from (--weighing): CycleConfig.weighing.
WEIGHINGS = ("estimator", "rope-modes")


class StopRequest:
    """Set by SIGINT / SIGTERM: the loop ends in a controlled stop at the next cycle."""

    def __init__(self) -> None:
        self.reason = ""
        self._old: dict[int, Any] = {}

    def __call__(self, signum, frame) -> None:
        if self.reason:  # second signal: stop now (the finally blocks still write the run folder)
            raise KeyboardInterrupt
        self.reason = "interrupted" if signum == signal.SIGINT else "terminated"

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self)

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()


def check_options(robot: Any, opts: RunOptions) -> None:
    """Refuse (InputError, exit 2) options that could not work, before anything is built or sent."""
    if not (opts.rate_hz > 0 and opts.rate_hz <= 1000.0):
        raise InputError(f"--rate {opts.rate_hz}: must be in (0, 1000] Hz")
    if opts.duration_s is not None and not (opts.duration_s > 0 and math.isfinite(opts.duration_s)):
        raise InputError(f"--duration {opts.duration_s}: must be a positive number of seconds")
    if not (opts.post_fault_limit_s >= 0.0 and math.isfinite(opts.post_fault_limit_s)):
        raise InputError(f"post_fault_limit_s {opts.post_fault_limit_s}: must be a finite number of seconds >= 0")
    if opts.rope_identification and not (opts.mass_estimation and opts.method == "consistent"):
        # (the identification eliminates the mass per cycle and reads the payload estimator's FPK)
        raise InputError("--rope-identification on: needs --mass-estimation on and --method consistent")
    if opts.weighing not in WEIGHINGS:
        raise InputError(f"--weighing {opts.weighing}: must be one of {', '.join(WEIGHINGS)}")
    if opts.weighing == "rope-modes":
        if not (opts.mass_estimation and opts.method == "consistent"):
            raise InputError("--weighing rope-modes: needs --mass-estimation on and --method consistent")
        if opts.rope_identification:
            # (the chain's modes and the static tensions are the model's rope; the identified one is not carried over)
            raise InputError("--weighing rope-modes: not with --rope-identification on (its modes are the model's rope)")
        if not math.isfinite(float(robot.axial_stiffness)):
            raise InputError("--weighing rope-modes: cable.axial_stiffness_N is inf (the ropes' modes need their EA)")
    if opts.rope_calibration and not opts.rope_identification:
        raise InputError("--rope-calibration on: needs --rope-identification on (it calibrates the identified rope)")
    if opts.rope_identification and not math.isfinite(float(robot.axial_stiffness)):
        raise InputError("--rope-identification on: cable.axial_stiffness_N is inf (an inextensible rope has no EA to identify)")
    # The master's heartbeat goes out at most once per cycle, so the drives' consumer timeout
    # (0x1016, written from bus.master_heartbeat_timeout_ms) must cover two heartbeat intervals
    # at this rate, or the drives would see a healthy master as lost in a normal run.
    bus_cfg = robot.section("bus")
    hb_interval_ms = max(float(bus_cfg["master_heartbeat_ms"]), 1000.0 / opts.rate_hz)
    if float(bus_cfg["master_heartbeat_timeout_ms"]) < 2.0 * hb_interval_ms:
        raise InputError(
            f"--rate {opts.rate_hz:g}: bus.master_heartbeat_timeout_ms = {bus_cfg['master_heartbeat_timeout_ms']} "
            f"is below two heartbeat intervals ({2.0 * hb_interval_ms:g} ms) at this rate; raise it or the rate")


class Controller:
    """One run of the controller on ``bus`` (see the module docstring)."""

    def __init__(self, robot: Any, opts: RunOptions, bus: Any, truth: Callable[[int], Any] | None = None,
                 versions: dict[str, str] | None = None, t0_monotonic: float | None = None) -> None:
        check_options(robot, opts)
        self.robot = robot
        self.opts = opts
        self.bus = bus
        self.truth = truth
        self.versions = versions or {}
        self.period_s = 1.0 / opts.rate_hz
        # The CSP pipeline (can-protocol.md 1.7): a target sent after SYNC_k is latched at SYNC_{k+1}
        # and the drive interpolates to it over the next period (0x60C2), so it is reached at
        # SYNC_{k+2}: plan one period beyond t_{k+1}. The drives' own loops are theirs to close.
        lead = self.period_s if opts.lead_s is None else opts.lead_s
        self.cfg = CycleConfig(rate_hz=opts.rate_hz, method=opts.method, lead_s=lead,
                               feedforward=opts.feedforward, mass_estimation=opts.mass_estimation,
                               damping=opts.damping, rope_identification=opts.rope_identification,
                               rope_calibration=opts.rope_calibration, weighing=opts.weighing,
                               weighing_wait=not opts.paced)
        self.cycle = ControlCycle(robot, self.cfg)
        # The path speed keeps the drives' lag e(v) = v^2/(2 a) well inside their following-error window.
        # A jerk limit (motion.max_jerk_m_s3) times the legs with ruckig: a continuous acceleration.
        j_max = robot.raw.get("motion", {}).get("max_jerk_m_s3")
        self.trajectory = load_trajectory(opts.trajectory, v_max=opts.v_max, a_max=opts.a_max,
                                          j_max=None if j_max is None else float(j_max))
        self.columns = cycle_columns(self.cycle.n)
        self.col = {c: i for i, c in enumerate(self.columns)}
        self.summary: dict[str, Any] = {}
        self.mass_true_final: float | None = None  # the plant's mass at the last cycle with truth (embedded rig)
        self.recorder: Recorder | None = None
        self.grant: realtime.RealtimeGrant | None = None
        # Threads the loop waits on besides the bus notifier (the embedded rig's emulator thread):
        # they get the loop's scheduling class one priority below it (see _helpers_realtime).
        self.helper_threads: list[threading.Thread] = []
        self._rt_helpers: list[int] = []
        self.stop = StopRequest()
        # The service's per-cycle hooks (controller/service/jobs.py ServiceLoop; None for `cablebot run`):
        # ``start_reference(ctl, io, network, rest_step)`` sets the encoder reference before the cyclic
        # phase; each cycle ``before_compute(k, t_s, t_rec)`` (commands, motion, state machine) and
        # ``after_cycle(k, t_rec)`` (the state snapshot); ``supervising`` / ``holding`` gate the
        # motion checks and hold the targets (no reference yet); the run ends on ``group.done`` or a
        # stop request only when ``keep_running()`` / ``ready_to_stop()`` say so.
        self.hooks: Any = None
        # Wall-clock marks (s since ``t0_monotonic``, the command's start; default: construction) of
        # the phases: constructed, checked, configured, start_checked, first_cycle, run_end.
        self._t0 = time.monotonic() if t0_monotonic is None else t0_monotonic
        self.wall: dict[str, float] = {"constructed": self._lap()}

    # ---- checks before anything moves --------------------------------------------------------------------
    def check_trajectory(self, traj: Any, record: bool = True) -> int:
        """Refuse an infeasible path (InputError naming the sample); with ``[safety] require_break_safe``
        also one that leaves the break-safe region. Without it, a description's break-safe map gives the
        path's unsafe share (the summary's ``break_safety``; ``record`` False: not this path's, e.g. the
        move from the estimated pose to the path's start)."""
        from controller.loop.break_safe_region import combined_check, from_description
        from controller.mechanics.ipk import make_ipk

        if not hasattr(self, "_break_safe_region"):   # read once per run (a CSV of ~1000 rows)
            self._break_safe_region = from_description(self.robot)
        region = self._break_safe_region
        required = bool(self.robot.section("safety").get("require_break_safe"))
        checker = make_ipk(self.cycle.model, self.opts.method)
        n = check_feasible(traj, combined_check(ipk_pose_check(checker, self.cycle.model), region, required))
        if region is not None and record:
            self.break_safety = {**region.path_share(traj), "required": required}
        return n

    # ---- the run -----------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        opts = self.opts
        self.check_trajectory(self.trajectory)   # InputError before any frame
        from protocol.pdo_layout import check_eds_files

        check_eds_files(self.robot)
        self.wall["checked"] = self._lap()
        run_id = opts.run_id or new_run_id()
        run_dir = Path(opts.log_dir) / run_id
        rec = Recorder(run_dir, self.columns, keep=SUMMARY_COLUMNS,
                       capacity=max(4096, int(4 * opts.rate_hz)), block_when_full=not opts.paced,
                       mcap=lambda d, cols: mcap_process_for_run(d, cols, self.robot.raw, opts.plant_robot))
        self.recorder = rec
        bus_cfg = self.robot.section("bus")
        rec.write_run_json(
            run_id=run_id, started_utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), command=opts.command,
            rate_hz=opts.rate_hz, period_us=self.period_s * 1e6, duration_s=opts.duration_s,
            trajectory=self.trajectory.source, method=opts.method, interface=opts.interface or "virtual (embedded rig)",
            channel=opts.channel, bitrate_bit_s=int(bus_cfg["bitrate_bit_s"]), budgets_us=self.cfg.budgets_us,
            iteration_caps=self.cfg.iteration_caps, robot=self.robot.raw, versions=self.versions,
            machine=machine_description(), realtime=None, summary=None, plant=opts.plant,
            plant_robot=opts.plant_robot, scenario=opts.scenario)
        rec.start()
        self.stop.install()
        network = None
        reason = "error"
        try:
            import canopen

            from protocol.pdo_layout import drive_layout

            # Each drive's PDO layout, EDS, load cell and bus line (protocol/pdo_layout.py).
            self.layouts = [drive_layout(self.robot, i) for i in range(self.robot.n_cables)]
            io = CanIO(self.bus, self.robot.node_ids, int(bus_cfg["master_node_id"]), recorder=rec,
                       layouts=self.layouts, res_N=self.cycle.res_N)
            self.io = io
            network = []
            for k, b in enumerate(io.buses):   # one canopen Network (and Notifier) per bus line
                net = canopen.Network(b)
                # The notifier thread's recv time-out bounds how long disconnect() waits for it (1 s default).
                net.NOTIFIER_CYCLE = 0.1
                net.listeners.append(io.listeners[k])
                network.append(net)
                net.connect()
            reason = self._run(network, io, rec)
        except InputError:
            reason = "refused"
            raise
        except ConfigurationError as exc:
            # the configuration phase refused to move the robot: on record with its reason (the
            # summary's faults, an event), then on to the front end (cli.py: exit 3)
            reason = "refused"
            self.refusal = exc
            rec.event(0.0, -1, "fault", None, {"reason": str(exc), "kind": "configuration"})
            rec.event(0.0, -1, "stop", None, {"reason": "refused"})
            raise
        except KeyboardInterrupt:
            reason = "interrupted"
            raise
        finally:
            self.stop.restore()
            self.cycle.close()
            if self.grant is not None:
                realtime.release_realtime(self.grant)
                self._helpers_other()
            io_ = getattr(self, "io", None)
            if io_ is not None and network:
                io_.drain_echoes()   # (the last cycle's frames into can.log before the notifiers stop)
            for net in network or ():
                try:
                    net.disconnect()
                except Exception:  # noqa: BLE001 - the run folder matters more than a clean disconnect
                    pass
            post = getattr(self, "post_fault", None)
            ev = post.finish() if post is not None else None
            if ev is not None:
                lp = getattr(self, "loop", None)
                rec.event(getattr(lp, "t_s", 0.0), getattr(lp, "cycles", -1), ev[0], None, ev[1])
            rec.close()
            self.wall["run_end"] = self._lap()
            self.summary = self._summary(rec, reason)
            rec.closed = False  # run.json can still be rewritten after close
            rec.write_run_json(summary=self.summary, realtime=self.grant.to_dict() if self.grant else None)
        return self.summary

    def _lap(self) -> float:
        return time.monotonic() - self._t0

    def _helpers_realtime(self, network: Any) -> None:
        """SCHED_FIFO for the threads the loop depends on, one priority below the loop.

        The loop waits every cycle for the TPDOs that the bus notifier thread decodes (and, on the
        embedded rig, that the emulator thread answers to its SYNC). A real-time loop whose feedback
        comes through an ordinary thread inherits that thread's latency: on a loaded machine a
        SCHED_OTHER notifier waits hundreds of ms for a CPU while the loop keeps sending SYNCs
        (priority inversion). Granted only when the loop itself got SCHED_FIFO; noted in run.json.
        """
        g = self.grant
        if g is None or not g.sched_fifo:
            return
        lowest = os.sched_get_priority_min(os.SCHED_FIFO)
        nets = network if isinstance(network, (list, tuple)) else [network]
        waits_on = [t for net in nets for t in (getattr(getattr(net, "notifier", None), "_readers", []) or [])]
        waits_on += list(self.helper_threads)
        # The recorder's drainer gets the lowest real-time priority: it must never preempt the loop,
        # but a Python thread that an ordinary process preempts while it holds the GIL stalls every
        # other thread of this process until it runs again (the GIL passes no priority on).
        drainer = getattr(self.recorder, "_thread", None)
        for threads, prio in ((waits_on, max(lowest, g.priority - 1)), ([drainer], lowest)):
            names = []
            for t in threads:
                tid = getattr(t, "native_id", None)
                if not isinstance(t, threading.Thread) or tid is None or not t.is_alive():
                    continue
                try:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
                except OSError as exc:
                    g.notes.append(f"SCHED_FIFO for thread {t.name!r}: {exc.strerror or exc}")
                    continue
                self._rt_helpers.append(tid)
                names.append(t.name)
            if names:
                g.notes.append(f"SCHED_FIFO {prio} for {', '.join(names)}")

    def _helpers_other(self) -> None:
        for tid in self._rt_helpers:
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass  # the thread has ended
        self._rt_helpers.clear()

    def _sync_and_wait(self, io: CanIO, k: int, timeout: float) -> bool:
        io.begin_cycle(k)
        io.send_sync()
        return io.wait_tpdos(timeout)

    def _run(self, network: Any, io: CanIO, rec: Recorder) -> str:
        opts, cyc, robot = self.opts, self.cycle, self.robot
        period = self.period_s
        log = lambda kind, node, detail: rec.event(0.0, -1, kind, node, detail)  # noqa: E731
        cfg = drive_config_from_robot(robot, period)
        pre_k = [-1000]

        def pump() -> None:  # the lockstep rig advances on SYNC
            pre_k[0] += 1
            io.begin_cycle(pre_k[0])
            io.send_sync()

        configure_drives(network, io, cfg, log, pump=pump, layouts=self.layouts)
        self.wall["configured"] = self._lap()
        # Drives are OPERATIONAL (NMT) and disabled: read their feedback, set the reference, estimate.
        wait = opts.tpdo_wait_lockstep_s if not opts.paced else max(0.05, 2 * period)
        for _ in range(3):
            pump()
            if not io.wait_tpdos(wait):
                missing = [io.node_ids[i] for i in range(io.n) if io.tpdo_age(i) > 0]
                raise RuntimeError(f"no TPDO from drive(s) {missing} after NMT start")
        if self.hooks is not None:
            def rest_step() -> None:
                pump()
                io.wait_tpdos(wait)

            self.hooks.start_reference(self, io, network, rest_step)
        else:
            cyc.set_reference(io.position)
        for _ in range(5):
            pump()
            io.wait_tpdos(wait)
            cyc.read(io.position, io.tension)
            cyc.estimate()
        if cyc.mass_estimation:
            # At rest the load cells weigh the end-effector: let the mass estimate settle before the
            # start pose is taken (at most 3 s; done when it moved < 0.1 kg over the last 0.25 s).
            # The reference assumed the model's mass at the start pose; a heavier platform rests there
            # on longer cables: the reference is set again with the mass weighed, and the weighing
            # repeated (a few rounds: each leaves a fraction of the last one's error).
            window = max(2, int(round(0.25 * opts.rate_hz)))
            counts_rest = list(io.position)
            for _round in range(4):
                hist = [cyc.estimator.mass_estimate] * window
                for k in range(int(round(3.0 * opts.rate_hz))):
                    pump()
                    io.wait_tpdos(wait)
                    cyc.read(io.position, io.tension)
                    cyc.estimate()
                    m_now = cyc.estimator.mass_estimate
                    if k >= window and abs(m_now - hist[k % window]) < 0.1:
                        break
                    hist[k % window] = m_now
                m_rest = cyc.estimator.mass_estimate
                rec.event(0.0, -1, "config", None, {"step": "mass estimated at rest", "mass_kg": round(m_rest, 3)})
                if abs(m_rest - getattr(cyc, "reference_mass", cyc.model.mass)) < 0.5:
                    break
                cyc.set_reference(counts_rest, mass_kg=m_rest)
                cyc.reference_mass = m_rest
                cyc.estimator.reset(cyc.start_pose)
        est = cyc.estimator.pose.copy()
        rec.event(0.0, -1, "config", None, {"step": "start pose estimated", "pose_m": est.tolist(),
                                           "configured_m": list(robot.start_pose)})
        traj = self.trajectory.with_start(est)
        # the move from the estimated start (the path itself was checked above): still before any RPDO
        self.check_trajectory(self.trajectory.start_move_only(est), record=False)
        self.wall["start_checked"] = self._lap()
        cyc.trajectory = traj
        cyc.estimator.reset(est)
        # Warm-up computes at the start pose (allocations, caches), then the real-time settings.
        for _ in range(20):
            cyc.compute(0.0, io.position, io.tension)
        cyc.estimator.reset(est)
        cyc.prev = None
        io.emcy.clear()
        # Rebase the pre-cyclic stamps so that the last pre-cyclic SYNC was cycle -1.
        io.rebase_cycles(-1 - pre_k[0])
        if opts.realtime:
            self.grant = realtime.apply_realtime(cpus=opts.cpus)
            self._helpers_realtime(network)
        else:
            self.grant = realtime.RealtimeGrant(notes=["real-time settings not requested"],
                                                switch_interval_s=sys.getswitchinterval())
        # Time-outs (supervision.py): TPDO_TIMEOUT_PERIODS unanswered SYNCs and, paced, at least
        # max(that many periods, TPDO_TIMEOUT_FLOOR_MS) of wall time; the heartbeat against
        # bus.drive_heartbeat_timeout_ms. Paced, both the wall clock and the executed cycles must
        # exceed a time-out; in lockstep the cycle count is the drives' only clock.
        tpdo_cycles, tpdo_s = tpdo_limits(period)
        lim = Limits(tpdo_timeout_cycles=tpdo_cycles, tpdo_timeout_s=tpdo_s, wall_clock=opts.paced,
                     heartbeat_timeout_ms=float(robot.section("bus")["drive_heartbeat_timeout_ms"]),
                     enable_timeout_cycles=cycles_of(2000, period), stop_timeout_cycles=cycles_of(2000, period))
        group = DriveGroup(robot.node_ids, lim, int(robot.section("drive")["quick_stop_option"]), period)
        self.group = group
        # Safety supervision (safety.py): thresholds from the description, the TPDO plausibility in
        # the listener, the capacity of the path for the mass the load cells show.
        slim = SafetyLimits.from_robot(robot, period)
        res_N = cyc.res_N
        io.set_plausibility(slim.max_step_counts, slim.max_rise_N / res_N,
                            10.0 * float(robot.section("load_cell")["noise_N"]) / res_N + 1.0)
        # (the service's online motion has no path to sample: it gives the pose its capacity is taken at)
        capacity = CapacityTable(cyc.model, opts.method, getattr(traj, "capacity_path", traj))
        safety = SafetyMonitor(robot.node_ids, slim, cyc.model, capacity)
        self.safety = safety
        # After a cable break, with [safety] cable_break_response = "recover": the recovery mode
        # (recovery.py), built here (per cable: the remaining workspace and its FPK). The service's
        # jobs keep the quick stop for now (their hooks own the phases).
        self.recovery = None
        if robot.section("safety")["cable_break_response"] == RECOVER and self.hooks is None:
            d = robot.section("drive")
            self.recovery = CableBreakRecovery(
                cyc.model, period, float(d["max_speed_m_s"]), float(d["max_accel_m_s2"]), slim.max_N,
                slim.overload_cycles, RecoveryParams(h_min_m=float(robot.section("safety")["recovery_height_m"])),
                damper=CableDamping.from_params(cyc.n, cyc.damping_params, period), dock=robot.start_pose)
        rec.event(0.0, -1, "config", None, {"step": "safety supervision", "estimator_bound": slim.estimator_bound,
                                           "path_capacity_kg": capacity.remaining(0.0)[0]})
        # Before motion: the mass the load cells show at rest against the path's capacity (refuse).
        if capacity.bounded:
            m_rest = safety.mass_now(cyc)
            cap, where = capacity.remaining(0.0)
            if math.isfinite(m_rest) and m_rest * (1.0 + slim.capacity_margin) > cap:
                reason = "refused to move: " + safety.capacity_reason(m_rest, cap, where)
                group.faults.append(Fault(-1, 0, reason, "capacity"))
                rec.event(0.0, -1, "fault", None, {"reason": reason, "kind": "capacity"})
                rec.event(0.0, -1, "stop", None, {"reason": "refused"})
                return "refused"
        return self._cyclic(io, rec, group, traj)

    def _cyclic(self, io: CanIO, rec: Recorder, group: DriveGroup, traj: Any) -> str:
        opts, cyc = self.opts, self.cycle
        period = self.period_s
        col, row = self.col, cyc.row
        loop = FixedRateLoop(opts.rate_hz, paced=opts.paced)
        self.loop = loop
        wait_s = period * opts.tpdo_wait_share if opts.paced else opts.tpdo_wait_lockstep_s
        wait_lost_s = min(wait_s, 2.0 * period)
        lost_any = False
        hb_cycles = cycles_of(float(self.robot.section("bus")["master_heartbeat_ms"]), period)
        hb_wall_s = float(self.robot.section("bus")["master_heartbeat_ms"]) / 1000.0
        last_hb = -1e9
        n = cyc.n
        hold = list(cyc.target_counts)
        rec_counts = [0] * n
        recovery = self.recovery
        robot_ids = list(self.robot.node_ids)
        truth = self.truth
        safety = self.safety
        col_tt = [col[f"tension_true_{i + 1}"] for i in range(n)]
        # every truth-derived cell: emptied in a cycle without truth (the row is reused)
        col_truth = np.array([col[c] for c in ("true_x", "true_y", "true_z", "true_vx", "true_vy", "true_vz",
                                               "mass_true_kg", "tracking_error_mm", "pose_error_mm")] + col_tt)
        # The run ends when the trajectory has ended and the plant has settled, or at --duration.
        stop_t = traj.duration_s + opts.settle_s
        if opts.duration_s is not None:
            stop_t = min(stop_t, opts.duration_s)
        self.trajectory_s, self.stop_after_s = traj.duration_s, stop_t
        run_started = False
        # After a fault stop the cycles go on while the plant's truth shows the platform moving.
        post = self.post_fault = (PostFaultRecording(n, limit_s=opts.post_fault_limit_s)
                                  if truth is not None else None)
        perf = time.perf_counter_ns
        mono = time.monotonic
        realtime.freeze_gc(self.grant)
        io.reset_line_stats()
        self.wall["first_cycle"] = self._lap()
        loop.start()
        rec.event(0.0, 0, "start", None, {"rate_hz": opts.rate_hz, "paced": opts.paced})
        k = 0
        hooks = self.hooks
        while True:
            loop.wait()
            # Ages and supervision count executed cycles (SYNCs sent): a skipped period sends no SYNC,
            # so no drive could have answered it. Motion time: the phase grid (wall time), or, for the
            # embedded lockstep rig whose plant advances one period per SYNC, the SYNC count.
            k = loop.cycles
            t_s = k * period if opts.sync_time else loop.t_s
            # Events carry the same clock as cycles.csv's t_s (the phase grid), whatever the motion time.
            t_rec = loop.t_s
            io.begin_cycle(k)
            io.send_sync()
            t0 = perf()
            # A drive or a load cell declared lost is not waited for (lockstep would spend 0.5 s per
            # cycle on it until the controlled stop ends): the others answer within a period or two.
            io.wait_tpdos(wait_lost_s if lost_any else wait_s)
            t_wait = (perf() - t0) / 1000.0
            # read (supervision first: a fault quick-stops every drive in this very cycle)
            group.step(k, io)
            phase = group.phase
            lost_any = any(group.lost) or any(group.lc_lost)
            if hooks is not None:
                hooks.before_compute(k, t_s, t_rec)  # (may quick-stop or re-enable the group)
                phase = group.phase
            if phase == RUNNING and not run_started:
                run_started = True
                cyc.start_motion(t_s, traj)
                rec.event(t_rec, k, "start", None, {"step": "motion", "pose_m": list(cyc.desired)})
            cyc.compute(t_s, io.position, io.tension, io.fresh >= io.n_slots)
            # Safety supervision on this cycle's readings and estimate: a detection quick-stops every
            # drive in this very cycle (the controlwords are recomputed before the RPDOs go out).
            det = safety.step(k, phase == RUNNING and (hooks is None or hooks.supervising), io, cyc,
                              t_s - cyc.t_run0 if run_started else 0.0)
            if (det is not None and det[0] == "cable-break" and phase == RUNNING and recovery is not None
                    and (hooks is None or not hooks.holding)):
                # only the broken cable's drive stops; the others catch the platform (recovery.py)
                group.recover(k, det[2], det[1])
                group.refresh_controlwords(k)
                phase = group.phase
                mpc = cyc.mpc
                rates = [s * mpc / period for s in safety.last_steps]
                recovery.begin(k, t_s, robot_ids.index(det[1]), cyc.estimator.pose, cyc.counts_to_lengths(hold),
                               rates, cyc.mass_used)
            elif det is not None and phase in (ENABLING, RUNNING):
                group.quick_stop_all(k, det[2], det[1], det[0])
                group.refresh_controlwords(k)
                phase = group.phase
            if phase == RECOVERY:
                why = recovery.step(k, t_s, cyc.lengths, cyc.tensions, io.fresh >= io.n_slots)
                if why is not None:
                    group.quick_stop_all(k, why[1], 0, why[0])   # the fallback: today's quick stop
                    group.refresh_controlwords(k)
                    phase = group.phase
                elif recovery.phase == RECOVERED:
                    group.end_recovery(k, f"{recovery.outcome}: the platform at rest at "
                                          + ", ".join(f"{v:.3f}" for v in recovery.pose) + " m")
                    group.refresh_controlwords(k)
                    phase = group.phase
            elif recovery is not None and recovery.active:
                # a second fault during the recovery quick-stopped every drive (supervision.py)
                recovery.cancel(group.faults[-1].reason if group.faults else "quick stop")
            if recovery is not None and recovery.events:
                for kind, detail in recovery.events:
                    rec.event(t_rec, k, "recovery", None, {"step": kind, **detail})
                recovery.events.clear()
            if phase == ENABLING:
                cyc.hold_actual(io.position)
                req = cyc.target_counts
            elif phase == RUNNING:
                # (the service's hold, or its cable jog's targets moved from the hold: held_targets)
                req = hooks.held_targets(hold) if hooks is not None and hooks.holding else cyc.target_counts
            elif phase == RECOVERY:
                # the remaining cables at the recovery's lengths, the broken one's drive held
                cyc.lengths_to_counts(recovery.lengths_cmd, rec_counts)
                rec_counts[group.recovering] = hold[group.recovering]
                req = rec_counts
            else:
                req = hold  # quick stop / shutdown: the drives ramp down themselves; hold the last target
            # The last line: no step beyond the drives' speed / acceleration, whatever was read.
            targets = safety.clamp(req, phase in (ENABLING, RUNNING, RECOVERY))
            if phase in (ENABLING, RUNNING, RECOVERY):
                hold[:] = targets
            safety.record_targets(k, targets)
            cyc.supervised()  # (the cycle's compute time now includes the safety stage)
            io.send_rpdos(group.controlword, targets)
            now = mono()
            if k % hb_cycles == 0 or now - last_hb >= hb_wall_s:
                io.send_heartbeat()
                last_hb = now
            # record
            row[col["cycle"]] = loop.cycles
            row[col["period_index"]] = loop.period_index
            row[col["t_s"]] = loop.t_s
            row[col["lateness_us"]] = loop.lateness_ns / 1000.0
            row[col["skipped"]] = loop.skipped
            row[col["t_wait_us"]] = t_wait
            cyc.fill_row()
            row[col["frames_tx"]] = io.frames_tx
            row[col["frames_rx"]] = io.frames_rx
            row[col["bus_bits"]] = io.bits
            row[col["tx_drops"]] = io.tx_drops
            row[col["tpdo_rejected"]] = sum(io.tpdo_rejected) + sum(io.tpdo_bad_length)
            row[col["phase"]] = PHASE_CODES[phase]
            for i in range(n):
                row[col[f"tpdo_age_{i + 1}"]] = io.tpdo_age(i)
                row[col[f"state_{i + 1}"]] = int(group.state[i])
            tr = truth(io.syncs_sent) if truth is not None else None
            row[col_truth] = math.nan
            if tr is not None:
                # PlantTruth-like (pose_m, velocity_m_s, tensions_tower_N, mass_kg), or a bare pose
                p = getattr(tr, "pose_m", tr)
                row[col["true_x"]], row[col["true_y"]], row[col["true_z"]] = p[0], p[1], p[2]
                if hasattr(tr, "pose_m"):
                    v, tt = tr.velocity_m_s, tr.tensions_tower_N
                    row[col["true_vx"]], row[col["true_vy"]], row[col["true_vz"]] = v[0], v[1], v[2]
                    for i in range(n):
                        row[col_tt[i]] = tt[i]
                    row[col["mass_true_kg"]] = tr.mass_kg
                    self.mass_true_final = float(tr.mass_kg)
                dn = cyc.desired_now
                row[col["tracking_error_mm"]] = 1000.0 * math.sqrt((p[0] - dn[0]) ** 2 + (p[1] - dn[1]) ** 2 + (p[2] - dn[2]) ** 2)
                e = cyc.estimator.pose
                row[col["pose_error_mm"]] = 1000.0 * math.sqrt((p[0] - e[0]) ** 2 + (p[1] - e[1]) ** 2 + (p[2] - e[2]) ** 2)
            rec.push(row)
            for (c, kind, node, detail) in group.events:
                rec.event(t_rec, c, kind, node, detail)
            if cyc.qp_fallback:
                rec.event(t_rec, k, "fallback", None, {"status": getattr(cyc.last_sol, "detail", "")})
            if post is not None:
                ev = post.step(t_s, t_rec, k, group.stop_reason == "fault" and group.phase in (RECOVERY, QUICK_STOP, DONE),
                               tr, self.stop.reason)
                if ev is not None:
                    rec.event(t_rec, k, ev[0], None, ev[1])
            if hooks is not None:
                hooks.after_cycle(k, t_rec)
            if group.done and (hooks is None or not hooks.keep_running()) and not (post is not None and post.active):
                return group.stop_reason or "finished"
            if self.stop.reason and group.phase in (ENABLING, RUNNING) and (hooks is None or hooks.ready_to_stop()):
                group.request_shutdown(k, self.stop.reason)
            elif run_started and t_s - cyc.t_run0 >= stop_t and group.phase == RUNNING:
                group.request_shutdown(k, "finished")
            elif not run_started and t_s >= stop_t + 5.0 and group.phase == ENABLING:
                group.quick_stop_all(k, "the drives never reached OPERATION ENABLED")
            skipped = loop.finish_cycle()
            if skipped:
                rec.event(t_rec, k, "overrun", None, {"skipped": skipped})

    def _rope_summary(self) -> dict[str, Any] | None:
        """The identified rope at the end of the run (null when the identification is off)."""
        rid = getattr(self.cycle, "rope_id", None)
        if rid is None:
            return None
        fin = lambda v: float(v) if math.isfinite(v) else None  # noqa: E731
        return {"ea_scale": rid.ea_scale, "rope_weight_scale": rid.omega,
                "target_ea_scale": fin(1.0 / rid.target[0]) if rid.target[0] > 0 else None,
                "target_rope_weight_scale": fin(rid.target[1]),
                "sigma": [fin(rid.sigma[0]), fin(rid.sigma[1])],
                "cycles_used": int(rid.used), "cycles_rejected": int(rid.rejected), "held": bool(rid.latched),
                "calibrated": bool(rid.calibrated)}

    def _summary(self, rec: Recorder, reason: str) -> dict[str, Any]:
        kept = rec.kept()
        t = kept.get("t_cycle_us", np.zeros(0))
        phase = kept.get("phase", np.zeros(0))
        running = phase == PHASE_CODES[RUNNING]
        # The cycle times are those of the cycles that control the drives; the ones with every drive
        # stopped (phase done: the last cycle, the post-fault recording, a faulted service) apart.
        stopped = phase == PHASE_CODES[DONE] if phase.size == t.size else np.zeros(t.size, dtype=bool)
        t_stop, t = t[stopped], t[~stopped]

        def pct(a, q):
            a = a[np.isfinite(a)]
            return float(np.percentile(a, q)) if a.size else math.nan

        def rms_max(a):
            a = a[np.isfinite(a)]
            if not a.size:
                return {"rms": math.nan, "max": math.nan}
            return {"rms": float(np.sqrt(np.mean(a * a))), "max": float(a.max())}

        tr = kept.get("tracking_error_mm", np.zeros(0))
        pe = kept.get("pose_error_mm", np.zeros(0))
        it = kept.get("ipk_iterations_max", np.zeros(0))
        group = getattr(self, "group", None)
        loop = getattr(self, "loop", None)
        faults = [f.to_dict() for f in group.faults] if group is not None else []
        if not faults and getattr(self, "refusal", None) is not None:
            faults = [Fault(-1, 0, str(self.refusal), "configuration").to_dict()]
        it_run = it[running] if it.size else it
        me = kept.get("mass_est_kg", np.zeros(0))
        me = me[running] if me.size else me
        me = me[np.isfinite(me)]
        mass_est = ({"final": float(me[-1]), "max": float(me.max())}
                    if (self.cycle.mass_estimation and me.size) else None)
        return {
            "run_dir": str(rec.run_dir),
            "cycles": int(rec.rows_on_disk),
            "overruns": int(loop.overruns) if loop is not None else 0,
            "skipped_periods": int(loop.skipped_total) if loop is not None else 0,
            "cycle_time_us": {"p50": pct(t, 50), "p99": pct(t, 99), "max": float(np.nanmax(t)) if t.size else math.nan},
            "cycle_time_stopped_us": {"cycles": int(t_stop.size), "p50": pct(t_stop, 50), "p99": pct(t_stop, 99),
                                      "max": float(np.nanmax(t_stop)) if t_stop.size else math.nan},
            "pose_error_mm": rms_max(pe[running] if pe.size else pe),
            "tracking_error_mm": rms_max(tr[running] if tr.size else tr),
            "ipk_iterations": {"mean": float(np.nanmean(it_run)) if it_run.size else math.nan,
                               "max": int(np.nanmax(it_run)) if it_run.size else 0},
            "qp_fallbacks": int(np.nansum(kept.get("qp_fallback", np.zeros(0)))),
            "faults": faults,
            "stop_reason": reason,
            "dropped_rows": rec.dropped_rows,
            "tx_drops": int(getattr(getattr(self, "io", None), "tx_drops", 0)),
            "safety": self.safety.summary(self.io) if getattr(self, "safety", None) is not None else None,
            "method": self.opts.method,
            "rate_hz": self.opts.rate_hz,
            "trajectory": self.trajectory.source,
            "trajectory_s": getattr(self, "trajectory_s", math.nan),
            "wall_s": {k: round(v, 3) for k, v in self.wall.items()},
            "stop_after_s": getattr(self, "stop_after_s", math.nan),
            "mass_estimate_kg": mass_est,
            "feedforward": bool(self.cycle.feedforward),
            "damping": bool(self.cycle.damper.enabled or self.cycle.cable_damper.enabled),
            "load_cell_rejects": int(getattr(self.cycle.estimator, "load_cell_rejects", 0)),
            # cycles whose pose with the tensions failed the estimator's validation gate, and the
            # releases of a lasting rejection (controller/loop/estimator.py)
            "innovation_rejects": int(getattr(self.cycle.estimator, "innovation_rejects", 0)),
            "innovation_releases": int(getattr(self.cycle.estimator, "innovation_releases", 0)),
            "rope_identification": self._rope_summary(),
            "weighing": self._weighing_summary(kept, running),
            "plant": self.opts.plant,
            "mass_true_kg": {"final": self.mass_true_final},
            "bus_lines": self._bus_lines(),
            # the path against the description's break-safe map (break_safe_region.py); null: no map
            "break_safety": getattr(self, "break_safety", None),
            # after a cable break with the recovery response: what it did (recovery.py); null otherwise
            "recovery": self.recovery.summary() if getattr(self, "recovery", None) is not None else None,
            # after a fault stop on the embedded rig: what the platform did until at rest (post_fault.py)
            "post_fault": self.post_fault.summary() if getattr(self, "post_fault", None) is not None else None,
        }

    def _weighing_summary(self, kept: dict[str, Any], running: Any) -> dict[str, Any]:
        """Where the wrench's mass came from (--weighing) and, with rope-modes, the weighed mass (final,
        max, kg) and the weighing's counters (controller/loop/rope_weighing.py)."""
        w = self.cycle.weigher
        out: dict[str, Any] = {"source": self.opts.weighing if self.cycle.mass_estimation else "model"}
        if w is None:
            return out
        mw = kept.get("mass_weighed_kg", np.zeros(0))
        mw = mw[running] if mw.size else mw
        mw = mw[np.isfinite(mw)]
        out.update({"mass_kg": {"final": float(mw[-1]), "max": float(mw.max())} if mw.size else None,
                    "rebuilds": w.rebuilds, "rebuild_failures": w.rebuild_failures, "rebuild_waits": w.rebuild_waits,
                    "fpk_failures": w.fpk_failures, "releases": w.releases, "last_rebuild_error": w.last_rebuild_error or None})
        return out

    def _bus_lines(self) -> list[dict[str, Any]] | None:
        """Each bus line's measured load over the cyclic phase (worst-case stuffing of the frames seen)."""
        io = getattr(self, "io", None)
        if io is None or not io.line_cycles:
            return None
        from protocol.pdo_layout import bus_lines

        lines = bus_lines(self.robot)
        loads = io.line_loads(self.opts.rate_hz, [l["bitrate_bit_s"] for l in lines])
        return [{"name": l["name"], "bitrate_bit_s": l["bitrate_bit_s"], "max_load": float(self.robot.section("bus")["max_load"]),
                 **{k: round(v, 4) if isinstance(v, float) else v for k, v in ld.items()},
                 "drives": [self.robot.node_ids[i] for i in range(io.n) if io.line_of[i] == k]}
                for k, (l, ld) in enumerate(zip(lines, loads))]
