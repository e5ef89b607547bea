"""Benchmark (not a test): the cycle's compute time, read -> write, along a trajectory without a bus.

    python -m controller.bench_cycle [--rate 250] [--cycles 5000] [--method consistent] [--trajectory thesis] [--json]
    python -m controller.bench_cycle --baseline REV [--blocks 5] [--cycles 1500]   # before/after, one run

Uses :func:`controller.cycle.time_cycle_compute` (the function ``cablebot bench`` can call too): the
feedback of each cycle is what the previous one commanded, the garbage collector is frozen after a
warm-up, and the result gives p50 / p99 / max of the whole compute and the p50 of every stage, plus
the IPK iterations per cable per cycle and the QP fallbacks. Medians on a shared VM are usable; its
tails are the hypervisor's.

``--baseline REV`` times the cycle of git revision REV (its ``controller/cycle.py``, ``estimator.py``
and ``fpk.py``; everything else, IPK and allocation included, from the working tree) against the
working tree's, in alternating blocks in one process, so that both see the same machine load; it
reports the median over blocks of each block's p50 / p99 and the ratio after / before.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np

from protocol.robot import load_robot

from .cycle import time_cycle_compute
from .recorder import machine_description

_REPO = Path(__file__).resolve().parents[1]


def _module_from_source(name: str, src: str, origin: str) -> ModuleType:
    """Execute ``src`` as ``controller.<name>`` (relative imports resolve inside ``controller``)."""
    spec = importlib.util.spec_from_loader(f"controller.{name}", loader=None, origin=origin)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "controller"
    mod.__file__ = origin
    sys.modules[spec.name] = mod
    exec(compile(src, origin, "exec"), mod.__dict__)
    return mod


def load_baseline_cycle(rev: str) -> ModuleType:
    """controller/cycle.py of git revision ``rev``, with that revision's estimator.py and fpk.py."""
    def show(path: str) -> str:
        return subprocess.run(["git", "-C", str(_REPO), "show", f"{rev}:{path}"], check=True,
                              capture_output=True, text=True).stdout
    tag = "".join(c for c in rev if c.isalnum())[:12]
    _module_from_source(f"_base_{tag}_fpk", show("controller/fpk.py"), f"{rev}:controller/fpk.py")
    est = show("controller/estimator.py").replace("from .fpk import", f"from ._base_{tag}_fpk import")
    _module_from_source(f"_base_{tag}_estimator", est, f"{rev}:controller/estimator.py")
    cyc = (show("controller/cycle.py").replace("from .estimator import", f"from ._base_{tag}_estimator import")
           .replace("from .fpk import", f"from ._base_{tag}_fpk import"))
    return _module_from_source(f"_base_{tag}_cycle", cyc, f"{rev}:controller/cycle.py")


def compare(rev: str, rate: float, cycles: int, blocks: int, method: str, trajectory: str) -> dict:
    """Interleaved blocks of the baseline's and the working tree's cycle; medians over blocks."""
    base = load_baseline_cycle(rev)
    robot = load_robot()
    runs: dict[str, list] = {"before": [], "after": []}
    for _ in range(blocks):
        runs["before"].append(base.time_cycle_compute(robot, rate, cycles, method, trajectory))
        runs["after"].append(time_cycle_compute(robot, rate, cycles, method, trajectory))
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
    p = argparse.ArgumentParser(prog="python -m controller.bench_cycle", description=__doc__.splitlines()[0])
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
