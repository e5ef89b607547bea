"""`cablebot serve`: the controller as a long-running service driven over its control socket (cli.md).

The composition only: the embedded rig (``run_embedded`` of controller/commands/run.py, as
``cablebot run`` builds it) or a CAN bus (``run_on_bus``), with :class:`controller.service.host.Service`
attached to the runner. Exit 0 after SIGTERM / SIGINT (a controlled stop); 2 bad input; 1 any other end.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from protocol.errors import InputError

from controller.cli import load_robot_from_args, print_json


def register(subparsers: Any, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("serve", parents=[common], help="run the controller as a service (control socket)",
                              description="The controller as a long-running service: configure, enable and hold, "
                                          "then the jobs given over the control socket, until SIGTERM.")
    p.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="cycle rate, Hz (default 100)")
    p.add_argument("--interface", default=None, metavar="IF", help="python-can interface; omit for the embedded rig")
    p.add_argument("--channel", default=None, metavar="CH", help="python-can channel (with --interface)")
    p.add_argument("--socket", default=None, metavar="PATH",
                   help="the control socket (default $RUNTIME_DIRECTORY/control.sock, else <state-dir>/control.sock)")
    p.add_argument("--state-dir", default=None, metavar="DIR",
                   help="the persisted reference and rope calibration (default $STATE_DIRECTORY, else .cablebot/)")
    p.add_argument("--log-dir", default="logs", metavar="DIR", help="parent of the session's run folder (default logs/)")
    p.add_argument("--method", default="consistent", choices=("consistent", "thesis", "straight"))
    p.add_argument("--cpu", type=int, action="append", default=None, metavar="N", help="pin the loop to CPU N")
    p.add_argument("--no-realtime", action="store_true", help="do not try SCHED_FIFO / mlockall")
    p.add_argument("--run-id", default=None, help="name of the session's run folder")
    p.add_argument("--skip-preflight", action="store_true", help="with --interface: start even if the preflight fails")
    p.add_argument("--rope-identification", default="on", choices=("on", "off"),
                   help="identify the ropes' EA and weight per metre online, starting from the state directory's "
                        "rope calibration (`cablebot ctl calibrate`) when there is one (default on; needs --method "
                        "consistent)")
    p.add_argument("--start-pose-reference", default="off", choices=("on", "off"),
                   help="on: without a usable persisted reference, assume the robot rests at the configured start "
                        "pose (effector.start_pose_m, as `cablebot run` does) when the load cells do not contradict "
                        "it; off (default): wait in needs-reference for `reference X Y Z`. The load cells alone "
                        "cannot tell a pose half a metre off (measured: 0.5 m passed), so only for a robot known "
                        "to be at the dock")
    p.add_argument("--foxglove", default=None, metavar="[HOST:]PORT",
                   help="also serve the state and the 3D scene to Foxglove (foxglove.websocket.v1) on ws://HOST:PORT "
                        "from a child process (python -m controller.viewer) that reads the control socket; the host "
                        "defaults to 127.0.0.1 (name one to leave loopback). Off by default")
    g = p.add_argument_group("the embedded rig's robot (without --interface)")
    g.add_argument("--plant", choices=("static", "dynamic"), default=None)
    g.add_argument("--plant-set", action="append", default=[], metavar="KEY=VALUE")
    g.add_argument("--scenario", default=None, metavar="FILE")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from controller.commands.run import (process_start_monotonic, rig_from_args, run_embedded, run_on_bus,
                                         summary_text)
    from controller.loop.runner import RunOptions, check_options
    from controller.service.host import Service, default_socket, default_state_dir

    robot = load_robot_from_args(args)
    plant_robot, scenario, plant = rig_from_args(args, robot)
    rid = args.rope_identification == "on" and args.method == "consistent" and math.isfinite(float(robot.axial_stiffness))
    opts = RunOptions(rate_hz=args.rate, duration_s=None, trajectory="thesis", method=args.method,
                      interface=args.interface, channel=args.channel, log_dir=args.log_dir, paced=True,
                      realtime=not args.no_realtime, cpus=args.cpu, run_id=args.run_id, feedforward=True,
                      mass_estimation=args.method == "consistent", damping=args.method == "consistent",
                      rope_identification=rid,
                      command="cablebot " + " ".join(sys.argv[1:]) if sys.argv[1:] else "cablebot serve")
    check_options(robot, opts)
    listen = None
    if args.foxglove is not None:
        from controller.viewer.__main__ import parse_listen

        listen = parse_listen(args.foxglove, flag="--foxglove")
    state_dir = args.state_dir or default_state_dir()
    sock = args.socket or default_socket(state_dir)
    try:
        svc = Service(robot, opts, sock, state_dir, allow_start_pose=args.start_pose_reference == "on")
        svc.listen()
    except OSError as exc:
        raise InputError(f"--socket {sock}: {exc.strerror or exc}") from None
    t0 = process_start_monotonic()
    ctl = None
    viewer = None

    def attach(c: Any) -> None:
        svc.attach(c)
        if viewer is not None:
            viewer.attach(c)

    try:
        if listen is not None:
            from controller.service.viewer_process import ViewerProcess

            robot_args = (["--robot", args.robot] if args.robot else []) + [a for kv in args.overrides
                                                                              for a in ("--set", kv)]
            viewer = ViewerProcess(str(svc.server.path), listen, robot_args, loop_cpus=args.cpu)
            viewer.start()
        if args.interface is None:
            summary, ctl = run_embedded(robot, opts, rig_hooks=lambda rig, adapter, c: attach(c), t0_monotonic=t0,
                                        plant_robot=plant_robot, plant=plant, scenario=scenario)
        else:
            if not args.skip_preflight:
                from controller.deploy.preflight import run_preflight

                pf = run_preflight(robot, args.interface, args.channel, args.rate, cpus=args.cpu)
                if not pf.ok:
                    sys.stderr.write(pf.table() + "\ncablebot serve: preflight failed, not moving the robot\n")
                    return 3
            summary, ctl = run_on_bus(robot, opts, t0_monotonic=t0, on_controller=attach)
    finally:
        if viewer is not None:
            viewer.stop()   # (before the socket closes: the gateway would only log the loss of it)
        svc.finish()
    summary["service"] = {"state": svc.loop.sm.state, "reference": svc.loop.ref_source,
                          "persisted": svc.persisted, "dropped_clients": svc.server.dropped,
                          "requests": svc.server.requests}
    if viewer is not None:
        summary["service"]["foxglove"] = {"listen": f"{listen[0]}:{listen[1]}", "returncode": viewer.returncode}
    if args.json:
        print_json(summary)
    else:
        sys.stdout.write(summary_text(summary))
    controlled = ctl is not None and ctl.stop.reason in ("interrupted", "terminated")
    return 0 if controlled else 1
