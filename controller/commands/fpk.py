"""`cablebot fpk L1 .. Ln [--method consistent|thesis|straight] [--tensions T1 .. Tn] [--json]` (cli.md)."""

from __future__ import annotations

import argparse
import math

from protocol.errors import InputError


def register(subparsers, common) -> None:
    p = subparsers.add_parser("fpk", parents=[common], help="forward kinematics: the pose from cable lengths")
    p.add_argument("lengths", type=float, nargs="+", metavar="L", help="unstretched cable lengths, m, in cable order")
    p.add_argument("--method", choices=("consistent", "thesis", "straight"), default="consistent")
    p.add_argument("--tensions", type=float, nargs="+", metavar="T", default=None,
                   help="measured tower tensions, N (consistent: least squares; thesis: the tensions used)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from controller.cli import load_robot_from_args, print_json
    from controller.mechanics.fpk import make_fpk
    from controller.mechanics.model import RobotModel

    model = RobotModel.from_description(load_robot_from_args(args))
    if len(args.lengths) != model.n:
        raise InputError(f"expected {model.n} cable lengths, got {len(args.lengths)}")
    for i, v in enumerate(args.lengths, start=1):
        if not (math.isfinite(v) and v > 0):
            raise InputError(f"L{i}: a cable length must be finite and > 0 m, got {v}")
    if args.tensions is not None:
        if len(args.tensions) != model.n:
            raise InputError(f"--tensions: expected {model.n} tensions, got {len(args.tensions)}")
        for i, v in enumerate(args.tensions, start=1):
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"--tensions T{i}: must be finite and > 0 N, got {v}")
    res = make_fpk(model, args.method).solve(args.lengths, tensions=args.tensions)
    if not res.converged or model.pose_problem(res.pose_m) is not None:
        raise InputError(f"no equilibrium pose inside the workspace for lengths {args.lengths} "
                         f"({args.method}): {res.status}")
    out = {"pose_m": res.pose_m, "iterations": res.iterations, "residual": res.residual,
           "method": args.method, "status": res.status}
    if res.H_N is not None:
        out["H_N"], out["V_N"] = res.H_N, res.V_N
    if args.json:
        print_json(out)
        return 0
    x, y, z = res.pose_m
    print(f"pose {x:.6f} {y:.6f} {z:.6f} m   method {args.method}   iterations {res.iterations}   residual {res.residual:.3g}   {res.status}")
    return 0
