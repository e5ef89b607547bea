"""`cablebot run`: the main job, the fixed-rate controller (cli.md).

Without ``--interface`` it runs the **embedded rig**: the emulated drives and the plant of
:mod:`winch_emulator` on python-can's in-process ``virtual`` bus, in lockstep (the drives and the
plant advance one period per SYNC), with the controller on a second bus object of the same channel.
This module is the only place that imports both ``controller`` and ``winch_emulator``: the controller
itself (:mod:`controller.loop.runner`) sees a bus and, here, a ``truth`` callable (the plant's
:class:`~winch_emulator.plant_truth.PlantTruth` at the last SYNC: pose, velocity, tower tensions, mass)
for the tracking and estimation errors and cycles.csv's truth columns.

The rig is built from the *plant's* description: the model's (``--robot``, ``--set``) with the
``--plant-set`` overrides, so the real robot can differ from the controller's model; ``--plant``
chooses the static twin or the dynamic (MoorDyn) plant, ``--scenario`` plays a timeline of events.

With ``--interface socketcan --channel vcan0`` (or any python-can interface) it drives whatever
answers on that bus, e.g. ``python -m winch_emulator --interface socketcan --channel vcan0
--period-ms P`` in another process; the plant is then unknown and the error keys are null.

``--lockstep`` (additive to cli.md): do not pace in real time, run the cycles as fast as the rig
answers (tests, iteration studies at 1 kHz on a slow machine).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
import uuid
from importlib import metadata
from typing import Any

from protocol.errors import InputError

from controller.cli import load_robot_from_args, print_json
from controller.commands.progress import RunFollower, wanted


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
    p.add_argument("--no-report", action="store_true",
                   help="write the run folder only; `cablebot report RUN_DIR` writes the report later")
    p.add_argument("--feedforward", default="on", choices=("on", "off"),
                   help="the planned acceleration's inertial force m a in the allocation's wrench (default on)")
    p.add_argument("--mass-estimation", default="on", choices=("on", "off"),
                   help="estimate the payload online from the load cells; the allocation and the IPK use it (default on)")
    p.add_argument("--damping", default="on", choices=("on", "off"),
                   help="active damping of the platform's modes through the cables (with --mass-estimation on; "
                        "gains: the description's [damping]; default on)")
    p.add_argument("--weighing", default="estimator", choices=("estimator", "rope-modes"),
                   help="where the allocation's and the IPK's mass comes from (with --mass-estimation on): the payload "
                        "estimator's (default), or weighed from the load cells' biases with the ropes' modes as states "
                        "of a filter of their own (rope-modes; not with --rope-identification on)")
    p.add_argument("--rope-identification", default="off", choices=("on", "off"),
                   help="identify the ropes' EA and weight per metre online from the encoders and load cells; the "
                        "IPK, the FPK and the encoder reference use them (needs --mass-estimation on; default off)")
    p.add_argument("--rope-calibration", default="off", choices=("on", "off"),
                   help="before the path, at rest at the start pose, raise and lower the ropes' internal force "
                        "(the description's [rope_identification] pretension_N over pretension_s) and identify the "
                        "rope there, taking the platform to carry the description's mass (empty; a payload already "
                        "on: set [rope_identification] calibration_mass_kg, 0 = not known) (needs "
                        "--rope-identification on; default off)")
    g = p.add_argument_group("the embedded rig's robot (without --interface; on a bus give them to python -m winch_emulator)")
    g.add_argument("--plant", choices=("static", "dynamic"), default=None,
                   help="static: in equilibrium at every SYNC; dynamic (default): MoorDyn cables and the effector's mass")
    g.add_argument("--plant-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one key of the plant's description only (the real robot differs from the model; repeatable)")
    g.add_argument("--scenario", default=None, metavar="FILE",
                   help="timeline of events (TOML [[event]]: payload, force, fault hooks), timed from OPERATION ENABLED")
    p.set_defaults(func=main)


#: GIL switch interval while the embedded rig runs (the emulator shares the controller's process).
EMBEDDED_SWITCH_INTERVAL_S = 0.0005


def _versions() -> dict[str, str]:
    out = {}
    for name in ("cablebot", "python-can", "canopen", "numpy", "scipy", "piqp", "filterpy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "?"
    return out


def process_start_monotonic() -> float:
    """time.monotonic() at this process's start (Linux /proc; else now), for the start-up figures."""
    now = time.monotonic()
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        age = uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return now
    return now - max(0.0, age)


def run_embedded(robot: Any, opts: Any, rig_hooks: Any = None,
                 t0_monotonic: float | None = None, plant_robot: Any = None, plant: str = "static",
                 scenario: Any = None) -> tuple[dict[str, Any], Any]:
    """The controller against the emulated drives + plant on an in-process virtual bus (lockstep).

    ``robot`` is the controller's model; the rig (drives' scaling, sensors, plant) is built from
    ``plant_robot`` (default: the same description), with the plant ``plant`` ("static" or
    "dynamic"; the default stays the static twin for the tests that measure against it).
    ``scenario``: a validated :class:`winch_emulator.scenario.Scenario`, played on the rig.
    ``rig_hooks(rig, adapter, controller)`` (tests) is called once everything is wired, before the run.
    Returns (summary, controller).
    """
    import can

    from winch_emulator.node import CanAdapter
    from winch_emulator.rig import LOCKSTEP, Rig
    from winch_emulator.scenario import ScenarioPlayer

    from controller.loop.runner import Controller

    class TruthRig(Rig):
        """The rig, with the plant's truth captured at each SYNC (the instant the TPDOs sample)."""

        truth_now = None
        syncs = 0

        def sync(self, indices=None) -> None:
            if indices is not None and 0 not in indices:  # another bus line's SYNC of this cycle
                super().sync(indices)
                return
            truth_of = getattr(self.plant, "truth", None)
            if truth_of is not None:
                self.truth_now = truth_of()
            else:  # a plant without truth(): its last state's pose only
                st = self.plant_state
                self.truth_now = None if st is None else [float(v) for v in st.pose_m]
            self.syncs += 1
            if indices is None:
                super().sync()
            else:
                super().sync(indices)

    def truth(syncs_sent: int):
        # Only the truth of this very SYNC counts (a late rig would give the previous one).
        return rig.truth_now if rig.syncs == syncs_sent else None

    period_s = 1.0 / opts.rate_hz
    opts.sync_time = True  # the lockstep plant's time is the SYNC count
    # The emulator's notifier thread, the controller's notifier and the loop share one GIL. At the
    # default switch interval (5 ms) a thread that wants it can wait that long for one that computes:
    # the emulator's answer to a SYNC, or the loop's wake-up, would be late by up to 5 ms.
    switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(min(switch_interval, EMBEDDED_SWITCH_INTERVAL_S))
    # One virtual channel per bus line of the description ([[bus.line]]; one without): the emulator's
    # and the controller's end of each.
    from protocol.pdo_layout import bus_lines

    tag = uuid.uuid4().hex[:8]
    channels = [f"cablebot-{tag}-{k}" for k in range(len(bus_lines(robot)))]
    emu_buses = [can.Bus(interface="virtual", channel=ch) for ch in channels]
    ctl_buses = [can.Bus(interface="virtual", channel=ch, receive_own_messages=True) for ch in channels]
    emu_bus = emu_buses if len(emu_buses) > 1 else emu_buses[0]
    ctl_bus = ctl_buses if len(ctl_buses) > 1 else ctl_buses[0]
    t0 = time.monotonic() if t0_monotonic is None else t0_monotonic
    plant_robot = robot if plant_robot is None else plant_robot
    opts.plant = plant
    opts.plant_robot = plant_robot.raw
    opts.scenario = None if scenario is None else {
        "source": scenario.source, "events": [e.to_dict() for e in scenario.events]}
    try:
        rig = TruthRig(plant_robot, plant=plant, period_s=period_s, mode=LOCKSTEP)
    except ValueError as exc:  # e.g. the dynamic plant missing from this build
        raise InputError(f"--plant {plant}: {exc}") from None
    if hasattr(rig.plant, "velocity_dt_s"):  # the static plant's velocity: its poses' finite difference
        rig.plant.velocity_dt_s = period_s
    if scenario is not None:
        rig.scenario = ScenarioPlayer(scenario)
    rig_built = time.monotonic() - t0
    # The plant's period computed at the next SYNC, while the loop waits for the TPDOs, not while it
    # computes (the two share this process's GIL; winch_emulator.node.CanAdapter, defer_advance).
    try:
        adapter = CanAdapter(emu_bus, rig, defer_advance=True)
    except ValueError as exc:  # a drive model the emulator does not have (winch.N.eds)
        for b in ctl_buses + emu_buses:
            b.shutdown()
        raise InputError(f"the embedded rig: {exc}") from None
    ctl = None
    try:
        adapter.start()
        ctl = Controller(robot, opts, ctl_bus, truth=truth, versions=_versions(), t0_monotonic=t0)
        ctl.wall["rig_built"] = rig_built
        # The emulator's notifier thread answers every SYNC: the loop waits on it (real-time with it).
        ctl.helper_threads = [t for nt in getattr(adapter, "_notifiers", []) for t in getattr(nt, "_readers", [])
                              if isinstance(t, threading.Thread)]
        if rig_hooks is not None:
            rig_hooks(rig, adapter, ctl)
        summary = ctl.run()
    finally:
        adapter.stop()
        for b in ctl_buses + emu_buses:
            b.shutdown()
        sys.setswitchinterval(switch_interval)
    player = rig.scenario
    if player is not None and ctl is not None and ctl.recorder is not None:
        # When each event took effect (scenario time, s), and the rig time of the enable it counts from.
        opts.scenario["enabled_at_rig_s"] = player.t_enabled_s
        opts.scenario["fired"] = [{"index": f.event.index, "kind": f.event.kind, "t_s": f.t_s,
                                   "aborts": {str(k): v for k, v in f.aborts.items()}} for f in player.fired]
        ctl.recorder.write_run_json(scenario=opts.scenario)
    return summary, ctl


def run_on_bus(robot: Any, opts: Any, t0_monotonic: float | None = None,
               on_controller: Any = None) -> tuple[dict[str, Any], Any]:
    import can

    from controller.loop.runner import Controller

    from protocol.pdo_layout import line_endpoints

    # one bus per line of the description ([[bus.line]]); --interface/--channel for a line without its own
    buses = []
    for itf, ch, rate in line_endpoints(robot, opts.interface, opts.channel):
        kwargs: dict[str, Any] = {"receive_own_messages": True}
        if itf not in ("virtual", "socketcan", "vcan"):
            kwargs["bitrate"] = rate
        try:
            buses.append(can.Bus(interface=itf, channel=ch, **kwargs))
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            for b in buses:
                b.shutdown()
            raise InputError(f"--interface {itf} --channel {ch}: cannot open the bus: {exc}") from None
    bus = buses if len(buses) > 1 else buses[0]
    try:
        ctl = Controller(robot, opts, bus, truth=None, versions=_versions(), t0_monotonic=t0_monotonic)
        if on_controller is not None:
            on_controller(ctl)
        summary = ctl.run()
    finally:
        for b in buses:
            b.shutdown()
    return summary, ctl


def write_report(run_dir: str) -> str:
    """Write the run folder's report; returns the HTML path, or why it could not be written."""
    from controller.report import write_report as write

    try:
        return str(write(run_dir).html)
    except Exception as exc:  # noqa: BLE001 - the run itself succeeded; say why the report did not
        return f"report failed: {type(exc).__name__}: {exc}"


def summary_text(summary: dict[str, Any]) -> str:
    """The terminal summary of a run, its figures rounded for people (controller/report/numbers.py;
    --json and run.json keep full precision)."""
    from controller.report.numbers import human

    tr, pe, ct, it = summary["tracking_error_mm"], summary["pose_error_mm"], summary["cycle_time_us"], \
        summary["ipk_iterations"]
    return (f"run {summary['run_dir']}: {summary['cycles']} cycles, {summary['overruns']} overruns, "
            f"stop: {summary['stop_reason']}\n"
            f"  cycle compute p50 {human(ct['p50'])} us, p99 {human(ct['p99'])} us, max {human(ct['max'])} us\n"
            f"  tracking error rms {human(tr['rms'])} mm, max {human(tr['max'])} mm; "
            f"pose error rms {human(pe['rms'])} mm, max {human(pe['max'])} mm\n"
            f"  IPK iterations mean {human(it['mean'])}, max {human(it['max'])}; "
            f"QP fallbacks {summary['qp_fallbacks']}; faults {len(summary['faults'])}\n"
            + (f"  after the fault: {post_fault_message(summary['post_fault'])}\n" if summary.get("post_fault") else "")
            + (f"  break safety: {break_safety_message(summary['break_safety'])}\n"
               if summary.get("break_safety") else "")
            + (f"  report {summary['report']}\n" if summary.get("report") else ""))


def break_safety_message(bs: dict[str, Any]) -> str:
    """One line on the path against the break-safe map (controller/loop/break_safe_region.py)."""
    share = bs.get("unsafe_share")
    stale = f" (the map is stale: {bs['stale']})" if bs.get("stale") else ""
    if not bs.get("unsafe_samples"):
        return f"every one of the path's {bs.get('samples')} samples is break-safe ({bs.get('map')}){stale}"
    return (f"{100.0 * share:.0f} % of the path's {bs.get('samples')} samples are outside the break-safe region; "
            f"the first: {bs.get('first_unsafe')}{stale}")


def post_fault_message(fig: dict[str, Any]) -> str:
    from controller.loop.post_fault import outcome_message

    return outcome_message(fig)


def rig_from_args(args: argparse.Namespace, robot: Any) -> tuple[Any, Any, str | None]:
    """The embedded rig's (plant robot, scenario, plant kind) from ``--plant``, ``--plant-set`` and
    ``--scenario`` (``run`` and ``serve``); (None, None, None) on a bus, where those flags are refused
    (the emulator in its own process takes them). InputError names a bad flag."""
    if (args.interface is None) != (args.channel is None):
        raise InputError("--interface and --channel go together")
    if args.interface is not None and (args.plant is not None or args.plant_set or args.scenario is not None):
        raise InputError("--plant, --plant-set and --scenario shape the embedded rig's robot; on a bus give them "
                         "to the emulator (python -m winch_emulator ...)")
    plant_robot = scenario = None
    plant = args.plant
    if args.interface is None:
        from winch_emulator.rig import default_plant_kind
        from winch_emulator.scenario import load_scenario

        try:
            plant_robot = robot.with_overrides(args.plant_set, flag="--plant-set")
        except InputError as exc:
            raise InputError(f"the plant's description: {exc}") from None
        scenario = load_scenario(args.scenario, plant_robot) if args.scenario is not None else None
        plant = plant or default_plant_kind(plant_robot)
    return plant_robot, scenario, plant


def main(args: argparse.Namespace) -> int:
    from controller.loop.runner import RunOptions, check_options

    robot = load_robot_from_args(args)
    plant_robot, scenario, plant = rig_from_args(args, robot)
    opts = RunOptions(rate_hz=args.rate, duration_s=args.duration, trajectory=args.trajectory, method=args.method,
                      interface=args.interface, channel=args.channel, log_dir=args.log_dir,
                      paced=not args.lockstep, realtime=not args.no_realtime, cpus=args.cpu, run_id=args.run_id,
                      feedforward=args.feedforward == "on", mass_estimation=args.mass_estimation == "on",
                      damping=args.damping == "on",
                      rope_identification=args.rope_identification == "on",
                      rope_calibration=args.rope_calibration == "on", weighing=args.weighing,
                      command="cablebot " + " ".join(sys.argv[1:]) if sys.argv[1:] else "cablebot run")
    check_options(robot, opts)
    t0 = process_start_monotonic()  # start-up figures count from the process's start (imports included)
    # Progress on a terminal's stderr, from a thread of its own (controller/commands/progress.py).
    follower = RunFollower(wanted(args), args.rate)
    if args.interface is None:
        try:
            summary, ctl = run_embedded(robot, opts, rig_hooks=follower.rig_hook, t0_monotonic=t0,
                                        plant_robot=plant_robot, plant=plant, scenario=scenario)
        finally:
            follower.stop()  # (the line is off the terminal before any message or the summary)
    else:
        # Preflight (controller/deploy/preflight.py): refuse to move the robot when it fails (exit 3, as check).
        if not args.skip_preflight:
            from controller.deploy.preflight import run_preflight

            preflight = run_preflight(robot, args.interface, args.channel, args.rate, cpus=args.cpu)
            if not preflight.ok:
                sys.stderr.write(preflight.table() + "\ncablebot run: preflight failed, not moving the robot "
                                 "(--skip-preflight overrides)\n")
                return 3
        try:
            summary, ctl = run_on_bus(robot, opts, t0_monotonic=t0, on_controller=follower.start)
        finally:
            follower.stop()
    if not args.no_report:
        summary["report"] = write_report(summary["run_dir"])
    summary.setdefault("wall_s", {})["report_written"] = round(time.monotonic() - t0, 3)
    if args.json:
        print_json(summary)
    else:
        sys.stdout.write(summary_text(summary))
    if summary["stop_reason"] in ("interrupted", "terminated"):
        return 130
    return exit_code(summary)


def exit_code(summary: dict[str, Any]) -> int:
    """0 finished; 3 a safety check stopped the robot or refused to move it (cli.md: the first fault's
    kind is one of the safety supervision's, or the run was refused); 1 any other end (a drive fault)."""
    from controller.loop.supervision import SAFETY_KINDS

    faults = summary.get("faults") or []
    if summary["stop_reason"] == "refused" or (faults and faults[0].get("kind") in SAFETY_KINDS):
        if summary["stop_reason"] == "refused":
            sys.stderr.write(f"cablebot run: {faults[0]['reason'] if faults else 'refused'}\n")
        return 3
    return 0 if summary["stop_reason"] == "finished" else 1
