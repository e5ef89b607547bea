"""The service's loop side: commands from the queue, the jobs, the state machine, the state snapshot.

:class:`ServiceLoop` is the runner's ``hooks`` object (controller/loop/runner.py): the running cycle
stays as ``cablebot run`` has it (estimator, feed-forward, damping, safety supervision, budgets,
records); what changes is where its desired pose comes from (:class:`~controller.service.motion.OnlineMotion`,
the cycle's trajectory) and the state machine around it (:mod:`controller.service.states`).

Each cycle, in the loop thread:

- :meth:`before_compute`: at most :data:`COMMANDS_PER_CYCLE` commands taken from ``inbox`` (a
  bounded deque the control thread appends to: no lock is held across the compute), the motion
  advanced, the state machine stepped (a fault of the group -> ``faulted``; a job's arrival -> the
  next job or ``idle``);
- :meth:`after_cycle`: one state snapshot (a tuple, replaced whole: the control thread reads the
  reference it finds) and the cycle time into a one-second ring.

What the control thread must know of what happened (job outcomes, faults, a reference to persist)
goes into ``outbox``, a deque the control thread drains. Every transition is a ``service`` event
in events.jsonl.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque
from typing import Any

import numpy as np

from controller.service import states as S
from controller.service.cable_jog import CableJog
from controller.service.motion import HOLD, JOG, JOG_STOPPING, PAUSED as M_PAUSED, MotionError, OnlineMotion, \
    plan_legs
from controller.service.reference import Reference, load_reference, read_identities

#: Commands taken from the inbox per cycle (the rest wait for the next cycle).
COMMANDS_PER_CYCLE = 4
#: Commands the inbox holds; beyond, the control thread answers ``busy``.
INBOX_SIZE = 32
#: Rest cycles of the start's consistency test, s, and the share of them the load cells must pass.
CONSISTENCY_S = 0.5
CONSISTENCY_SHARE = 0.9

#: The snapshot tuple's fields, in order (state_object reads them by these names).
SNAP = ("cycle", "t_s", "state", "job_id", "job_kind", "progress", "queue", "x", "y", "z", "vx", "vy", "vz",
        "target", "tensions", "mass", "faults", "reference", "overruns", "truth", "causes", "referenced")
SNAP_INDEX = {k: i for i, k in enumerate(SNAP)}


class Job:
    """One job: ``id`` (the control thread's), ``kind`` (goto, path, jog, park, calibrate), ``args``."""

    __slots__ = ("id", "kind", "args", "phase", "t_phase")

    def __init__(self, jid: int, kind: str, args: dict[str, Any]) -> None:
        self.id = jid
        self.kind = kind
        self.args = args
        self.phase = "motion"   # park: motion -> weigh
        self.t_phase = 0.0


class ServiceLoop:
    """The runner's hooks (see the module docstring). Built before the run; ``ctl`` set by :meth:`attach`."""

    def __init__(self, robot: Any, motion: OnlineMotion, state_dir: str, rate_hz: float,
                 allow_start_pose: bool = True) -> None:
        self.robot = robot
        self.motion = motion
        self.state_dir = state_dir
        self.rate_hz = float(rate_hz)
        self.allow_start_pose = allow_start_pose
        self.ctl: Any = None
        self.inbox: deque = deque()           # (cmd, args, job id | None) from the control thread
        self.outbox: deque = deque(maxlen=4096)  # (kind, payload) to the control thread
        self.sm = S.StateMachine(self._record)
        self.job: Job | None = None
        self.queue: deque[Job] = deque()
        self.ref_source: str | None = None
        self.ref_pose: list[float] | None = None
        self.ref_why = ""                     # why the reference is not known (needs-reference)
        self.identities: list[Any] | None = None
        self.faults: list[dict[str, Any]] = []
        self.fault_kinds: list[str] = []
        self.fault_nodes: list[int] = []
        self.causes: tuple[str, ...] = ()
        self.ctimes = np.full(max(1, int(round(self.rate_hz))), np.nan)  # the last second's t_cycle_us
        self.snapshot: tuple = self._snap0()
        self.last_cycle_mono = 0.0            # the loop's health, for the watchdog
        self.want_tick = False                # the control thread waits for the end of a cycle
        self.rope_preset: tuple[float, float, list[float]] | None = None  # rope.json: (EA scale, weight scale, sigma)
        self.ref_rope: list[float] | None = None  # the rope the reference in use at the start was taken with
        self._preset_pending = False
        self._weigh: dict[str, Any] | None = None  # a reference being weighed at rest
        self.tick_fd: int | None = None       # the pipe it waits on (its write end; the server's)
        self.holding = False                  # the runner holds the targets (no reference)
        self.supervising = True               # the runner's motion checks on
        self._stop_seen = False
        self._truth: tuple | None = None
        self._resetting = False               # reset accepted: the drives are being enabled again
        self._pending_log: list[tuple[str, str, str, Any]] = []
        self.k = -1
        self._t_rec = 0.0
        # the joint-space jog (needs no reference): its targets replace the hold while it runs
        self.cable_jog = CableJog.from_robot(robot, motion.v_max, motion.a_max, motion.j_max)
        self._cable_saved: tuple[bool, bool] | None = None  # (holding, supervising) before it
        self._cable_stopped = False           # the operator's stop (or the controlled stop) ended it
        self._t_now = 0.0

    # ---- wiring -----------------------------------------------------------------------------------------
    def attach(self, ctl: Any) -> None:
        """Become ``ctl``'s hooks and hand it the online motion as its trajectory."""
        self.ctl = ctl
        ctl.hooks = self
        ctl.trajectory = self.motion

    def _record(self, prev: str, nxt: str, event: str, detail: Any) -> None:
        d = {"from": prev, "to": nxt, "event": event}
        if detail:
            d["detail"] = detail
        rec = getattr(self.ctl, "recorder", None) if self.ctl is not None else None
        if rec is not None:
            rec.event(self._t_rec, self.k, "service", None, d)
        self.outbox.append(("state", d))

    def _snap0(self) -> tuple:
        nan = math.nan
        return (-1, 0.0, S.STARTING, None, None, 0.0, 0, nan, nan, nan, 0.0, 0.0, 0.0, None, (), nan, (), None, 0,
                None, (), False)

    # ---- before the cyclic phase --------------------------------------------------------------------------
    def start_reference(self, ctl: Any, io: Any, network: Any, rest_step: Any) -> None:
        """The encoder reference at the start (the runner's ``_run``; nothing moves): the persisted one
        when the drives are the same and the load cells agree with the pose it gives, else the
        configured start pose when the load cells agree with it (and that is allowed), else none:
        the service waits in ``needs-reference``."""
        cyc = ctl.cycle
        rec = ctl.recorder
        why = ""
        self.preset_rope_models(cyc)
        try:
            self.identities = read_identities(network, ctl.robot.node_ids)
        except Exception as exc:  # noqa: BLE001 - any SDO failure: the drives are not known
            self.identities = None
            why = f"the drives' identities (0x1018) could not be read: {exc}"
        ref = None
        if not why:
            ref, why = load_reference(self.state_dir)
            if ref is not None:
                why = ref.mismatch(self.identities, cyc.mpc) or ""
                if why:
                    ref = None
        if ref is not None:
            # the persisted offsets are the rope's they were taken with: that rope for the check
            self.ref_rope = ref.rope
            self.preset_rope_models(cyc, ref.rope)
            for i in range(cyc.n):
                cyc.offset_m[i] = ref.offsets_m[i]
            ok, detail = self._consistent(cyc, io, rest_step, ref.pose_m, ref.mass_kg)
            rec.event(0.0, -1, "config", None, {"step": "persisted reference checked", "ok": ok, **detail})
            if ok:
                pose = [float(v) for v in cyc.estimator.pose]
                cyc.start_pose[:] = pose
                cyc.set_reference(io.position, pose=pose, mass_kg=ref.mass_kg)
                self.ref_source, self.ref_pose = "persisted", pose
                return
            why = "the load cells disagree with the pose the persisted reference gives " \
                  f"(consistent in {detail['consistent_share']:.0%} of the rest cycles)"
        self.ref_rope = None if self.rope_preset is None else list(self.rope_preset[:2])
        self.preset_rope_models(cyc)
        cyc.set_reference(io.position)  # the configured start pose (provisional, unless the load cells agree)
        if self.allow_start_pose:
            ok, detail = self._consistent(cyc, io, rest_step, list(cyc.start_pose), None)
            rec.event(0.0, -1, "config", None, {"step": "start-pose reference checked", "ok": ok, **detail})
            if ok:
                self.ref_source, self.ref_pose = "start-pose", [float(v) for v in cyc.start_pose]
                return
            why = (why + "; " if why else "") + "the load cells disagree with the configured start pose"
        self.ref_source, self.ref_pose, self.ref_why = None, None, why or "no reference"
        rec.event(0.0, -1, "config", None, {"step": "no reference", "why": self.ref_why})

    def _consistent(self, cyc: Any, io: Any, rest_step: Any, seed: list[float], mass: float | None):
        """At rest for CONSISTENCY_S: do the load cells agree with the pose the lengths give?
        (PayloadEstimator.load_cells_consistent each cycle; without the payload estimator, the FPK
        residual of the lengths with the tensions.) Returns (ok, details)."""
        est = cyc.estimator
        if mass is not None and hasattr(est, "set_mass"):
            est.reset(seed, mass_kg=mass)
        else:
            est.reset(seed)
        _clear_latch(est)
        n = max(5, int(round(CONSISTENCY_S * self.rate_hz)))
        good = 0
        stat = []
        for _ in range(n):
            rest_step()
            cyc.read(io.position, io.tension)
            cyc.estimate()
            good += bool(getattr(est, "load_cells_consistent", True)) and bool(getattr(est, "measured", True))
            stat.append(float(getattr(est, "load_cell_stat", math.nan)))
        latched = bool(getattr(est, "load_cells_latched", False))
        share = good / n
        pose = [float(v) for v in est.pose]
        ok = share >= CONSISTENCY_SHARE and not latched and all(math.isfinite(v) for v in pose)
        _clear_latch(est)
        return ok, {"consistent_share": share, "latched": latched, "pose_m": pose,
                    "load_cell_stat_last": stat[-1] if stat else None}

    # ---- each cycle ---------------------------------------------------------------------------------------
    def _t(self, t_s: float) -> float:
        cyc = self.ctl.cycle
        return t_s - cyc.t_run0 if cyc.moving else 0.0

    def before_compute(self, k: int, t_s: float, t_rec: float) -> None:
        from controller.loop.supervision import DONE, QUICK_STOP, RUNNING

        self.k, self._t_rec = k, t_rec
        ctl = self.ctl
        group = ctl.group
        sm = self.sm
        t = self._t(t_s)
        if sm.state == S.STARTING and group.phase == RUNNING:
            if self.ref_source is None:
                self.holding, self.supervising = True, False
                sm.fire(S.UNREFERENCED, {"why": self.ref_why})
            else:
                sm.fire(S.READY, {"reference": self.ref_source})
                self._persist("rest")
        if self._resetting:
            # (faulted until every drive is enabled again; a drive that faults on the way stays faulted)
            if group.phase == RUNNING:
                self._resetting = False
                sm.fire(S.RESET if self.ref_source is not None else S.RESET_UNREFERENCED, None)
            elif group.phase in (QUICK_STOP, DONE):
                self._resetting = False
                self._to_faulted(group)
        elif group.phase in (QUICK_STOP, DONE) and sm.state != S.FAULTED and not ctl.stop.reason:
            self._to_faulted(group)
        if sm.state == S.FAULTED:
            self.causes = self._causes(group)
        # the controlled stop: the running job comes to rest first (ready_to_stop holds the shutdown)
        if ctl.stop.reason and not self._stop_seen:
            self._stop_seen = True
            self._stop_jobs(t, "stopped", why=f"the service is stopping ({ctl.stop.reason})")
        n = 0
        inbox = self.inbox
        while inbox and n < COMMANDS_PER_CYCLE:
            cmd, args, jid = inbox.popleft()
            n += 1
            try:
                self._command(cmd, args, jid, t, k)
            except MotionError as exc:
                self._job_event(jid, "refused", reason=str(exc))
        if self._preset_pending and ctl.cycle.moving and ctl.cycle.rope_id is not None and ctl.cycle.rope_id.started:
            self._preset_pending = False
            self._apply_preset(keep_offsets=True)
        r = self.motion.update(t)
        if r is not None:
            self._motion_event(r, t)
        self._t_now = t
        if self.cable_jog.active and self.cable_jog.update(t, ctl.cycle.tensions) == "stopped":
            self._cable_jog_done(t)
        if self._weigh is not None:
            self._weigh_step()
        job = self.job
        if job is not None and job.kind == "calibrate" and job.phase == "calibrating" and not ctl.cycle.calibrating:
            self._end_calibration()

    def after_cycle(self, k: int, t_rec: float) -> None:
        ctl = self.ctl
        cyc = ctl.cycle
        row, col = cyc.row, ctl.col
        est = cyc.estimator
        p, v = est.pose, est.velocity
        job = self.job
        t = self.motion.t_last
        tx = row[col["true_x"]]
        truth = self._truth
        if tx == tx:  # (the embedded rig's plant: finite; a cycle whose truth came late keeps the last one)
            truth = self._truth = (
                float(tx), float(row[col["true_y"]]), float(row[col["true_z"]]), float(row[col["true_vx"]]),
                float(row[col["true_vy"]]), float(row[col["true_vz"]]), float(row[col["mass_true_kg"]]))
        st = self.sm.state
        dn = cyc.desired_now
        target = None if st in (S.FAULTED, S.NEEDS_REFERENCE, S.STARTING) else (dn[0], dn[1], dn[2])
        self.snapshot = (
            k, float(row[col["t_s"]]), st, job.id if job else None, job.kind if job else None,
            self.motion.progress(t) if job else 0.0, len(self.queue), float(p[0]), float(p[1]), float(p[2]),
            float(v[0]), float(v[1]), float(v[2]), target, tuple(cyc.tensions.tolist()), float(est.mass_estimate),
            self.faults, (self.ref_source, self.ref_pose), ctl.loop.overruns, truth, self.causes,
            self.ref_source is not None)
        self.ctimes[k % len(self.ctimes)] = row[col["t_cycle_us"]]
        self.last_cycle_mono = time.monotonic()
        if self.want_tick and self.tick_fd is not None:
            # The control thread asked to be woken once this cycle is done (its subscribers are due):
            # it then builds and sends their lines while the loop waits for its next period, instead
            # of holding the GIL in the middle of a compute. One non-blocking byte, no lock.
            self.want_tick = False
            try:
                os.write(self.tick_fd, b"t")
            except OSError:
                pass

    def keep_running(self) -> bool:
        """After a fault's stop the service stays up (faulted) until SIGTERM / SIGINT."""
        return not self.ctl.stop.reason

    def ready_to_stop(self) -> bool:
        """The controlled stop's shutdown waits for the motion to come to rest."""
        return self.motion.mode in (HOLD, M_PAUSED) and not self.cable_jog.active

    def held_targets(self, hold: list[int]) -> list[int]:
        """What the runner sends while the service holds (``holding``): the targets held, or, while a
        cable jog runs, those moved by each cable's length change since it began (counts)."""
        if self.cable_jog.active:
            return self.cable_jog.targets(self._t_now, hold)
        return hold

    # ---- commands ---------------------------------------------------------------------------------------
    def _command(self, cmd: str, args: dict[str, Any], jid: int | None, t: float, k: int) -> None:
        sm, m = self.sm, self.motion
        st = sm.state
        from controller.loop.supervision import RUNNING

        enabled = self.ctl.group.phase == RUNNING
        if cmd in ("goto", "path", "park", "calibrate", "jog") and self._weigh is not None:
            self._job_event(jid, "refused", reason="the reference is being weighed at rest; try again in a few s")
            return
        if cmd in ("goto", "path", "park", "calibrate"):
            job = Job(jid, cmd, args)
            if st == S.IDLE and self.job is None and not enabled:
                self._job_event(jid, "refused", reason="the drives are being enabled")
            elif st == S.IDLE and self.job is None:
                self._start_job(job, t)
            elif st in (S.MOVING, S.PAUSED) and self.job is not None:
                self.queue.append(job)
            else:
                self._job_event(jid, "refused", reason=f"the service is {st}")
        elif cmd == "jog" and "cable_m_s" in args:
            self._cable_command(args["cable_m_s"], jid, t, st, enabled)
        elif cmd == "jog":
            job = self.job
            if job is not None and job.kind == "jog" and job.id == jid and st == S.MOVING and m.mode in (JOG, JOG_STOPPING):
                m.jog(t, args["velocity_m_s"])   # renewed (the same job)
            elif st == S.IDLE and job is None and enabled:
                job = Job(jid, "jog", args)
                m.jog(t, args["velocity_m_s"])
                self.job = job
                sm.fire(S.START_JOB, {"job": jid, "kind": "jog"})
            else:
                self._job_event(jid, "refused", reason=f"a jog is refused while a job runs (state {st})")
        elif cmd == "pause":
            if st == S.MOVING and m.pause(t):
                sm.fire(S.PAUSE, {"job": self.job.id if self.job else None})
        elif cmd == "resume":
            if st == S.PAUSED and m.resume(t):
                sm.fire(S.RESUME, {"job": self.job.id if self.job else None})
        elif cmd == "stop":
            self._stop_jobs(t, "stopped", why="stopped by the operator")
        elif cmd == "estop":
            group = self.ctl.group
            group.quick_stop_all(k, "estop by the operator", 0, "estop")
            group.refresh_controlwords(k)
            self._to_faulted(group)
        elif cmd == "reset":
            self._reset(k)
        elif cmd == "reference":
            if st in (S.IDLE, S.NEEDS_REFERENCE) and self.job is None and self._weigh is None:
                self._begin_weighing(args["pose_m"], "set")

    # ---- the cable jog -------------------------------------------------------------------------------------
    def _cable_command(self, rates: list[float], jid: int | None, t: float, st: str, enabled: bool) -> None:
        cj, job = self.cable_jog, self.job
        tensions = self.ctl.cycle.tensions
        if job is not None and job.kind == "jog" and job.id == jid and cj.active and not self._cable_stopped:
            cj.command(t, rates, tensions)   # renewed (the same job)
        elif st == S.NEEDS_REFERENCE and job is None and enabled and self.motion.mode == HOLD:
            self.job = Job(jid, "jog", {"cable_m_s": list(rates)})
            self._cable_saved = (self.holding, self.supervising)
            self._cable_stopped = False
            cj.command(t, rates, tensions)
            # the runner sends the jog's targets (held_targets); its supervision stays off (no pose to
            # compare with)
            self.holding = True
            self.sm.fire(S.JOG_CABLE, {"job": jid, "cable_m_s": list(cj.rates)})
        else:
            self._job_event(jid, "refused", reason=f"a cable jog starts at rest in needs-reference (state {st}"
                                                   + (f", job {job.kind}" if job is not None else "") + ")")

    def _cable_restore(self) -> None:
        if self._cable_saved is not None:
            self.holding, self.supervising = self._cable_saved
            self._cable_saved = None

    def _cable_jog_done(self, t: float) -> None:
        """The cable jog came to rest: the targets stay where it left them, still held (the state
        needs-reference: `reference X Y Z` maps those counts to the lengths at the pose given)."""
        outcome = "stopped" if self._cable_stopped else "done"
        self._cable_stopped = False
        self._cable_restore()
        job = self.job
        if job is not None:
            self._job_event(job.id, outcome, kind=job.kind)
        self.job = None
        self.sm.fire(S.JOG_CABLE_DONE, {"outcome": outcome})

    def _start_job(self, job: Job, t: float, event: str = S.START_JOB) -> None:
        m = self.motion
        self.job = job
        if job.kind == "calibrate":
            self._start_calibration(job, t, event)
            return
        start = list(m.hold_pose)
        if job.kind == "goto":
            wps, speed = [job.args["pose_m"]], job.args.get("speed_m_s")
        elif job.kind == "park":
            wps, speed = [list(self.robot.start_pose)], None
        else:
            wps, speed = job.args["waypoints_m"], job.args.get("speed_m_s")
        traj = plan_legs(start, wps, m.v_max, m.a_max)
        self.sm.fire(event, {"job": job.id, "kind": job.kind})
        m.goto_path(t, traj.legs, speed)
        if m.mode == HOLD:  # already there
            self._motion_event("arrived", t)

    def _motion_event(self, r: str, t: float) -> None:
        sm, job = self.sm, self.job
        if r == "arrived":
            if job is not None and job.kind == "park":
                job.phase, job.t_phase = "weigh", t
                self._begin_weighing(list(self.robot.start_pose), "parked")
                return
            self._end_job("done", t)
        elif r == "stopped":
            if sm.state == S.STOPPING:
                self._end_job("stopped", t)
            elif job is not None and job.kind == "jog":
                self._end_job("done", t)

    def _end_job(self, outcome: str, t: float | None = None) -> None:
        sm, job = self.sm, self.job
        if job is not None:
            self._job_event(job.id, outcome, kind=job.kind, pose_m=list(self.motion.hold_pose))
        self.job = None
        if sm.state == S.STOPPING:
            sm.fire(S.AT_REST, {"outcome": outcome})
        elif self.queue and outcome == "done":
            nxt = self.queue.popleft()
            self._start_job(nxt, self.motion.t_last if t is None else t, S.NEXT_JOB)
            return
        elif sm.state in (S.MOVING, S.PAUSED):
            sm.fire(S.JOB_DONE, {"outcome": outcome})
        if sm.state == S.IDLE:
            self._persist("rest")

    def _stop_jobs(self, t: float, outcome: str, why: str) -> None:
        for q in self.queue:
            self._job_event(q.id, outcome, kind=q.kind, reason=why)
        self.queue.clear()
        if self.job is not None and self.cable_jog.active:
            self._cable_stopped = True
            self.cable_jog.stop(t)   # (the state stays needs-reference; the jog's rest ends the job)
            return
        if self.job is not None and self.sm.state in (S.MOVING, S.PAUSED):
            if self.job.kind == "calibrate":
                return  # (the calibration's raise and lower runs to its end: the ropes come back to rest)
            self.motion.stop(t)
            self.sm.fire(S.STOP, {"why": why})
            if self.motion.mode == HOLD:
                self._end_job(outcome, t)

    def _job_event(self, jid: int | None, outcome: str, **extra: Any) -> None:
        if jid is None:
            return
        self.outbox.append(("job", {"job": jid, "outcome": outcome, **extra}))
        rec = self.ctl.recorder if self.ctl is not None else None
        if rec is not None:
            rec.event(self._t_rec, self.k, "job", None, {"job": jid, "outcome": outcome, **extra})

    # ---- faults and reset -------------------------------------------------------------------------------
    def _to_faulted(self, group: Any) -> None:
        if self.sm.state == S.FAULTED and not group.faults:
            return
        self.faults = [f.to_dict() for f in group.faults]
        self.fault_kinds = [f.kind for f in group.faults]
        self.fault_nodes = [f.node for f in group.faults]
        for f in self.faults:
            self.outbox.append(("fault", f))
        if self.cable_jog.active:  # (the drives stop on their own; the targets stay where they were)
            self.cable_jog.cancel()
            self._cable_stopped = False
            self._cable_restore()
        if self.job is not None:
            self._job_event(self.job.id, "faulted", kind=self.job.kind, reason=self.faults[0]["reason"] if self.faults else "")
            self.job = None
        for q in self.queue:
            self._job_event(q.id, "faulted", kind=q.kind, reason="the service faulted")
        self.queue.clear()
        self.sm.fire(S.FAULT, {"faults": self.faults})
        self.causes = self._causes(group)

    def _causes(self, group: Any) -> tuple[str, ...]:
        """What still stands in the way of a reset (empty: ``reset`` may enable the drives again)."""
        from controller.loop.supervision import DONE

        from controller.loop.supervision import ENABLING

        out = []
        ctl = self.ctl
        io = ctl.io
        if self._resetting or group.phase == ENABLING:
            return ("the drives are being enabled again",)
        if group.phase != DONE:
            out.append("the drives are still stopping")
        lim = group.limits
        for kind, node in zip(self.fault_kinds, self.fault_nodes):
            if kind in ("heartbeat", "tpdo") and node:
                i = group.node_ids.index(node)
                if io.tpdo_age(i) > lim.tpdo_timeout_cycles:
                    out.append(f"drive {node}: no TPDO for {io.tpdo_age(i)} cycles")
                if io.hb_count[i] > 0 and io.hb_age_ms(i, ctl.period_s) > lim.heartbeat_timeout_ms:
                    out.append(f"drive {node}: no heartbeat for {io.hb_age_ms(i, ctl.period_s):.0f} ms")
            if kind in ("slack", "overload", "cable-break", "estimator", "encoder", "capacity"):
                est = ctl.cycle.estimator
                slim = ctl.safety.lim
                T = ctl.cycle.tensions
                bad = [i for i in range(len(T)) if not (slim.slack_N <= T[i] <= slim.max_N)]
                if bad:
                    out.append("load cell(s) " + ", ".join(str(group.node_ids[i]) for i in bad)
                               + " outside the tension bounds")
                elif not getattr(est, "load_cells_consistent", True):
                    out.append("the load cells disagree with the pose the lengths give")
        return tuple(dict.fromkeys(out))

    def _reset(self, k: int) -> None:
        group = self.ctl.group
        if self.sm.state != S.FAULTED:
            return
        causes = self._causes(group)
        if causes:
            self.outbox.append(("refused", {"cmd": "reset", "causes": list(causes)}))
            return
        cyc = self.ctl.cycle
        est = cyc.estimator
        pose = [float(v) for v in est.pose]
        _clear_latch(est)
        est.reset(pose)
        self.motion.hold(pose)
        cyc.cable_damper.reset()
        cyc.damper.reset()
        self.ctl.safety.rearm()
        group.rearm(k)
        self.faults, self.fault_kinds, self.fault_nodes = [], [], []
        self._resetting = True   # (the transition out of faulted once every drive is enabled)
        self.causes = self._causes(group)

    # ---- the reference ----------------------------------------------------------------------------------
    def _begin_weighing(self, pose: Any, source: str) -> None:
        """A reference at rest at ``pose``: set now with the mass the load cells hold there in static
        balance, then, as `cablebot run` does at its start, the payload estimator weighs the
        end-effector at rest with it and the reference is set again with the mass weighed, a few
        rounds (each leaves a fraction of the last one's error). The targets are held meanwhile."""
        self.holding, self.supervising = True, False
        self._set_reference(pose, source, persist=False)
        est = self.ctl.cycle.estimator
        self._weigh = {"pose": [float(v) for v in pose], "source": source, "round": 0, "hist": [],
                       "counts": [int(v) for v in self.ctl.io.position], "mass": float(est.mass_estimate)}

    def _weigh_step(self) -> None:
        w = self._weigh
        cyc = self.ctl.cycle
        est = cyc.estimator
        m = float(est.mass_estimate)
        hist = w["hist"]
        hist.append(m)
        window = max(2, int(round(0.25 * self.rate_hz)))
        settled = (len(hist) > window and abs(m - hist[-1 - window]) < 0.1) or len(hist) >= 3 * self.rate_hz
        if not settled:
            return
        if not getattr(cyc, "mass_estimation", False) or abs(m - w["mass"]) < 0.5 or w["round"] >= 3:
            self._weigh = None
            self._weighed(w)
            return
        cyc.set_reference(w["counts"], pose=w["pose"], mass_kg=m)
        est.reset(w["pose"])
        cyc.mass_used = m
        rid = cyc.rope_id
        if rid is not None and cyc.moving:
            H0 = cyc.prev.H_N if cyc.prev is not None else [0.5 * float(v) for v in cyc.tensions]
            rid.start(w["pose"], cyc.tensions, cyc.offset_m, H0)
            if self.rope_preset is not None:
                self._apply_preset()
        w["mass"], w["round"], w["hist"] = m, w["round"] + 1, []

    def _weighed(self, w: dict[str, Any]) -> None:
        sm = self.sm
        cyc = self.ctl.cycle
        self.motion.hold(w["pose"])
        self.ctl.safety.rearm()
        _clear_latch(cyc.estimator)
        self.holding, self.supervising = False, True
        self.ref_source, self.ref_pose = w["source"], w["pose"]
        rec = self.ctl.recorder
        if rec is not None:
            rec.event(self._t_rec, self.k, "config", None, {"step": "reference weighed", "pose_m": w["pose"],
                                                             "mass_kg": w["mass"], "rounds": w["round"] + 1})
        if sm.state == S.NEEDS_REFERENCE:
            sm.fire(S.REFERENCED, {"pose_m": w["pose"], "source": w["source"]})
        self._persist("rest")
        job = self.job
        if job is not None and job.kind == "park" and job.phase == "weigh":
            self._end_job("done")

    def _set_reference(self, pose: Any, source: str, persist: bool = True) -> None:
        """The robot is at rest at ``pose`` (m): the counts now map to the IPK's lengths there, with the
        mass the load cells weigh (one cold IPK solve: a period may be skipped; nothing moves)."""
        ctl = self.ctl
        cyc, io = ctl.cycle, ctl.io
        est = cyc.estimator
        from controller.loop.safety import static_mass_kg

        pose = [float(v) for v in pose]
        self._rope_to_model()
        # The mass the load cells hold at this pose in static balance (the estimator's, weighed
        # through the old reference, is not to be trusted: in needs-reference it was a wrong pose's).
        cyc.set_reference(io.position, pose=pose)
        mass = None
        if getattr(cyc, "mass_estimation", False):
            m = static_mass_kg(cyc.prev, cyc.tensions, cyc.model)
            if math.isfinite(m) and 0.5 * cyc.model.mass < m < 5.0 * cyc.model.mass:
                mass = m
                cyc.set_reference(io.position, pose=pose, mass_kg=m)
        cyc.start_pose[:] = pose
        _clear_latch(est)
        if mass is not None:
            est.reset(pose, mass_kg=mass)
            cyc.mass_used = mass
        else:
            est.reset(pose)
        self.motion.hold(pose)
        cyc.cable_damper.reset()
        cyc.damper.reset()
        ctl.safety.rearm()
        rid = cyc.rope_id
        if rid is not None and cyc.moving:
            # the identification's reference is this one (the model's rope at this pose), then the
            # kept calibration applied on it
            H0 = cyc.prev.H_N if cyc.prev is not None else [0.5 * float(v) for v in cyc.tensions]
            rid.start(pose, cyc.tensions, cyc.offset_m, H0)
            if self.rope_preset is not None:
                self._apply_preset()
        if persist:
            self.ref_source, self.ref_pose = source, pose
            self._persist("rest")

    def reference_record(self, reason: str) -> Reference | None:
        """The reference as it stands (None without one, or without the drives' identities): the
        offsets in use, with the rope applied now (rope.json's at the next start: :meth:`_apply_preset`)."""
        if self.ref_source is None or self.identities is None or self.ctl is None:
            return None
        cyc, io = self.ctl.cycle, self.ctl.io
        rid = cyc.rope_id
        rope = [float(rid.ea_scale), float(rid.omega)] if rid is not None and rid.started else None
        return Reference(rope=rope, offsets_m=[float(v) for v in cyc.offset_m], counts=[int(v) for v in io.position],
                         pose_m=[float(v) for v in cyc.estimator.pose], metres_per_count=float(cyc.mpc),
                         mass_kg=float(cyc.estimator.mass_estimate), drives=list(self.identities),
                         source=self.ref_source, reason=reason)

    def _persist(self, reason: str) -> None:
        ref = self.reference_record(reason)
        if ref is not None:
            self.outbox.append(("persist", ref))

    # ---- calibration --------------------------------------------------------------------------------------
    def _start_calibration(self, job: Job, t: float, event: str = S.START_JOB) -> None:
        """The rope identification's pretension calibration at rest (cycle.py ``_pretension``)."""
        cyc = self.ctl.cycle
        rid = cyc.rope_id
        if rid is None or rid.p.pretension_N <= 0.0:
            self.job = None
            self._job_event(job.id, "refused", reason="calibrate needs the rope identification "
                                                      "(serve --rope-identification on) and a pretension_N > 0")
            if self.sm.state == S.MOVING:  # (it was queued behind a job that just ended)
                self.sm.fire(S.JOB_DONE, {"outcome": "refused"})
            return
        self.sm.fire(event, {"job": job.id, "kind": "calibrate"})
        self._rope_to_model()
        H0 = cyc.prev.H_N if cyc.prev is not None else [0.5 * float(v) for v in cyc.tensions]
        rid.start(cyc.start_pose, cyc.tensions, cyc.offset_m, H0)
        cyc.cal_s = float(rid.p.pretension_s)
        cyc._cal_t0 = self.ctl.loop.t_s if not self.ctl.opts.sync_time else self.ctl.loop.cycles * self.ctl.period_s
        cyc.calibrating = True
        job.phase = "calibrating"

    def _rope_to_model(self) -> None:
        """The model's rope back in the IPK and the FPKs and its reference offsets (before a new
        reference or a calibration, which are taken with the model's rope)."""
        cyc = self.ctl.cycle
        rid = cyc.rope_id
        if rid is None or not rid.started:
            return
        for i in range(cyc.n):
            cyc.offset_m[i] = rid.offset_ref[i]
        rid.reset()
        cyc.ipk.set_rope(rid.w_m, rid.ie_m)
        cyc.fpk.set_rope(rid.w_m, rid.ie_m)
        cyc.est_fpk.set_rope(rid.w_m, rid.ie_m)

    def preset_rope_models(self, cyc: Any, rope: list[float] | None | str = "preset") -> None:
        """A rope in the IPK and the FPKs before the reference is checked: ``rope`` (EA scale, weight
        scale) the persisted reference's (None: the model's), by default rope.json's."""
        rid = cyc.rope_id
        if rid is None:
            return
        if rope == "preset":
            rope = None if self.rope_preset is None else list(self.rope_preset[:2])
        ea, w = (1.0, 1.0) if rope is None else rope
        for solver in (cyc.ipk, cyc.fpk, cyc.est_fpk):
            solver.set_rope(rid.w_m * w, rid.ie_m / ea)

    def _apply_preset(self, keep_offsets: bool = False) -> None:
        """The kept calibration (rope.json) fixed in the identification and applied (cycle.py).

        ``keep_offsets``: the offsets in use are already this rope's (the start: the persisted ones,
        or the start pose's taken with it): the identification's model-rope reference is set back
        from them, so that applying the rope leaves them as they are. Otherwise (a reference just
        taken with the model's rope) the rope's shift is added to them, as in a run."""
        cyc = self.ctl.cycle
        rid = cyc.rope_id
        ea, w, sig = self.rope_preset
        if keep_offsets:
            # the offsets in use are the reference's rope's (ref_rope): back to the model's rope's
            # with that rope's shift, then rope.json's applied on them
            rea, rw = (1.0, 1.0) if self.ref_rope is None else self.ref_rope
            rid.preset(rea, rw)
            for i in range(cyc.n):
                rid.offset_ref[i] = cyc.offset_m[i] - rid.reference_shift(i)
        rid.preset(ea, w, sig)
        cyc._apply_rope()
        rec = self.ctl.recorder
        if rec is not None:
            rec.event(self._t_rec, self.k, "config", None, {"step": "rope calibration applied", "ea_scale": ea,
                                                             "rope_weight_scale": w})

    def _end_calibration(self) -> None:
        rid = self.ctl.cycle.rope_id
        sig = [float(v) for v in rid.sigma]
        self.outbox.append(("rope", {"ea_scale": float(rid.ea_scale), "rope_weight_scale": float(rid.omega),
                                     "sigma": sig}))
        self.rope_preset = (float(rid.ea_scale), float(rid.omega), sig)
        self._end_job("done")


def _clear_latch(est: Any) -> None:
    """The payload estimator's load-cell latch released (a new reference: the old disagreement was
    the old reference's, not the cells')."""
    if hasattr(est, "load_cells_latched"):
        est.load_cells_latched = False
        for name in ("_bad_run", "_bad_left"):
            if hasattr(est, name):
                setattr(est, name, 0)


def state_object(snap: tuple, ctimes: np.ndarray | None = None) -> dict[str, Any]:
    """The contract's state object (cli.md) from a snapshot tuple (the control thread's side)."""
    g = dict(zip(SNAP, snap))
    ct = {"p50": None, "p99": None, "max": None}
    if ctimes is not None:
        a = np.array(ctimes, copy=True)
        a = a[np.isfinite(a)]
        if a.size:
            ct = {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}
    src, rpose = g["reference"] or (None, None)
    out = {
        "state": g["state"],
        "job": None if g["job_id"] is None else {"id": g["job_id"], "kind": g["job_kind"], "progress": g["progress"]},
        "queue": g["queue"],
        "pose_m": [g["x"], g["y"], g["z"]],
        "velocity_m_s": [g["vx"], g["vy"], g["vz"]],
        "target_m": None if g["target"] is None else list(g["target"]),
        "tensions_N": list(g["tensions"]),
        "mass_kg": g["mass"],
        "faults": list(g["faults"]),
        "reference": None if src is None else {"source": src, "pose_m": rpose},
        "cycle": g["cycle"],
        "cycle_time_us": ct,
        "overruns": g["overruns"],
        "causes": list(g["causes"]),
        "t_s": g["t_s"],
    }
    tr = g["truth"]
    if tr is not None:
        out["truth"] = {"pose_m": list(tr[:3]), "velocity_m_s": list(tr[3:6]), "mass_kg": tr[6]}
    return out
