"""`cablebot ipk X Y Z [--method consistent|thesis|straight] [--allocator qp|lp|pi] [--json]` (cli.md)."""

from __future__ import annotations

import argparse
import math

from protocol.errors import InputError


def register(subparsers, common) -> None:
    p = subparsers.add_parser("ipk", parents=[common], help="inverse kinematics at one pose: cable lengths and tensions")
    p.add_argument("x", type=float, help="pose x, m (frame {A})")
    p.add_argument("y", type=float, help="pose y, m")
    p.add_argument("z", type=float, help="pose z, m")
    p.add_argument("--method", choices=("consistent", "thesis", "straight"), default="consistent")
    p.add_argument("--allocator", choices=("qp", "lp", "pi"), default=None,
                   help="tension allocation (default: qp; lp for the thesis method)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from controller.cli import load_robot_from_args, print_json
    from controller.mechanics.ipk import make_ipk
    from controller.mechanics.model import RobotModel

    model = RobotModel.from_description(load_robot_from_args(args))
    pose = (args.x, args.y, args.z)
    why = model.pose_problem(pose)
    if why is not None:
        raise InputError(f"pose outside the feasible workspace: {why}")
    allocator = args.allocator or ("lp" if args.method == "thesis" else "qp")
    res = make_ipk(model, args.method, allocator).solve(pose)
    if res.allocation is not None and not res.allocation.ok and not (allocator == "pi" and res.allocation.code == 2):
        raise InputError(f"pose ({args.x}, {args.y}, {args.z}) has no feasible tension distribution "
                         f"(tension bounds [{model.Tmin}, {model.Tmax}] N): {res.allocation.status}")
    if not all(math.isfinite(v) for v in res.lengths_m):
        raise RuntimeError(f"IPK failed at ({args.x}, {args.y}, {args.z}): {res.status}")
    out = {
        "pose_m": list(pose),
        "lengths_m": res.lengths_m,
        "straight_lengths_m": res.straight_lengths_m,
        "tensions_N": res.tensions_N,
        "method": args.method,
        "allocator": allocator,
        "iterations": res.iterations,
        "equilibrium_residual_N": res.equilibrium_residual_N,
        "tensions_effector_N": res.tensions_effector_N,
        "tensions_tower_N": res.tensions_tower_N,
        "H_N": res.H_N,
        "V_N": res.V_N,
        "status": res.status,
        "converged": res.converged,
    }
    if args.method != "thesis":
        # The thesis method at the same pose, for comparison: its lengths are not in equilibrium.
        th = make_ipk(model, "thesis", "lp").solve(pose)
        out["thesis_equilibrium_residual_N"] = th.equilibrium_residual_N
    if args.json:
        print_json(out)
        return 0
    print(f"pose {pose[0]:g} {pose[1]:g} {pose[2]:g} m   method {args.method}   allocator {allocator}   {res.status}")
    print(" cable   length m   straight m   tension N   iterations")
    for i in range(model.n):
        print(f" {i + 1:5d} {res.lengths_m[i]:10.5f} {res.straight_lengths_m[i]:12.5f} {res.tensions_N[i]:11.1f} {int(res.iterations[i]):8d}")
    print(f" equilibrium residual {res.equilibrium_residual_N:.3g} N")
    if "thesis_equilibrium_residual_N" in out:
        print(f" (thesis method at this pose: {out['thesis_equilibrium_residual_N']:.1f} N)")
    return 0
