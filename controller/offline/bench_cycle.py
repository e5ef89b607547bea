"""Benchmark (not a test): the cycle's compute time, read -> write, along a trajectory without a bus.

    python -m controller.offline.bench_cycle [--rate 250] [--cycles 5000] [--method consistent] [--trajectory thesis] [--json]
    python -m controller.offline.bench_cycle --baseline REV [--blocks 5] [--cycles 1500]   # before/after, one run

Uses :func:`controller.loop.cycle.time_cycle_compute` (the function ``cablebot bench`` can call too): the
feedback of each cycle is what the previous one commanded, the garbage collector is frozen after a
warm-up, and the result gives p50 / p99 / max of the whole compute and the p50 of every stage, plus
the IPK iterations per cable per cycle and the QP fallbacks. Medians on a shared VM are usable; its
tails are the hypervisor's.

``--baseline REV`` times the cycle of git revision REV (its whole tree, extracted with ``git
archive`` into a temporary folder) against the working tree's, in alternating blocks, each block in a
fresh interpreter whose ``sys.path`` starts at that tree, so that both see the same machine load and
an old revision's layout (the flat ``controller/`` before the rooms) works as well as today's; it
reports the median over blocks of each block's p50 / p99 and the ratio after / before.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from protocol.robot import load_robot

from controller.loop.cycle import time_cycle_compute
from controller.loop.recorder import machine_description

_REPO = Path(__file__).resolve().parents[2]

# One block, run in a fresh interpreter: the cycle module of whichever layout the tree on sys.path has.
_BLOCK = """
import json, sys
try:
    from controller.loop.cycle import time_cycle_compute
except ImportError:
    from controller.cycle import time_cycle_compute
from protocol.robot import load_robot
rate, cycles, method, trajectory = float(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
json.dump(time_cycle_compute(load_robot(), rate, cycles, method, trajectory), sys.stdout)
"""


def extract_revision(rev: str, dest: Path) -> Path:
    """The tree of git revision ``rev`` (protocol/ and controller/) extracted under ``dest``."""
    archive = subprocess.run(["git", "-C", str(_REPO), "archive", "--format=tar", rev, "protocol", "controller"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    return dest


def time_block(tree: Path, rate: float, cycles: int, method: str, trajectory: str) -> dict:
    """One block of :func:`time_cycle_compute` in a fresh interpreter importing from ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", _BLOCK, str(rate), str(cycles), method, trajectory],
                         cwd=str(tree), env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out)


def compare(rev: str, rate: float, cycles: int, blocks: int, method: str, trajectory: str) -> dict:
    """Interleaved blocks of the baseline's and the working tree's cycle; medians over blocks."""
    runs: dict[str, list] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory(prefix="cablebot-baseline-") as tmp:
        base = extract_revision(rev, Path(tmp))
        for _ in range(blocks):
            runs["before"].append(time_block(base, rate, cycles, method, trajectory))
            runs["after"].append(time_block(_REPO, rate, cycles, method, trajectory))
    out: dict = {"baseline": rev, "rate_hz": rate, "cycles_per_block": cycles, "blocks": blocks,
                 "method": method, "trajectory": trajectory}
    for name, rs in runs.items():
        out[name] = {
            "p50_us": float(np.median([r["p50_us"] for r in rs])),
            "p99_us": float(np.median([r["p99_us"] for r in rs])),
            "block_p50s_us": [round(r["p50_us"], 1) for r in rs],
            "stages_p50_us": {k: float(np.median([r["stages_p50_us"][k] for r in rs])) for k in rs[0]["stages_p50_us"]},
            "ipk_iterations_max": max(r["ipk_iterations"]["max"] for r in rs),
            "ipk_iterations_mean": float(np.mean([r["ipk_iterations"]["mean"] for r in rs])),
            "qp_fallbacks": sum(r["qp_fallbacks"] for r in rs),
        }
    out["ratio_p50_after_over_before"] = out["after"]["p50_us"] / out["before"]["p50_us"]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m controller.offline.bench_cycle", description=__doc__.splitlines()[0])
    p.add_argument("--rate", type=float, default=250.0)
    p.add_argument("--cycles", type=int, default=5000)
    p.add_argument("--method", default="consistent", choices=("consistent", "thesis", "straight"))
    p.add_argument("--trajectory", default="thesis")
    p.add_argument("--baseline", default=None, metavar="REV", help="also time git revision REV's cycle (before/after)")
    p.add_argument("--blocks", type=int, default=5, help="alternating blocks with --baseline")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if a.baseline:
        out = compare(a.baseline, a.rate, a.cycles, a.blocks, a.method, a.trajectory)
        out["machine"] = machine_description()
        if a.json:
            json.dump(out, sys.stdout, indent=2)
            sys.stdout.write("\n")
        else:
            for name in ("before", "after"):
                o = out[name]
                st = ", ".join(f"{k} {v:.0f}" for k, v in o["stages_p50_us"].items())
                label = a.baseline if name == "before" else "working tree"
                sys.stdout.write(f"{name} ({label}): p50 {o['p50_us']:.0f} us, p99 {o['p99_us']:.0f} us "
                                 f"(blocks p50 {o['block_p50s_us']}); stages p50 (us): {st}; "
                                 f"IPK iterations/cable/cycle mean {o['ipk_iterations_mean']:.2f} max {o['ipk_iterations_max']}\n")
            sys.stdout.write(f"ratio p50 after/before: {out['ratio_p50_after_over_before']:.2f} "
                             f"({a.rate:g} Hz, {a.method}, {a.trajectory}, {a.blocks} x {a.cycles} cycles each)\n")
        return 0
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
