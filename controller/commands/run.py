"""`cablebot run`: the main job, the fixed-rate controller (cli.md).

Without ``--interface`` it runs the **embedded rig**: the emulated drives and the plant of
:mod:`winch_emulator` on python-can's in-process ``virtual`` bus, in lockstep (the drives and the
plant advance one period per SYNC), with the controller on a second bus object of the same channel.
This module is the only place that imports both ``controller`` and ``winch_emulator``: the controller
itself (:mod:`controller.runner`) sees a bus and, here, a ``truth`` callable (the plant's pose at the
last SYNC) for the tracking and estimation errors.

With ``--interface socketcan --channel vcan0`` (or any python-can interface) it drives whatever
answers on that bus, e.g. ``python -m winch_emulator --interface socketcan --channel vcan0
--period-ms P`` in another process; the plant is then unknown and the error keys are null.

``--lockstep`` (additive to cli.md): do not pace in real time, run the cycles as fast as the rig
answers (tests, iteration studies at 1 kHz on a slow machine).
"""

from __future__ import annotations

import argparse
import os
import uuid
from importlib import metadata
from typing import Any

from protocol.errors import InputError

from ..cli import load_robot_from_args, print_json


def register(subparsers: Any, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("run", parents=[common], help="run the fixed-rate controller (the main job)",
                              description="The main job: the fixed-rate controller, on the embedded rig or a CAN bus.")
    p.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="cycle rate, Hz (default 100, up to 1000)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop the motion after S s at the latest (default: when the trajectory ends, plus 0.5 s to settle)")
    p.add_argument("--trajectory", default="thesis", metavar="NAME|FILE",
                   help="thesis, sweep, or a waypoint file (.csv x,y,z per line, or .toml)")
    p.add_argument("--method", default="consistent", choices=("consistent", "thesis", "straight"),
                   help="IPK/FPK model (default consistent: elastic catenary in equilibrium)")
    p.add_argument("--interface", default=None, metavar="IF", help="python-can interface; omit for the embedded rig")
    p.add_argument("--channel", default=None, metavar="CH", help="python-can channel (with --interface)")
    p.add_argument("--log-dir", default="logs", metavar="DIR", help="parent of the run folder (default logs/)")
    p.add_argument("--lockstep", action="store_true", help="do not pace in real time (as fast as the rig answers)")
    p.add_argument("--cpu", type=int, action="append", default=None, metavar="N", help="pin the loop to CPU N")
    p.add_argument("--no-realtime", action="store_true", help="do not try SCHED_FIFO / mlockall")
    p.add_argument("--run-id", default=None, help="name of the run folder (default: UTC time and pid)")
    p.add_argument("--skip-preflight", action="store_true",
                   help="with --interface: move the robot even if the preflight (cablebot check) fails")
    p.set_defaults(func=main)


def _versions() -> dict[str, str]:
    out = {}
    for name in ("cablebot", "python-can", "canopen", "numpy", "scipy", "piqp", "filterpy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "?"
    return out


def run_embedded(robot: Any, opts: Any, rig_hooks: Any = None) -> tuple[dict[str, Any], Any]:
    """The controller against the emulated drives + plant on an in-process virtual bus (lockstep).

    ``rig_hooks(rig, adapter, controller)`` (tests) is called once everything is wired, before the run.
    Returns (summary, controller).
    """
    import can

    from winch_emulator.node import CanAdapter
    from winch_emulator.rig import LOCKSTEP, Rig

    from ..runner import Controller

    class TruthRig(Rig):
        """The rig, with the plant's pose captured at each SYNC (the instant the TPDOs sample)."""

        truth_pose = None
        syncs = 0

        def sync(self) -> None:
            st = self.plant_state
            self.truth_pose = None if st is None else [float(v) for v in st.pose_m]
            self.syncs += 1
            super().sync()

    def truth(syncs_sent: int):
        # Only the truth of this very SYNC counts (a late rig would give the previous one).
        return rig.truth_pose if rig.syncs == syncs_sent else None

    period_s = 1.0 / opts.rate_hz
    opts.sync_time = True  # the lockstep plant's time is the SYNC count
    channel = f"cablebot-{uuid.uuid4().hex[:8]}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    ctl_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=True)
    rig = TruthRig(robot, period_s=period_s, mode=LOCKSTEP)
    adapter = CanAdapter(emu_bus, rig)
    ctl = None
    try:
        adapter.start()
        ctl = Controller(robot, opts, ctl_bus, truth=truth, versions=_versions())
        if rig_hooks is not None:
            rig_hooks(rig, adapter, ctl)
        summary = ctl.run()
    finally:
        adapter.stop()
        ctl_bus.shutdown()
        emu_bus.shutdown()
    return summary, ctl


def run_on_bus(robot: Any, opts: Any) -> tuple[dict[str, Any], Any]:
    import can

    from ..runner import Controller

    kwargs: dict[str, Any] = {"receive_own_messages": True}
    if opts.interface not in ("virtual", "socketcan", "vcan"):
        kwargs["bitrate"] = int(robot.section("bus")["bitrate_bit_s"])
    try:
        bus = can.Bus(interface=opts.interface, channel=opts.channel, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise InputError(f"--interface {opts.interface} --channel {opts.channel}: cannot open the bus: {exc}") from None
    try:
        ctl = Controller(robot, opts, bus, truth=None, versions=_versions())
        summary = ctl.run()
    finally:
        bus.shutdown()
    return summary, ctl


def write_report(run_dir: str) -> str | None:
    """The report engineer's report of the run folder, when controller.report offers one."""
    try:
        from .. import report
    except ImportError:
        return None
    fn = getattr(report, "write_report", None)
    if fn is None:
        return None
    try:
        out = fn(run_dir)
    except Exception as exc:  # noqa: BLE001 - the run itself succeeded; say why the report did not
        return f"report failed: {type(exc).__name__}: {exc}"
    if out is None:
        return None
    for attr in ("html", "markdown"):
        if getattr(out, attr, None) is not None:
            return str(getattr(out, attr))
    return str(out)


def main(args: argparse.Namespace) -> int:
    import sys

    from ..runner import RunOptions

    robot = load_robot_from_args(args)
    if (args.interface is None) != (args.channel is None):
        raise InputError("--interface and --channel go together")
    opts = RunOptions(rate_hz=args.rate, duration_s=args.duration, trajectory=args.trajectory, method=args.method,
                      interface=args.interface, channel=args.channel, log_dir=args.log_dir,
                      paced=not args.lockstep, realtime=not args.no_realtime, cpus=args.cpu, run_id=args.run_id,
                      command="cablebot " + " ".join(sys.argv[1:]) if sys.argv[1:] else "cablebot run")
    if args.interface is None:
        summary, ctl = run_embedded(robot, opts)
    else:
        # Preflight (controller/preflight.py): refuse to move the robot when it fails (exit 3, as check).
        if not args.skip_preflight:
            from ..preflight import run_preflight

            preflight = run_preflight(robot, args.interface, args.channel, args.rate, cpus=args.cpu)
            if not preflight.ok:
                sys.stderr.write(preflight.table() + "\ncablebot run: preflight failed, not moving the robot "
                                 "(--skip-preflight overrides)\n")
                return 3
        summary, ctl = run_on_bus(robot, opts)
    report = write_report(summary["run_dir"])
    if report:
        summary["report"] = report
    if args.json:
        print_json(summary)
    else:
        tr, pe, ct = summary["tracking_error_mm"], summary["pose_error_mm"], summary["cycle_time_us"]
        sys.stdout.write(
            f"run {summary['run_dir']}: {summary['cycles']} cycles, {summary['overruns']} overruns, "
            f"stop: {summary['stop_reason']}\n"
            f"  cycle compute p50 {ct['p50']:.0f} us, p99 {ct['p99']:.0f} us, max {ct['max']:.0f} us\n"
            f"  tracking error rms {tr['rms']} mm, max {tr['max']} mm; pose error rms {pe['rms']} mm\n"
            f"  IPK iterations mean {summary['ipk_iterations']['mean']}, max {summary['ipk_iterations']['max']}; "
            f"QP fallbacks {summary['qp_fallbacks']}; faults {len(summary['faults'])}\n")
    if summary["stop_reason"] in ("interrupted", "terminated"):
        return 130
    return 0 if summary["stop_reason"] == "finished" else 1
