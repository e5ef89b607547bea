"""`python -m winch_emulator --interface IF --channel CH [...]`: run every drive of the robot on a CAN bus.

The drives, sensors and plant are built from the *plant's* description: the robot (``--robot``,
``--set``) with the ``--plant-set`` overrides. ``--plant static|dynamic`` chooses the plant,
``--scenario FILE`` a timeline of events (winch_emulator/scenario.py).

Runs until SIGINT or SIGTERM (or ``--duration`` seconds), then stops the notifier and shuts the bus
down. Bad input (robot file, --set, fault flags, an interface python-can cannot open) gives a one-line
error on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from protocol.errors import InputError
from protocol.robot import load_robot

from .faults import parse_fault_flags
from .rig import FREE_RUNNING, LOCKSTEP, PLANT_KINDS, Rig, default_plant_kind
from .scenario import ScenarioPlayer, load_scenario


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m winch_emulator", description=__doc__.splitlines()[0])
    p.add_argument("--interface", required=True, help="python-can interface (socketcan, virtual, pcan, ...)")
    p.add_argument("--channel", required=True, help="python-can channel (vcan0, can0, a virtual channel name)")
    p.add_argument("--bitrate", type=int, default=None, help="bit/s for interfaces that need it (default bus.bitrate_bit_s)")
    p.add_argument("--robot", default=None, help="robot description TOML (default: the packaged thesis robot)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one robot key")
    p.add_argument("--plant-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one key of the plant's description only (the real robot differs from the model)")
    p.add_argument("--plant", choices=PLANT_KINDS, default=None,
                   help="static: in equilibrium at every SYNC; dynamic (default): MoorDyn cables and the effector's mass")
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="timeline of events (TOML [[event]] tables: payload, force, fault hooks), timed from OPERATION ENABLED")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="mode", action="store_const", const=LOCKSTEP,
                      help="time advances only on SYNC (deterministic; default)")
    mode.add_argument("--free-running", dest="mode", action="store_const", const=FREE_RUNNING,
                      help="own clock at the period; SYNC-timeout check (1.5 x 0x1006) -> EMCY 0x8700")
    p.set_defaults(mode=LOCKSTEP)
    p.add_argument("--period-ms", type=float, default=10.0,
                   help="cycle period: time per SYNC in lockstep, the clock in free-running (0x60C2), ms")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise and the TPDO-drop generator")
    p.add_argument("--no-plant", action="store_true", help="drives only: load cells read 0 (protocol tests)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: until a signal)")
    f = p.add_argument_group("faults at start-up (also settable at run time over SDO, object 0x2000)")
    f.add_argument("--drop-tpdo", action="append", default=[], metavar="[NODE:]SHARE", help="drop this share 0..1 of TPDOs")
    f.add_argument("--delay-tpdo", action="append", default=[], metavar="[NODE:]CYCLES", help="delay TPDOs by whole cycles")
    f.add_argument("--stop-heartbeat", action="append", default=[], metavar="NODE", help="silence a node's heartbeat")
    f.add_argument("--raise-fault", action="append", default=[], metavar="NODE:CODE", help="raise a drive fault code")
    f.add_argument("--freeze-encoder", action="append", default=[], metavar="NODE", help="freeze a node's 0x6064")
    f.add_argument("--break-cable", action="append", default=[], metavar="NODE", help="break a node's cable")
    return p


class _ArgError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, no usage dump
        raise _ArgError(message)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    parser.__class__ = _Parser
    try:
        args = parser.parse_args(argv)
    except _ArgError as exc:
        print(f"winch_emulator: error: {exc}", file=sys.stderr)
        return 2
    try:
        robot = load_robot(args.robot, args.set)
        if not 0.01 <= args.period_ms <= 1000.0:
            raise InputError(f"--period-ms {args.period_ms}: must lie in 0.01..1000")
        settings = parse_fault_flags(args.drop_tpdo, args.delay_tpdo, args.stop_heartbeat, args.raise_fault,
                                     args.freeze_encoder, args.break_cable)
        if args.duration is not None and not args.duration > 0:
            raise InputError(f"--duration {args.duration}: must be positive")
        # The emulated robot is the plant's description: the model's (--robot, --set) with --plant-set.
        try:
            robot = robot.with_overrides(args.plant_set, flag="--plant-set")
        except InputError as exc:
            raise InputError(f"the plant's description: {exc}") from None
        scenario = load_scenario(args.scenario, robot) if args.scenario is not None else None
        if args.no_plant and (args.plant is not None or (scenario is not None and scenario.needs_plant)):
            raise InputError("--no-plant: there is no plant for --plant or a payload/force scenario event")
        kind = None if args.no_plant else (args.plant or default_plant_kind(robot))
        try:
            rig = Rig(robot, plant=kind, seed=args.seed, period_s=args.period_ms / 1000.0, mode=args.mode)
            rig.apply_settings(settings)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        if scenario is not None:
            rig.scenario = ScenarioPlayer(scenario)
    except InputError as exc:
        print(f"winch_emulator: error: {exc}", file=sys.stderr)
        return 2

    import can

    from .node import CanAdapter

    from protocol.pdo_layout import line_endpoints

    try:
        # one bus per line of the description ([[bus.line]]); --interface/--channel for a line without its own
        ends = line_endpoints(robot, args.interface, args.channel)
    except InputError as exc:
        print(f"winch_emulator: error: {exc}", file=sys.stderr)
        return 2
    buses = []
    for k, (itf, ch, rate) in enumerate(ends):
        bitrate = args.bitrate or rate
        try:
            buses.append(can.Bus(interface=itf, channel=ch, bitrate=bitrate))
        except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            print(f"winch_emulator: error: --interface {itf} --channel {ch}: cannot open: {msg}", file=sys.stderr)
            for b in buses:
                b.shutdown()
            return 2
    bus = buses if len(buses) > 1 else buses[0]
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    adapter = CanAdapter(bus, rig)
    try:
        adapter.start()
        stop.wait(args.duration)
    finally:
        adapter.stop()
        for b in buses:
            b.shutdown()
        for s, h in previous.items():
            signal.signal(s, h)
    return 0


if __name__ == "__main__":
    sys.exit(main())
