"""The service composed: the online motion, the loop's hooks, the control thread, systemd's notify.

:class:`Service` builds everything but the bus side; ``cablebot serve`` (controller/commands/serve.py)
hands :meth:`Service.attach` to the embedded rig's or the bus's runner, which calls it with the
:class:`~controller.loop.runner.Controller` before the run. The loop runs in the calling (main)
thread, where SIGTERM / SIGINT land (the runner's StopRequest: the running job comes to rest,
then the drives are shut down, the records flushed); the control socket is served from its own
thread from the start, so ``status`` answers ``starting`` while the drives are configured.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path
from typing import Any

from controller.service.control import Control
from controller.service.jobs import ServiceLoop
from controller.service.motion import OnlineMotion
from controller.service.notify import Notifier
from controller.service.reference import RopeCalibration, load_rope, save_reference, save_rope
from controller.service.server import ControlServer

SOCKET_NAME = "control.sock"


def _first(env_value: str | None) -> str | None:
    """systemd's *_DIRECTORY variables may list several paths separated by ':': the first."""
    if not env_value:
        return None
    return env_value.split(":")[0] or None


def default_state_dir(environ: dict[str, str] | None = None) -> str:
    env = os.environ if environ is None else environ
    return _first(env.get("STATE_DIRECTORY")) or ".cablebot"


def default_socket(state_dir: str, environ: dict[str, str] | None = None) -> str:
    env = os.environ if environ is None else environ
    run = _first(env.get("RUNTIME_DIRECTORY"))
    return str(Path(run) / SOCKET_NAME) if run else str(Path(state_dir) / SOCKET_NAME)


class Service:
    """One ``cablebot serve`` (see the module docstring)."""

    def __init__(self, robot: Any, opts: Any, socket_path: str, state_dir: str, notifier: Notifier | None = None,
                 allow_start_pose: bool = True) -> None:
        from controller.loop.trajectory import Trajectory
        from controller.mechanics.model import RobotModel

        self.robot = robot
        self.opts = opts
        self.state_dir = state_dir
        Path(state_dir).mkdir(parents=True, exist_ok=True)
        j_max = (robot.raw.get("motion", {}) or {}).get("max_jerk_m_s3")
        model = RobotModel.from_description(robot)
        self.motion = OnlineMotion(robot.start_pose, opts.v_max, opts.a_max, None if j_max is None else float(j_max),
                                   workspace=model.workspace)
        # the capacity the runner's supervision holds the weighed mass to: the dock's
        self.motion.capacity_path = Trajectory("dock", [list(robot.start_pose)])
        self.loop = ServiceLoop(robot, self.motion, state_dir, opts.rate_hz, allow_start_pose=allow_start_pose)
        self.control = Control(self.loop, model, opts.method)
        self.notifier = notifier if notifier is not None else Notifier()
        self.server = ControlServer(socket_path, self.control, persist=self._persist, notifier=self.notifier)
        self.rope = load_rope(state_dir)
        self.persisted: list[str] = []   # what was written (kind), for the records and the tests

    def listen(self) -> None:
        self.server.listen()
        self.server.start()
        sys.stderr.write(f"cablebot serve: listening on {self.server.path}\n")
        sys.stderr.flush()

    def attach(self, ctl: Any) -> None:
        """The runner's controller, before its run: the hooks, the motion, the persisted rope."""
        self.loop.attach(ctl)
        if getattr(ctl.cycle, "rope_id", None) is not None and self.rope is not None:
            # applied once the identification has its reference (the first cycle of the motion phase)
            self.loop.rope_preset = (self.rope.ea_scale, self.rope.rope_weight_scale, list(self.rope.sigma))
            self.loop._preset_pending = True

    def _persist(self, kind: str, payload: Any) -> None:
        if kind == "persist":
            save_reference(self.state_dir, payload)
        elif kind == "rope":
            save_rope(self.state_dir, RopeCalibration(payload["ea_scale"], payload["rope_weight_scale"],
                                                      [float(v) for v in payload["sigma"]]))
        self.persisted.append(kind)

    def finish(self) -> None:
        """After the run: the reference of the controlled stop persisted, the socket closed."""
        self.notifier.stopping()
        self.server.stop()
        ctl = self.loop.ctl
        kinds = set(self.loop.fault_kinds)
        if ctl is not None and getattr(ctl, "io", None) is not None and "encoder" not in kinds:
            ref = self.loop.reference_record("controlled stop")
            if ref is not None and all(math.isfinite(v) for v in ref.pose_m):
                try:
                    self._persist("persist", ref)
                except OSError as exc:
                    sys.stderr.write(f"cablebot serve: could not persist the reference: {exc}\n")
