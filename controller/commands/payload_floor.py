"""`python -m controller.commands.payload_floor [--mass-kg KG] [--ramp-s S] [--at-s S] [--seconds S]
[--rate HZ] [--rope-scale F] [--paced] [--log-dir DIR] [--figure PNG] [--json]`: what a payload's arrival leaves
to the ropes' dynamics, measured against an oracle.

A payload ramped onto the platform during the motion (default +100 kg over 1 s at 6 s on the thesis
path, the embedded rig's dynamic plant, lockstep; ``--paced``: in real time) is run in these
arrangements, each a run folder:

- ``estimate``: ``cablebot run``'s defaults (feed-forward, the payload estimator, the dampers);
- ``oracle``: the same, but the wrench (the allocation and the IPK) is told the plant's true mass at
  every SYNC (``ControlCycle.known_mass_kg``, set from the rig's truth: no estimator lag, no low-pass).
  The estimator runs on and its estimate is recorded. No controller that computes quasi-static
  lengths for the mass it knows can do better than this: what is left is the ringing of the platform
  and its ropes, which the payload's own force excites before any change of the lengths reaches the
  platform through the ropes;
- ``estimate`` and ``oracle`` with ropes ``--rope-scale`` times as dense (default 0.1, the robot's and
  the plant's alike): whether the floor is the ropes';
- ``on from the start``: the payload on the platform before the motion (no arrival), the path's own
  error at the same instants.

For each it reports, from the run folder's cycles.csv, timed from the end of the ramp (the first cycle
the plant's mass reaches its final value): the tracking error's peak, its largest value in each 1 s
window after, the instant from which it stays under 1, 2 and 5 mm to the run's end (null if it does
not), its rms and max from 3 s after; the mass estimate's largest error from 2 s after and the
instant from which it stays within 2 kg. ``--figure`` draws the tracking error and the mass error
against that time (matplotlib, Agg).

Exit codes: 0 every run finished; 1 a run ended otherwise (a fault); 2 bad input.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import InputError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        raise InputError(f"payload_floor: {message}")


@dataclass(frozen=True)
class Arrangement:
    """One run of the study: its name, whether the wrench is told the true mass, the ropes' density
    scale (robot and plant), and whether the payload is on from the start instead of arriving."""

    name: str
    oracle: bool
    rope_scale: float = 1.0
    from_start: bool = False


def arrangements(rope_scale: float) -> list[Arrangement]:
    """The study's runs, in the order of its table."""
    return [Arrangement("estimate", False), Arrangement("oracle", True),
            Arrangement(f"estimate, ropes x{rope_scale:g}", False, rope_scale),
            Arrangement(f"oracle, ropes x{rope_scale:g}", True, rope_scale),
            Arrangement("on from the start", False, from_start=True)]


def _column(rows: list[dict], name: str) -> np.ndarray:
    return np.array([float(r[name]) if r.get(name, "") != "" else math.nan for r in rows])


def _stays_below(t: np.ndarray, x: np.ndarray, limit: float, t0: float) -> float | None:
    """Seconds after ``t0`` from which ``x`` stays below ``limit`` to the end (None: not by the end).
    A cycle without a value (NaN: no truth recorded for it, e.g. a paced rig late once) counts as neither."""
    after = t >= t0
    bad = np.nonzero(after & (x >= limit))[0]
    if len(bad) == 0:
        return 0.0
    if bad[-1] == len(t) - 1:
        return None
    return float(t[bad[-1] + 1] - t0)


def figures(rows: list[dict], ramp_end_s: float | None) -> dict[str, Any]:
    """The study's figures of one run's phase-1 rows (module docstring); ``ramp_end_s`` (s from the
    motion's start) for a run without an arrival (its reference instant)."""
    t = _column(rows, "t_s")
    t = t - t[0]
    tr = _column(rows, "tracking_error_mm")
    m, mt = _column(rows, "mass_est_kg"), _column(rows, "mass_true_kg")
    if ramp_end_s is None:
        ramp_end_s = float(t[int(np.nonzero(mt >= np.nanmax(mt) - 1e-6)[0][0])])
    end = ramp_end_s
    dm = np.abs(m - mt)
    late3, late2 = t >= end + 3.0, t >= end + 2.0
    windows = []
    k = 0
    while end + k + 1.0 <= t[-1] + 1e-9:
        w = (t >= end + k) & (t < end + k + 1.0)
        windows.append(round(float(np.nanmax(tr[w])), 2))
        k += 1

    def r(v: float | None, nd: int = 2) -> float | None:
        return None if v is None else round(float(v), nd)

    return {
        "ramp_end_s": round(end, 3),
        "peak_mm": r(np.nanmax(tr[t >= end - 1.5])),
        "window_max_mm": windows,
        "under_mm_after_s": {str(lim): r(_stays_below(t, tr, lim, end)) for lim in (1.0, 2.0, 5.0)},
        "rms_mm_from_3s": r(np.sqrt(np.nanmean(tr[late3] ** 2))),
        "max_mm_from_3s": r(np.nanmax(tr[late3])),
        "mass_err_max_kg_from_2s": r(np.nanmax(dm[late2])),
        "mass_within_2kg_after_s": r(_stays_below(t, dm, 2.0, end)),
    }


def run_one(base: Any, arr: Arrangement, mass_kg: float, ramp_s: float, at_s: float, seconds: float,
            rate_hz: float, log_dir: str, run_id: str, paced: bool = False) -> tuple[dict[str, Any], list[dict]]:
    """One arrangement on the embedded rig (dynamic plant; lockstep, or in real time with ``paced``):
    (run.json's summary, phase-1 rows)."""
    from controller.commands.run import run_embedded
    from controller.loop.runner import RunOptions
    from winch_emulator.scenario import parse_scenario

    robot = base
    if arr.rope_scale != 1.0:
        robot = base.with_overrides([f"cable.density_kg_m3={base.raw['cable']['density_kg_m3'] * arr.rope_scale!r}"])
    plant_robot, scenario = None, None
    if arr.from_start:
        plant_robot = robot.with_overrides([f"effector.mass_kg={robot.mass + mass_kg!r}"])
    else:
        text = f'[[event]]\nat_s = {at_s!r}\nkind = "payload"\nmass_kg = {mass_kg!r}\nramp_s = {ramp_s!r}\n'
        scenario = parse_scenario(text, robot, source="payload_floor")

    def oracle(rig, adapter, ctl) -> None:
        # The plant's mass at each SYNC (the instant the TPDOs sample), given to the wrench before the
        # cycle computes (the rig answers a SYNC before the loop reads its TPDOs; paced, the emulator's
        # thread sets one float that the loop's thread reads).
        sync = rig.sync
        cycle = ctl.cycle

        def sync_and_tell() -> None:
            sync()
            tn = rig.truth_now
            m = getattr(tn, "mass_kg", None)
            if m is not None:
                cycle.known_mass_kg = float(m)

        rig.sync = sync_and_tell

    opts = RunOptions(rate_hz=rate_hz, duration_s=seconds, paced=paced, realtime=False, log_dir=log_dir,
                      run_id=run_id, feedforward=True, mass_estimation=True, damping=True)
    summary, _ = run_embedded(robot, opts, rig_hooks=oracle if arr.oracle else None, plant="dynamic",
                              plant_robot=plant_robot, scenario=scenario)
    with open(Path(summary["run_dir"]) / "cycles.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "1"]
    return summary, rows


def draw(results: list[dict[str, Any]], series: list[tuple[np.ndarray, np.ndarray, np.ndarray]], path: str) -> None:
    """Tracking error (log) and mass error against the time from the ramp's end, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for res, (t, tr, dm) in zip(results, series):
        a1.semilogy(t, np.maximum(tr, 1e-3), lw=0.9, label=res["arrangement"])
        a2.plot(t, dm, lw=0.9, label=res["arrangement"])
    for a, lim in ((a1, 1.0), (a2, 2.0)):
        a.axvline(0.0, color="k", lw=0.6)
        a.axhline(lim, color="k", ls=":", lw=0.8)
        a.grid(True, which="both", alpha=0.3)
    a1.axvline(3.0, color="r", ls=":", lw=0.8)
    a2.axvline(2.0, color="r", ls=":", lw=0.8)
    a2.axhline(-2.0, color="k", ls=":", lw=0.8)
    a1.set_ylim(0.05, 500.0)
    a1.set_ylabel("tracking error, mm")
    a2.set_ylabel("mass estimate - truth, kg")
    a2.set_ylim(-15.0, 15.0)
    a2.set_xlabel("time from the end of the payload's ramp, s")
    a1.legend(fontsize=8, loc="upper right")
    a1.set_title("payload arrival: the controller's estimate against an oracle mass (targets dotted)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from protocol.robot import load_robot

    p = _Parser(prog="python -m controller.commands.payload_floor", description=__doc__.splitlines()[0])
    p.add_argument("--robot", metavar="FILE", help="robot description (default: the thesis robot)")
    p.add_argument("--mass-kg", type=float, default=100.0, help="payload, kg (default 100)")
    p.add_argument("--ramp-s", type=float, default=1.0, help="its ramp, s (default 1)")
    p.add_argument("--at-s", type=float, default=6.0, help="its start after OPERATION ENABLED, s (default 6)")
    p.add_argument("--seconds", type=float, default=20.0, help="each run's duration, s (default 20)")
    p.add_argument("--rate", type=float, default=100.0, help="cycle rate, Hz (default 100)")
    p.add_argument("--rope-scale", type=float, default=0.1, help="the light ropes' density scale (default 0.1)")
    p.add_argument("--paced", action="store_true", help="run in real time (default: lockstep)")
    p.add_argument("--log-dir", default="logs/payload_floor", help="parent of the run folders")
    p.add_argument("--figure", metavar="PNG", help="write the figure there")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    try:
        a = p.parse_args(argv)
        for name in ("mass_kg", "ramp_s", "seconds", "rate", "rope_scale"):
            v = getattr(a, name)
            if not (math.isfinite(v) and v > 0.0):
                raise InputError(f"payload_floor: --{name.replace('_', '-')} must be a positive number, got {v}")
        if not (math.isfinite(a.at_s) and a.at_s >= 0.0):
            raise InputError(f"payload_floor: --at-s must be >= 0, got {a.at_s}")
        if a.at_s + a.ramp_s + 3.0 >= a.seconds:
            raise InputError("payload_floor: --seconds must last beyond 3 s after the ramp's end")
        robot = load_robot(a.robot) if a.robot else load_robot()
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    results, series = [], []
    end_ref = None
    code = 0
    for k, arr in enumerate(arrangements(a.rope_scale)):
        try:
            summary, rows = run_one(robot, arr, a.mass_kg, a.ramp_s, a.at_s, a.seconds, a.rate, a.log_dir,
                                    f"payload_floor_{k}", a.paced)
        except InputError as exc:  # e.g. a rate the loop does not take, a scenario the robot rejects
            print(f"error: {exc}", file=sys.stderr)
            return 2
        fig = figures(rows, end_ref if arr.from_start else None)
        if not arr.from_start and end_ref is None:
            end_ref = fig["ramp_end_s"]
        res = {"arrangement": arr.name, "run_dir": summary["run_dir"], "stop_reason": summary["stop_reason"], **fig}
        results.append(res)
        t = _column(rows, "t_s")
        series.append((t - t[0] - fig["ramp_end_s"], _column(rows, "tracking_error_mm"),
                       _column(rows, "mass_est_kg") - _column(rows, "mass_true_kg")))
        if summary["stop_reason"] != "finished":
            code = 1
        if not a.json:
            u = fig["under_mm_after_s"]
            print(f"{arr.name:>26}: {res['stop_reason']}, peak {fig['peak_mm']} mm, under 1/2/5 mm from "
                  f"{u['1.0']}/{u['2.0']}/{u['5.0']} s, from 3 s rms/max {fig['rms_mm_from_3s']}/"
                  f"{fig['max_mm_from_3s']} mm, mass from 2 s within {fig['mass_err_max_kg_from_2s']} kg, "
                  f"within 2 kg from {fig['mass_within_2kg_after_s']} s", flush=True)
    if a.figure:
        draw(results, series, a.figure)
    if a.json:
        print(json.dumps({"payload_kg": a.mass_kg, "ramp_s": a.ramp_s, "at_s": a.at_s, "rate_hz": a.rate,
                          "paced": a.paced,
                          "runs": results}, indent=1))
    return code


if __name__ == "__main__":
    sys.exit(main())
