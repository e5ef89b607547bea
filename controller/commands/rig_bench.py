"""`python -m controller.commands.rig_bench [--runs N] [--seconds S] [--rate HZ] [--plant KIND]
[--compare] [--log-dir DIR] [--json]`: the loop's cost on the embedded rig, paced.

Runs the main job (`cablebot run`'s embedded rig: the controller with feed-forward and mass estimation,
the emulated drives and plant in this process, real-time pacing, SCHED_FIFO and mlockall where
granted) ``--runs`` times for ``--seconds`` each, and reports from every run folder's cycles.csv the
whole cycle's compute (t_cycle_us: read to the final targets, the safety stage included) p50 / p99 /
max, its stages' p50, the wait for the TPDOs, the cycle-start lateness and the overruns, and the
machine's own timer latency measured beside each run by cyclictest (rt-tests, when installed).

``--compare`` adds, after them, as many runs with the emulator computing each period's plant right
after the TPDOs instead of at the next SYNC (``CanAdapter(defer_advance=False)``, the arrangement
before the rig deferred it), so that the two arrangements are measured side by side on the same
machine: the plant's sub-steps then run while the loop computes.

Measures the machine it runs on (quote its load: an idle machine for the figure on docs/figures.md). Exit codes:
0 every run finished without an overrun; 1 some run did not (a fault, or an overrun); 2 bad input.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from pathlib import Path

import numpy as np

from protocol.errors import InputError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        raise InputError(f"rig_bench: {message}")


STAGE_COLUMNS = ("t_read_us", "t_estimate_us", "t_plan_us", "t_allocate_us", "t_ipk_us", "t_write_us",
                 "t_safety_us")


def _column(rows: list[dict], name: str) -> np.ndarray:
    v = np.array([float(r[name]) if r.get(name, "") != "" else np.nan for r in rows])
    return v[np.isfinite(v)]


def one_run(robot, seconds: float, rate_hz: float, plant: str, log_dir: str, run_id: str, deferred: bool) -> dict:
    """One paced run of the embedded rig; its figures (us) from the run folder."""
    from controller.commands.run import run_embedded
    from controller.loop.runner import RunOptions

    def arrange(rig, adapter, ctl):
        adapter.defer_advance = deferred

    from controller.report.cyclictest import finish_cyclictest, start_cyclictest

    opts = RunOptions(rate_hz=rate_hz, duration_s=seconds, paced=True, realtime=True, log_dir=log_dir,
                      run_id=run_id, feedforward=True, mass_estimation=True, damping=True)
    # The machine's own timer latency beside the run (cyclictest at the loop's priority and period):
    # an overrun on a machine whose timer wakes up that late is the machine's, not the loop's.
    ct_dir = Path(log_dir) / f"{run_id}-cyclictest"
    ct_dir.mkdir(parents=True, exist_ok=True)
    ct = start_cyclictest(ct_dir, duration_s=seconds + 5.0, interval_us=int(round(1e6 / rate_hz)), priority=50)
    try:
        summary, _ = run_embedded(robot, opts, rig_hooks=arrange, plant=plant)
    finally:
        machine = finish_cyclictest(ct)
    with open(Path(summary["run_dir"]) / "cycles.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("phase") == "1"]  # the motion phase
    t = _column(rows, "t_cycle_us")
    wait = _column(rows, "t_wait_us")
    late = _column(rows, "lateness_us")
    return {
        "run_dir": summary["run_dir"], "plant_after_tpdo": not deferred, "stop_reason": summary["stop_reason"],
        "faults": summary["faults"], "cycles": int(summary["cycles"]), "overruns": int(summary.get("overruns", 0)),
        "t_cycle_us": {"p50": float(np.percentile(t, 50)), "p99": float(np.percentile(t, 99)),
                       "max": float(t.max())} if t.size else None,
        "stages_p50_us": {c[2:-3]: float(np.percentile(_column(rows, c), 50)) for c in STAGE_COLUMNS
                          if _column(rows, c).size},
        "t_wait_us_p50": float(np.percentile(wait, 50)) if wait.size else None,
        "lateness_us_p99": float(np.percentile(late, 99)) if late.size else None,
        "lateness_us_max": float(late.max()) if late.size else None,
        "machine_latency_us": ({k: machine.get(k) for k in ("min_us", "avg_us", "max_us")}
                               if machine.get("available", True) and "max_us" in machine else machine),
        "realtime": summary.get("realtime"),
    }


def main(argv: list[str] | None = None) -> int:
    from protocol.robot import load_robot

    p = _Parser(prog="python -m controller.commands.rig_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--plant", choices=("dynamic", "static"), default="dynamic")
    p.add_argument("--compare", action="store_true", help="as many runs with the plant computed after the TPDOs")
    p.add_argument("--log-dir", default=os.path.join("logs", "rig-bench"))
    p.add_argument("--json", action="store_true")
    try:
        a = p.parse_args(argv)
        if a.runs < 1 or not a.seconds > 0 or not 0 < a.rate <= 1000:
            raise InputError("rig_bench: --runs >= 1, --seconds > 0 and 0 < --rate <= 1000")
        robot = load_robot()
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    runs = []
    for deferred in (True, False) if a.compare else (True,):
        for k in range(a.runs):
            rid = f"{'deferred' if deferred else 'after-tpdo'}-{k + 1}"
            r = one_run(robot, a.seconds, a.rate, a.plant, a.log_dir, rid, deferred)
            runs.append(r)
            if not a.json:
                t = r["t_cycle_us"] or {}
                print(f"{rid}: {r['stop_reason']}, {r['cycles']} cycles, {r['overruns']} overruns; t_cycle p50 "
                      f"{t.get('p50', float('nan')):.0f} us, p99 {t.get('p99', float('nan')):.0f} us, max "
                      f"{t.get('max', float('nan')):.0f} us; TPDO wait p50 {r['t_wait_us_p50'] or float('nan'):.0f} us; "
                      f"lateness max {r['lateness_us_max'] or float('nan'):.0f} us (cyclictest beside it: max "
                      f"{(r['machine_latency_us'] or {}).get('max_us', float('nan'))} us); "
                      f"stages p50 {', '.join(f'{k} {v:.0f}' for k, v in r['stages_p50_us'].items())}", flush=True)
    load = os.getloadavg()
    out = {"runs": runs, "rate_hz": a.rate, "seconds": a.seconds, "plant": a.plant,
           "load_average": [round(v, 2) for v in load]}
    if a.json:
        print(json.dumps(out))
    else:
        print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    ok = all(r["stop_reason"] == "finished" and r["overruns"] == 0 for r in runs if not r["plant_after_tpdo"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
