"""`cablebot study NAME [--out DIR] [--quick]`: the thesis' studies as CSV and PNG.

NAME is one of snapshot, trajectory, diameter, density, mass, area, aspect, materials, iterations,
remaining-workspace (issue 25: where the remaining cables can hold the platform after one breaks), or
``all``; or ``sweep-oracles`` (controller/commands/sweep_oracles.py: the harvesting sweep on the
embedded rig with the controller told the plant's true mass and/or pose; ``--oracle``, ``--duration``,
``--tabulate``); or ``cable-break`` (controller/commands/cable_break_study.py: both responses to a
cable break over poses at rest and times along a path, lockstep runs on a Dask cluster); or
``break-safe`` (controller/commands/break_safe_study.py: where a break can be caught by any motion
within the drives' limits, and with what winch speed the rest could be). Each study shows the thesis method and the consistent method side by side and, for each,
where the plant settles when commanded that method's lengths. This command is a command-line
composition: it hands the emulator's plant (the independent static-equilibrium solve) to the studies,
which themselves know only the controller.
"""

from __future__ import annotations

import argparse
import sys

from controller.cli import load_robot_from_args, print_json
from controller.commands.progress import Progress, wanted
from protocol.errors import InputError


def register(subparsers, common) -> None:
    p = subparsers.add_parser("study", parents=[common], help="the thesis' studies as CSV and PNG",
                              description=__doc__.splitlines()[0])
    p.add_argument("name", metavar="NAME", help="snapshot, trajectory, diameter, density, mass, area, aspect, "
                                               "materials, iterations, remaining-workspace, all, sweep-oracles, "
                                               "cable-break or break-safe")
    p.add_argument("--out", metavar="DIR", default="studies", help="output folder (default: ./studies)")
    p.add_argument("--quick", action="store_true", help="fewer parameter values (for tests)")
    from controller.offline.oracles import ORACLES

    g = p.add_argument_group("sweep-oracles (the harvesting sweep on the embedded rig, lockstep)")
    g.add_argument("--oracle", action="append", choices=ORACLES, default=None,
                   help="none, mass (the plant's true mass), pose (its true pose) or both; repeatable "
                        "(default: all four, one after the other)")
    g.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop each run after S s of motion (default: the whole sweep)")
    g.add_argument("--weighing", choices=("estimator", "rope-modes"), default="estimator",
                   help="the controller's weighing in every run (cablebot run --weighing; default estimator); "
                        "the truth's mass oracle replaces either")
    g.add_argument("--tabulate", action="store_true",
                   help="run nothing: the table and figure of the oracle runs (sweep-oracles), of the cases "
                        "(cable-break) or of the map (break-safe) already in --out")
    from controller.commands.cable_break_study import register_options

    register_options(p)
    g = p.add_argument_group("break-safe (issue 25: where a cable break can be caught within the drives' limits)")
    g.add_argument("--height", action="append", default=None, metavar="Z",
                   help="a harvesting height of the map (m); repeatable (default: the sweep's 1, 1.5 and 2; "
                        "--quick: 1)")
    g.add_argument("--winch-speed", action="append", default=None, metavar="V",
                   help="a winch speed to try where the drives' own cannot catch a break (m/s, the acceleration "
                        "scaled alike); repeatable (default: the drives' own x1, x2, x4, x8)")
    p.set_defaults(func=run)


def make_plant(robot):
    """The emulator's plant for a robot description: ``.settle(lengths, warm=None) -> PlantState``."""
    from winch_emulator.plant import Plant

    return Plant(robot)


def run(args: argparse.Namespace) -> int:
    from controller.offline.studies import STUDIES, StudyContext, run_study

    if args.name == "sweep-oracles":
        from controller.commands.sweep_oracles import run as run_sweep_oracles

        return run_sweep_oracles(args)
    from controller.commands.cable_break_study import given as cable_break_given, run as run_cable_break

    if args.name == "break-safe":
        from controller.commands.break_safe_study import run as run_break_safe

        return run_break_safe(args)
    if args.height or args.winch_speed:
        raise InputError("--height and --winch-speed are break-safe's options")
    if args.name == "cable-break":
        return run_cable_break(args)
    if cable_break_given(args):
        raise InputError("--pose, --cable, --at, --response, --scheduler and --workers are cable-break's options")
    if args.oracle or args.duration is not None or args.tabulate or args.weighing != "estimator":
        raise InputError("--oracle, --duration, --weighing and --tabulate are sweep-oracles' options")
    names = list(STUDIES) if args.name == "all" else [args.name]
    for n in names:
        if n not in STUDIES:
            raise InputError(f"unknown study {n!r}; expected one of {', '.join(STUDIES)}, all or sweep-oracles")
    robot = load_robot_from_args(args)
    # Progress on a terminal's stderr: one line, poses evaluated, the study that runs.
    with Progress(wanted(args), "study", unit="pose") as progress:
        ctx = StudyContext(robot, make_plant, quick=args.quick, on_pose=progress.step)
        written = {}
        for k, n in enumerate(names, start=1):
            progress.note(f"{n} ({k}/{len(names)})")
            res = run_study(n, ctx, args.out)
            written[n] = {"csv": str(res.csv_path), "png": str(res.png_path), "rows": len(res.rows), **res.summary}
            if not args.json:
                progress.clear()
                sys.stdout.write(f"{n}: {res.csv_path} ({len(res.rows)} rows), {res.png_path}\n")
    if args.json:
        print_json({"studies": written})
    return 0
