"""Benchmark (not a test): the cycle's compute time, read -> write, along a trajectory without a bus.

    python -m controller.bench_cycle [--rate 250] [--cycles 5000] [--method consistent] [--trajectory thesis] [--json]

Uses :func:`controller.cycle.time_cycle_compute` (the function ``cablebot bench`` can call too): the
feedback of each cycle is what the previous one commanded, the garbage collector is frozen after a
warm-up, and the result gives p50 / p99 / max of the whole compute and the p50 of every stage, plus
the IPK iterations per cable per cycle and the QP fallbacks. Medians on a shared VM are usable; its
tails are the hypervisor's.
"""

from __future__ import annotations

import argparse
import json
import sys

from protocol.robot import load_robot

from .cycle import time_cycle_compute
from .recorder import machine_description


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m controller.bench_cycle", description=__doc__.splitlines()[0])
    p.add_argument("--rate", type=float, default=250.0)
    p.add_argument("--cycles", type=int, default=5000)
    p.add_argument("--method", default="consistent", choices=("consistent", "thesis", "straight"))
    p.add_argument("--trajectory", default="thesis")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    out = time_cycle_compute(load_robot(), a.rate, a.cycles, a.method, a.trajectory)
    out["machine"] = machine_description()
    if a.json:
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        st = ", ".join(f"{k} {v:.0f}" for k, v in out["stages_p50_us"].items())
        sys.stdout.write(f"cycle compute at {a.rate:g} Hz ({a.method}, {a.trajectory}, {a.cycles} cycles): "
                         f"p50 {out['p50_us']:.0f} us, p99 {out['p99_us']:.0f} us, max {out['max_us']:.0f} us\n"
                         f"  stages p50 (us): {st}\n"
                         f"  IPK iterations per cable per cycle: mean {out['ipk_iterations']['mean']:.2f}, "
                         f"max {out['ipk_iterations']['max']}; QP fallbacks {out['qp_fallbacks']}\n"
                         f"  machine: {out['machine']['cpu']}, {out['machine']['cores']} cores\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
