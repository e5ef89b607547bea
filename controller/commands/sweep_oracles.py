"""`cablebot study sweep-oracles [--oracle none|mass|pose|both ...] [--duration S] [--weighing estimator|rope-modes]
[--tabulate] [--out DIR]`: the harvesting sweep's tracking region by region, with the controller told the plant's truth.

Each oracle (controller/offline/oracles.py) is one run of ``cablebot run --trajectory sweep``'s defaults
on the embedded rig in lockstep (the description's plant, dynamic by default; feed-forward, the payload
estimator and the dampers on; 100 Hz; the whole sweep unless ``--duration``): ``none`` as it is,
``mass`` with the estimator's and the wrench's mass the plant's, ``pose`` with the estimate's pose and
velocity the plant's, ``both``. Default: all four, one after the other (24-27 minutes each for the
whole sweep on a 2-core VM). ``--weighing`` is ``cablebot run --weighing`` in every run (the mass
oracle overrides either). The run folders go to ``DIR/sweep_oracles_runs/ORACLE/`` (replaced when
run again); the table of every oracle whose run folder is there (those run now and any run before into
the same DIR; ``--tabulate`` runs nothing and tabulates those), one row per oracle and region of the
pond (controller/offline/sweep_regions.py: a 3 x 3 grid, NW .. SE, and "all"), goes to
``DIR/sweep_oracles.csv`` and the figure to ``DIR/sweep_oracles.png``.

This is a command-line composition: it alone wires the emulator's truth (the runner's truth callable
of the embedded rig) to the controller's oracle hook.

Exit codes: 0 every run finished; 1 a run ended otherwise (a fault); 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocol.errors import InputError

from controller.offline.oracles import ORACLES, TruthOracle

RUNS = "sweep_oracles_runs"


@dataclass
class OracleRun:
    """One run's summary (run.json's), its oracle (its counts) and the controller (its last cycle's state)."""

    summary: dict[str, Any]
    oracle: TruthOracle
    controller: Any


def run_oracle(robot: Any, oracle: str, log_dir: Path, duration_s: float | None = None,
               plant_robot: Any = None, plant: str | None = None, trajectory: str = "sweep",
               weighing: str = "estimator") -> OracleRun:
    """One run of ``trajectory`` (default the sweep) with ``oracle`` (lockstep, `cablebot run`'s defaults,
    the wrench's mass from ``weighing``: `cablebot run --weighing`) into ``log_dir/oracle``."""
    from controller.commands.run import run_embedded
    from controller.loop.runner import RunOptions, check_options
    from winch_emulator.rig import default_plant_kind

    plant_robot = robot if plant_robot is None else plant_robot
    plant = plant or default_plant_kind(plant_robot)
    folder = log_dir / oracle
    if folder.exists():
        shutil.rmtree(folder)
    opts = RunOptions(rate_hz=100.0, duration_s=duration_s, trajectory=trajectory, method="consistent",
                      log_dir=str(log_dir), paced=False, realtime=False, run_id=oracle,
                      feedforward=True, mass_estimation=True, damping=True, weighing=weighing,
                      command=f"cablebot study sweep-oracles --oracle {oracle}"
                              + (f" --duration {duration_s:g}" if duration_s is not None else "")
                              + (f" --weighing {weighing}" if weighing != "estimator" else ""))
    opts.extra["oracle"] = oracle
    check_options(robot, opts)
    told: dict[str, TruthOracle] = {}

    def hook(rig: Any, adapter: Any, ctl: Any) -> None:
        # The truth of this very SYNC, as the runner records it (None when the rig's is another SYNC's).
        def truth() -> Any:
            io = getattr(ctl, "io", None)
            return None if io is None else ctl.truth(io.syncs_sent)

        o = TruthOracle(oracle, truth)
        ctl.cycle.oracle = o
        told["o"] = o

    summary, ctl = run_embedded(robot, opts, rig_hooks=hook, plant_robot=plant_robot, plant=plant)
    counts = told["o"].summary()
    keep = {k: summary.get(k) for k in ("run_dir", "cycles", "stop_reason", "tracking_error_mm", "pose_error_mm",
                                        "mass_estimate_kg", "mass_true_kg", "load_cell_rejects",
                                        "innovation_rejects", "innovation_releases", "faults", "plant",
                                        "trajectory_s", "weighing")}
    (folder / "oracle.json").write_text(json.dumps({**counts, "summary": keep}, indent=1, default=str) + "\n")
    return OracleRun(summary, told["o"], ctl)


def tabulate(robot: Any, out: Path) -> dict[str, Any]:
    """The table and the figure of every oracle's run folder in ``out``: {oracle: {rows, series, ...}}."""
    from controller.offline.sweep_regions import draw, load_cycles, region_rows, window_series, write_rows

    ws = robot.section("workspace")
    runs: dict[str, dict[str, Any]] = {}
    for oracle in ORACLES:
        folder = out / RUNS / oracle
        if not (folder / "cycles.csv").is_file() or not (folder / "oracle.json").is_file():
            continue
        cyc = load_cycles(folder)
        info = json.loads((folder / "oracle.json").read_text())
        runs[oracle] = {"rows": region_rows(cyc, ws["x_m"], ws["y_m"], oracle), "series": window_series(cyc),
                        "run_dir": str(folder), "told": info.get("told"), "missed": info.get("missed"),
                        "stop_reason": (info.get("summary") or {}).get("stop_reason")}
    if not runs:
        raise InputError(f"--tabulate: no oracle run folder in {out / RUNS}")
    write_rows(out / "sweep_oracles.csv", [r for v in runs.values() for r in v["rows"]])
    draw(runs, out / "sweep_oracles.png", "the sweep's tracking error per region of the pond, by oracle")
    return runs


def run(args: argparse.Namespace) -> int:
    from controller.cli import load_robot_from_args, print_json

    oracles = args.oracle or ([] if args.tabulate else list(ORACLES))
    if args.tabulate and args.oracle:
        raise InputError("--tabulate runs nothing: give it without --oracle")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0.0):
        raise InputError(f"--duration {args.duration}: must be a positive number of seconds")
    robot = load_robot_from_args(args)
    out = Path(args.out)
    (out / RUNS).mkdir(parents=True, exist_ok=True)
    code = 0
    ran = {}
    for oracle in oracles:
        res = run_oracle(robot, oracle, out / RUNS, duration_s=args.duration, weighing=args.weighing)
        summary, counts = res.summary, res.oracle.summary()
        ran[oracle] = summary["stop_reason"]
        if summary["stop_reason"] != "finished":
            code = 1
        if not args.json:
            tr = summary["tracking_error_mm"]
            sys.stdout.write(f"{oracle}: {summary['stop_reason']}, {summary['cycles']} cycles, tracking rms "
                             f"{tr['rms']:.2f} mm, max {tr['max']:.2f} mm; truth told {counts['told']}, "
                             f"missed {counts['missed']}\n")
            sys.stdout.flush()
    runs = tabulate(robot, out)
    if args.json:
        print_json({"csv": str(out / "sweep_oracles.csv"), "png": str(out / "sweep_oracles.png"),
                    "ran": ran, "oracles": {k: {kk: v[kk] for kk in ("rows", "run_dir", "told", "missed",
                                                                       "stop_reason")} for k, v in runs.items()}})
    else:
        sys.stdout.write(table_text(runs) + f"\n{out / 'sweep_oracles.csv'}, {out / 'sweep_oracles.png'}\n")
    return code


def table_text(runs: dict[str, dict[str, Any]]) -> str:
    """The tracking error per region (rows) and oracle (columns): rms / max mm."""
    from controller.offline.sweep_regions import REGIONS

    names = list(runs)
    lines = ["region  " + "".join(f"{n:>18}" for n in names) + "   (tracking rms / max, mm)"]
    for reg in REGIONS + ("all",):
        cells = []
        for n in names:
            row = next(r for r in runs[n]["rows"] if r["region"] == reg)
            cells.append(f"{row['tracking_rms_mm']:8.2f} /{row['tracking_max_mm']:7.2f}"
                         if row["cycles"] else f"{'-':>17}")
        lines.append(f"{reg:<8}" + "".join(f"{c:>18}" for c in cells))
    return "\n".join(lines)
