"""The control thread's side of the commands: validate against the state, check feasibility, queue.

:class:`Control` answers each parsed request (controller/service/codec.py) with one reply. It reads
the loop's snapshot (:attr:`ServiceLoop.snapshot`, a tuple replaced whole each cycle) and appends
accepted commands to the loop's bounded inbox; it never waits on the loop. The feasibility of a
motion (every 0.25 m of the path: the workspace box, the anchors' hull, the IPK's convergence, the
tension bounds at the mass the load cells weigh) is checked here, in this thread, with its own IPK,
before the command is queued: a refused motion never reaches the loop.

The loop re-checks what depends on the moment (the state may have changed in the cycles between):
what it cannot do then ends as a ``job`` event with outcome ``refused``.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from controller.service import codec, states as S
from controller.service.codec import BUSY, REFUSED, Request
from controller.service.jobs import INBOX_SIZE, SNAP_INDEX, ServiceLoop, state_object
from controller.service.motion import JOG_HOLD_S, check_path, plan_legs


class Control:
    """One per service; used by the socket thread only."""

    def __init__(self, svc: ServiceLoop, model: Any, method: str = "consistent", mass_step_kg: float = 10.0) -> None:
        self.svc = svc
        self.model = model
        self.method = method
        self._ids = itertools.count(1)
        self._checkers: dict[float, Any] = {}
        self.mass_step_kg = mass_step_kg
        self.last_end: list[float] | None = None   # where the last accepted job ends
        self.active_jog: int | None = None          # the jog job a new jog request renews
        self.active_jog_cable = False               # ... a cable jog (cable_m_s), not a Cartesian one
        # [safety] require_break_safe: a job's path must stay in the break-safe region (break_safe_region.py;
        # the map is read here, at start: a bad map is exit 2 before the service runs)
        from controller.loop.break_safe_region import from_description, refuse_stale

        robot = svc.robot
        self.break_safe = (from_description(robot) if robot.section("safety").get("require_break_safe")
                           else None)
        if self.break_safe is not None:
            refuse_stale(self.break_safe)   # (a map made for another robot: exit 2 too)

    def job_ended(self, jid: int) -> None:
        """A job's outcome went out (the socket thread, draining the loop's outbox)."""
        if jid == self.active_jog:
            self.active_jog = None

    # ---- helpers ------------------------------------------------------------------------------------------
    def _snap(self, name: str) -> Any:
        return self.svc.snapshot[SNAP_INDEX[name]]

    def _checker(self) -> Any:
        """The pose check at the heavier of the model's mass and the weighed one (rounded up to a step)."""
        from controller.loop.break_safe_region import combined_check
        from controller.loop.trajectory import ipk_pose_check
        from controller.mechanics.ipk import make_ipk

        m = self._snap("mass")
        m = max(float(self.model.mass), m if m == m else 0.0)
        key = math.ceil(m / self.mass_step_kg) * self.mass_step_kg
        chk = self._checkers.get(key)
        if chk is None:
            model = self.model.replace(mass=key) if key != self.model.mass else self.model
            chk = self._checkers[key] = combined_check(ipk_pose_check(make_ipk(model, self.method), model),
                                                       self.break_safe, self.break_safe is not None)
        return chk

    def _start_pose(self) -> list[float]:
        """Where a new job would start: the end of the last queued one, or the pose held now."""
        busy = self._snap("job_id") is not None or self._snap("queue") > 0 or len(self.svc.inbox) > 0
        if busy and self.last_end is not None:
            return list(self.last_end)
        target = self._snap("target")
        if target is not None:
            return list(target)
        return [self._snap("x"), self._snap("y"), self._snap("z")]

    def _queue(self, req: Request, job: bool) -> dict[str, Any]:
        if len(self.svc.inbox) >= INBOX_SIZE:
            return codec.error_reply(req.id, BUSY, f"{len(self.svc.inbox)} commands wait for the loop; try again")
        jid = next(self._ids) if job else None
        self.svc.inbox.append((req.cmd, req.args, jid))
        result: dict[str, Any] = {} if jid is None else {"job": jid, "queue": self._snap("queue")}
        return codec.ok_reply(req.id, result)

    @staticmethod
    def _refuse(req: Request, why: str) -> dict[str, Any]:
        return codec.error_reply(req.id, REFUSED, why)

    # ---- the commands -------------------------------------------------------------------------------------
    def handle(self, req: Request) -> dict[str, Any]:
        try:
            return self._handle(req)
        except Exception as exc:  # noqa: BLE001 - one bad command must not stop the control thread
            return codec.error_reply(req.id, codec.INTERNAL, f"{type(exc).__name__}: {exc}")

    def status(self) -> dict[str, Any]:
        return state_object(self.svc.snapshot, self.svc.ctimes)

    def _handle(self, req: Request) -> dict[str, Any]:
        cmd, a = req.cmd, req.args
        st = self._snap("state")
        if cmd == "status":
            return codec.ok_reply(req.id, self.status())
        if cmd == "estop":
            return self._queue(req, False)
        if cmd == "reset":
            if st != S.FAULTED:
                return self._refuse(req, f"reset: the service is {st}, not faulted")
            causes = self._snap("causes")
            if causes:
                return self._refuse(req, "reset: a cause remains: " + "; ".join(causes))
            return self._queue(req, False)
        if st in (S.STARTING, S.FAULTED):
            return self._refuse(req, f"{cmd}: the service is {st}" + ("" if st == S.STARTING else " (reset first)"))
        if cmd in ("goto", "path", "park"):
            if st == S.NEEDS_REFERENCE:
                return self._refuse(req, f"{cmd}: the reference is not known (needs-reference): "
                                         "set it with `reference X Y Z` at a surveyed pose")
            if st == S.STOPPING:
                return self._refuse(req, f"{cmd}: the service is stopping")
            if self._snap("job_kind") in ("jog", "calibrate"):
                return self._refuse(req, f"{cmd}: a {self._snap('job_kind')} runs")
            start = self._start_pose()
            if cmd == "goto":
                wps = [a["pose_m"]]
            elif cmd == "park":
                wps = [list(self.svc.robot.start_pose)]
            elif "name" in a:
                from controller.loop.trajectory import NAMED

                wps = [list(map(float, p)) for p in NAMED[a["name"]]]
            else:
                wps = a["waypoints_m"]
            m = self.svc.motion
            why = check_path(plan_legs(start, wps, m.v_max, m.a_max), self._checker())
            if why:
                return self._refuse(req, f"{cmd}: {why}")
            if cmd == "path":
                req = Request(req.id, cmd, {"waypoints_m": wps})
            reply = self._queue(req, True)
            if reply["ok"]:
                self.last_end = list(wps[-1])
            return reply
        if cmd == "jog" and "cable_m_s" in a:
            return self._cable_jog(req, st)
        if cmd == "jog":
            kind = self._snap("job_kind")
            if st == S.NEEDS_REFERENCE:
                return self._refuse(req, "jog: the reference is not known (needs-reference): a Cartesian jog needs "
                                         "the pose; jog the cables (cable_m_s) to the dock, then `reference X Y Z`")
            if self.active_jog is not None and self.active_jog_cable:
                return self._refuse(req, "jog: a cable jog runs; let it come to rest first")
            if st not in (S.IDLE, S.MOVING) or (kind is not None and kind != "jog") or self._snap("queue"):
                return self._refuse(req, f"jog: refused while a job runs (state {st}"
                                         + (f", job {kind}" if kind else "") + ")")
            v = np.asarray(a["velocity_m_s"], dtype=float)
            p = np.asarray(self._start_pose(), dtype=float)
            m = self.svc.motion
            # where the jog would be after its hold and a stop at the limits: feasible?
            speed = float(np.linalg.norm(v))
            if speed > 0:
                vv = v * min(1.0, m.v_max / speed)
                s = float(np.linalg.norm(vv))
                reach = s * JOG_HOLD_S + s * s / (2 * m.a_max) + s * m.a_max / m.j_max
                why = self._checker()(p + vv / s * reach)
                if why:
                    return self._refuse(req, f"jog: towards an infeasible pose: {why}")
            if self.active_jog is not None:
                # a renewal: the same job (the loop renews it, or starts it if it had not yet)
                if len(self.svc.inbox) >= INBOX_SIZE:
                    return codec.error_reply(req.id, BUSY, "the loop's queue is full; try again")
                self.svc.inbox.append((cmd, a, self.active_jog))
                return codec.ok_reply(req.id, {"job": self.active_jog, "queue": 0})
            reply = self._queue(req, True)
            if reply["ok"]:
                self.active_jog, self.active_jog_cable = reply["result"]["job"], False
            return reply
        if cmd == "pause":
            if st != S.MOVING or self._snap("job_kind") in ("jog", "calibrate"):
                return self._refuse(req, f"pause: nothing on a path to pause (state {st})")
            return self._queue(req, False)
        if cmd == "resume":
            if st != S.PAUSED:
                return self._refuse(req, f"resume: the service is {st}, not paused")
            return self._queue(req, False)
        if cmd == "stop":
            return self._queue(req, False)
        if cmd == "reference":
            if st not in (S.IDLE, S.NEEDS_REFERENCE) or self._snap("job_id") is not None:
                return self._refuse(req, f"reference: only at rest (state {st})")
            why = self._checker()(np.asarray(a["pose_m"], dtype=float))
            if why:
                return self._refuse(req, f"reference: the pose is infeasible: {why}")
            return self._queue(req, False)
        if cmd == "calibrate":
            if st != S.IDLE or self._snap("job_id") is not None:
                return self._refuse(req, f"calibrate: only at rest in idle (state {st})")
            if self.svc.ctl is None or self.svc.ctl.cycle.rope_id is None:
                return self._refuse(req, "calibrate: the rope identification is off (serve --rope-identification on)")
            return self._queue(req, True)
        return codec.error_reply(req.id, codec.UNKNOWN_COMMAND, f"unknown command {cmd!r}")  # (subscribe: the server's)

    def _cable_jog(self, req: Request, st: str) -> dict[str, Any]:
        """``jog`` with ``cable_m_s``: each cable's length rate (m/s, positive: paid out). Allowed at rest
        in ``needs-reference`` only (no pose needed: the operator's way to the dock before
        ``reference``); its bounds (drive limits, load cells) are the loop's (controller/service/cable_jog.py).
        Referenced, the Cartesian jog is the tool: a cable jog there changes the internal tension of
        the redundant cables, and the IPK's targets taking over at its end moved the platform ~50 mm on
        the rig (and tripped the encoder supervision)."""
        rates = req.args["cable_m_s"]
        n = len(self.svc.robot.node_ids)
        if len(rates) != n:
            return self._refuse(req, f"jog: cable_m_s has {len(rates)} rates, the robot has {n} cables")
        renewal = self.active_jog is not None
        if renewal and not self.active_jog_cable:
            return self._refuse(req, "jog: a Cartesian jog runs; let it come to rest first")
        kind = self._snap("job_kind")
        if not renewal:
            if st == S.IDLE and kind is None:
                return self._refuse(req, "jog: the reference is known (idle): jog the pose (velocity_m_s); "
                                         "a cable jog is for needs-reference")
            if st != S.NEEDS_REFERENCE or kind is not None or self._snap("queue"):
                return self._refuse(req, f"jog: a cable jog starts at rest in needs-reference (state {st}"
                                         + (f", job {kind}" if kind else "") + ")")
            reply = self._queue(req, True)
            if reply["ok"]:
                self.active_jog, self.active_jog_cable = reply["result"]["job"], True
            return reply
        if len(self.svc.inbox) >= INBOX_SIZE:
            return codec.error_reply(req.id, BUSY, "the loop's queue is full; try again")
        self.svc.inbox.append(("jog", req.args, self.active_jog))
        return codec.ok_reply(req.id, {"job": self.active_jog, "queue": 0})
