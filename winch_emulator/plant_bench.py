"""`python -m winch_emulator plant-bench [--rate HZ]... [--seconds S] [--segments N] [--pose X Y Z] [--static] [--json]`.

The emulated robot's cost per SYNC: wall time of :meth:`winch_emulator.rig.Rig.advance` (drives and
plant over one period: MoorDyn sub-steps and the load cells for the dynamic plant, the equilibrium
solve for the static one) at each rate, with the robot resting at its start pose (``--pose``: the
description's ``effector.start_pose_m`` replaced; MoorDyn's time step shrinks with the shortest
cable, so the cost grows near the towers) and the
winches paying out and hauling in 5 cm at 0.2 Hz (the plant's cost does not depend on the motion
otherwise; the drives' servo runs in either case). Reports p50, p99 and max in ms, and the share of
the period at p99. Measures the machine it runs on: quote it with the machine's load.

Exit codes: 0 done; 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from protocol.errors import InputError
from protocol.robot import load_robot


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        raise InputError(f"plant-bench: {message}")


def measure(robot, plant: str, rate_hz: float, seconds: float) -> dict:
    """Per-SYNC wall times (ms) of the rig's advance at ``rate_hz`` over ``seconds`` of emulated time."""
    from winch_emulator.rig import Rig

    period = 1.0 / rate_hz
    rig = Rig(robot, plant=plant, period_s=period)
    cpm = rig.scaling.counts_per_metre
    x0 = [d.x for d in rig.drives]
    n = max(1, int(round(seconds * rate_hz)))
    times = np.empty(n)
    for k in range(n):
        # move the drums directly (the drives are not enabled here): +-5 cm at 0.2 Hz
        off = 0.05 * math.sin(2.0 * math.pi * 0.2 * k * period) * cpm
        for d, x in zip(rig.drives, x0):
            d.x = x + off
        rig.sync()
        t0 = time.perf_counter()
        rig.advance()
        times[k] = time.perf_counter() - t0
    ms = times * 1e3
    return {
        "plant": plant,
        "rate_hz": rate_hz,
        "cycles": n,
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "p99_share_of_period": float(np.percentile(ms, 99) / (period * 1e3)),
        "plant_failures": int(rig.plant_failures),
    }


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = _Parser(prog="python -m winch_emulator plant-bench", description=__doc__.splitlines()[2])
    parser.add_argument("--rate", dest="rates", type=float, action="append", default=None, metavar="HZ")
    parser.add_argument("--seconds", type=float, default=10.0, help="emulated seconds per rate (default 10)")
    parser.add_argument("--segments", type=int, default=None, help="MoorDyn segments per cable (plant.segments)")
    parser.add_argument("--pose", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                        help="rest pose of the robot while measuring, m (default: effector.start_pose_m)")
    parser.add_argument("--static", action="store_true", help="also measure the static plant, side by side")
    parser.add_argument("--robot", default=None)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--json", action="store_true")
    try:
        args = parser.parse_args(argv)
        rates = args.rates or [100.0, 250.0]
        for r in rates:
            if not (math.isfinite(r) and 0 < r <= 2000):
                raise InputError(f"plant-bench: --rate {r}: must be in (0, 2000] Hz")
        if not (math.isfinite(args.seconds) and 0 < args.seconds <= 3600):
            raise InputError(f"plant-bench: --seconds {args.seconds}: must be in (0, 3600]")
        overrides = list(args.overrides)
        if args.segments is not None:
            overrides.append(f"plant.segments={args.segments}")
        if args.pose is not None:
            overrides.append("effector.start_pose_m=[" + ", ".join(repr(float(v)) for v in args.pose) + "]")
        robot = load_robot(args.robot, overrides)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    results = []
    for r in rates:
        results.append(measure(robot, "dynamic", r, args.seconds))
        if args.static:
            results.append(measure(robot, "static", r, args.seconds))
    if args.json:
        print(json.dumps({"segments": int(robot.raw.get("plant", {}).get("segments", 20)), "results": results}))
    else:
        for res in results:
            print(f"{res['plant']:8s} {res['rate_hz']:7.1f} Hz: p50 {res['p50_ms']:.3f} ms, p99 {res['p99_ms']:.3f} ms, "
                  f"max {res['max_ms']:.3f} ms ({100 * res['p99_share_of_period']:.1f} % of the period at p99), "
                  f"{res['cycles']} SYNCs")
    return 0
