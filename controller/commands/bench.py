"""`cablebot bench [--json] [--quick]`: solver speeds and iteration counts on this machine.

Every figure is measured in one process and one run, with the thesis method as the thesis ran it
(SciPy ``fsolve`` per cable + ``linprog``) as the baseline of the speed-up ratio. JSON keys: see
../shared/spec/cli.md (``solvers``, ``cycle_compute_us``, ``ipk_warm_iterations``,
``speedup_vs_scipy_thesis``, ``machine``) plus a few additions.
"""

from __future__ import annotations

import argparse
import sys

from controller.cli import load_robot_from_args, print_json
from controller.commands.progress import Progress, wanted


def register(subparsers, common) -> None:
    p = subparsers.add_parser("bench", parents=[common], help="solver speeds and iteration counts on this machine",
                              description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke test; medians less stable)")
    p.add_argument("--samples", type=int, default=None, metavar="N",
                   help="use only the first N samples of the 1 kHz trajectory (smoke tests; default: all)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from controller.offline.bench import run_bench

    robot = load_robot_from_args(args)
    # Progress on a terminal's stderr: the measurement that runs (nothing with --json or no terminal).
    with Progress(wanted(args), "bench", unit="measurement") as progress:
        result = run_bench(robot, quick=args.quick, max_samples=args.samples,
                           progress=lambda name: progress.step(note=name))
    if args.json:
        print_json(result)
        return 0
    out = sys.stdout
    out.write(f"machine: {result['machine']}\n")
    out.write(f"{'solver':34s} {'p50 us':>10s} {'p99 us':>10s} {'iter mean':>10s} {'iter max':>9s} {'reps':>7s}\n")
    for name, t in result["solvers"].items():
        im = "-" if t["iterations_mean"] is None else f"{t['iterations_mean']:.2f}"
        ix = "-" if t["iterations_max"] is None else str(t["iterations_max"])
        out.write(f"{name:34s} {t['p50_us']:10.1f} {t['p99_us']:10.1f} {im:>10s} {ix:>9s} {t['reps']:7d}\n")
    c, w = result["cycle_compute_us"], result["ipk_warm_iterations"]
    tr = result["trajectory"]
    out.write(f"cycle compute: p50 {c['p50']:.1f} us, p99 {c['p99']:.1f} us\n")
    out.write(f"warm consistent IPK iterations per cable per cycle along the thesis trajectory at "
              f"{tr['rate_hz']:.0f} Hz, {tr['speed_m_s']} m/s ({tr['samples']} cycles): mean {w['mean']:.3f}, max {w['max']}\n")
    out.write(f"speed-up of the warm consistent IPK + allocation over the SciPy thesis method: "
              f"{result['speedup_vs_scipy_thesis']:.1f}x (same run, ratio of medians)\n")
    return 0
