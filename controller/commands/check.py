"""`cablebot check --interface IF --channel CH [--rate HZ] [--json]`: the preflight of a deployment.

Prints a pass/fail table (one JSON object with ``--json``) of :func:`controller.deploy.preflight.run_preflight`.

Exit codes: 0 every check passed (warnings allowed; with ``--strict`` warnings fail too);
3 a check failed that would make a run unsafe (a drive missing, a wrong PDO mapping, a bus load over
the limit, the interface down or bus-off, ...); 2 bad input (unknown interface name, invalid robot
description or rate); 1 a failure of the program itself. 3 is distinct from 1 so that a script or
systemd (``ExecStartPre=``) can tell "the deployment is not safe" from "the check crashed".
"""

from __future__ import annotations

import argparse
import logging
import sys

EXIT_PREFLIGHT_FAILED = 3
DEFAULT_RATE_HZ = 250.0   # can-protocol.md 5.3: comfortable for 4 drives on one 1 Mbit/s bus


def _cpus(text: str) -> list[int]:
    try:
        cpus = sorted({int(c) for c in text.split(",") if c.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected CPU numbers like 1 or 2,3, got {text!r}") from None
    if not cpus or min(cpus) < 0:
        raise argparse.ArgumentTypeError(f"expected CPU numbers like 1 or 2,3, got {text!r}")
    return cpus


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("check", parents=[common], help="preflight of a deployment (interface, drives, PDOs, bus load, real time)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--interface", required=True, metavar="IF", help="python-can interface: socketcan, virtual, pcan, ...")
    p.add_argument("--channel", required=True, metavar="CH", help="channel, e.g. can0 (virtual: any name)")
    p.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, metavar="HZ",
                   help=f"controller rate whose bus load is checked (default {DEFAULT_RATE_HZ:g})")
    p.add_argument("--timeout", type=float, default=1.0, metavar="S",
                   help="how long to wait for heartbeats and boot-ups (default 1 s)")
    p.add_argument("--no-reset", action="store_true",
                   help="only listen: send no NMT reset communication to drives that stay silent")
    p.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority to probe (default 50)")
    p.add_argument("--cpus", type=_cpus, default=None, metavar="LIST", help="CPU affinity to probe, e.g. 1 or 2,3")
    p.add_argument("--strict", action="store_true", help="warnings fail too")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from controller.cli import load_robot_from_args, print_json
    from controller.deploy.preflight import run_preflight
    from protocol.errors import InputError

    # canopen logs every SDO timeout of a missing drive as a warning; the table already says it.
    logging.getLogger("canopen").addHandler(logging.NullHandler())
    robot = load_robot_from_args(args)
    if not args.timeout > 0:
        raise InputError(f"--timeout {args.timeout}: must be > 0 s")
    report = run_preflight(robot, args.interface, args.channel, args.rate, timeout_s=args.timeout,
                           reset=not args.no_reset, priority=args.priority, cpus=args.cpus)
    ok = report.ok and not (args.strict and report.warnings)
    if args.json:
        out = report.to_dict()
        out.update(ok=ok, interface=args.interface, channel=args.channel, rate_hz=args.rate, robot=robot.source)
        print_json(out)
    else:
        sys.stdout.write(f"cablebot check: {args.interface} {args.channel}, {args.rate:g} Hz, robot {robot.source}\n")
        sys.stdout.write(report.table() + "\n")
        if args.strict and report.warnings and report.ok:
            sys.stdout.write("--strict: warnings count as failures\n")
    return 0 if ok else EXIT_PREFLIGHT_FAILED
