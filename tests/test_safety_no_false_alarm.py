"""No false alarms: the thesis path and the sweep with 5 % TPDO loss, a 300 N gust for 2 s, and +50 kg
ramped in over 1 s run to "finished" with ``faults: []`` (lockstep, embedded rig).

The plant is the command line's default (``default_plant_kind()``: the dynamic MoorDyn plant when this
build has it, else the static twin; the run records which). The thesis path runs whole (27 s); the
sweep (928 s, about 15 minutes of lockstep) runs whole once with two gusts and the payload, and is cut
at 30 s (``finished`` at --duration) with every scenario; ``python tests/test_safety_no_false_alarm.py``
gives the table of docs/figures.md (safety supervision).
With TPDOs lost the lockstep loop waits 50 ms for the missing one instead of 0.5 s (the in-process
emulator answers within a millisecond; a TPDO not there by then is lost).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from test_safety_rig import col, rows_of, run_scenario  # noqa: E402

from controller.loop.estimator import SOURCE_REJECTED  # noqa: E402

from protocol.robot import load_robot  # noqa: E402
from winch_emulator.rig import default_plant_kind  # noqa: E402

PLANT = default_plant_kind(load_robot())
SCENARIOS = ("tpdo_loss", "gust", "payload_50kg")


def no_false_alarm(tmp, name, trajectory, duration_s=None, plant=PLANT):
    wait = 0.05 if name == "tpdo_loss" else 0.5
    s, _ = run_scenario(tmp, name, run_id=f"{name}-{trajectory}", plant=plant, duration_s=duration_s,
                        trajectory=trajectory, tpdo_wait_lockstep_s=wait,
                        # as `cablebot run` runs by default: inertial feed-forward, the payload estimator
                        # and the active damping on
                        feedforward=True, mass_estimation=True, damping=True)
    return s


@pytest.mark.slow
@pytest.mark.parametrize("name", SCENARIOS)
def test_thesis_path_runs_to_the_end_without_a_fault(tmp_path, name):
    s = no_false_alarm(tmp_path, name, "thesis")
    assert s["stop_reason"] == "finished" and s["faults"] == [], s["faults"]
    assert s["safety"]["targets_clamped_cycles"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("name", SCENARIOS)
def test_sweep_runs_without_a_fault(tmp_path, name):
    s = no_false_alarm(tmp_path, name, "sweep", duration_s=30.0)
    assert s["stop_reason"] == "finished" and s["faults"] == [], s["faults"]
    assert s["safety"]["targets_clamped_cycles"] == 0


@pytest.mark.slow
def test_the_whole_sweep_with_gusts_and_a_payload_runs_without_a_fault(tmp_path):
    """The whole sweep (928 s of emulated time through the four far corners, ~15 minutes of lockstep)
    with a 300 N gust, 50 kg loaded, and a second gust mid-sweep with the payload aboard
    (safety_scenarios/sweep_disturbed.toml): before the estimator's validation gate a gust or the
    payload alone stopped it on a false `estimator` fault after 62-246 s (the ropes' waves in the tower
    tensions taken for the pose). The gate must have worked in it. (One run with the three events
    instead of one run each: CI's 90 minutes hold one whole sweep beside the vcan suite.)"""
    name = "sweep_disturbed"
    s = no_false_alarm(tmp_path, name, "sweep")
    assert s["stop_reason"] == "finished" and s["faults"] == [], s["faults"]
    assert s["safety"]["targets_clamped_cycles"] == 0
    assert s["innovation_rejects"] > 0
    # the rejected cycles are in the records, measured from the lengths alone (but for one whose
    # lengths-only FPK did not converge either: measured 950 of 951 with TPDO loss)
    source = col(rows_of(tmp_path / f"{name}-sweep"), "estimate_source")
    n_rejected = int(np.sum(source == SOURCE_REJECTED))
    assert 0.99 * s["innovation_rejects"] <= n_rejected <= s["innovation_rejects"]


if __name__ == "__main__":
    # python tests/test_safety_no_false_alarm.py OUT_DIR [SWEEP_S_WITH_TPDO_LOSS]: the table of docs/figures.md
    # (the whole sweep; with TPDO loss, whose lockstep waits make it long, cut at that many s, 0: whole)
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "logs/safety-nfa")
    cut = float(sys.argv[2]) if len(sys.argv) > 2 else 300.0  # (0: the whole sweep)
    for traj in ("thesis", "sweep"):
        for name in SCENARIOS:
            d = cut if (traj == "sweep" and name == "tpdo_loss" and cut > 0) else None
            s = no_false_alarm(out, name, traj, duration_s=d)
            te = s["tracking_error_mm"]
            print(f"| {traj}{'' if d is None else f' (first {d:g} s)'} | {name} | {s.get('plant')} | {s['stop_reason']} | "
                  f"{s['faults']} | {s['cycles']} | {te['rms']:.2f} / {te['max']:.1f} | {s['pose_error_mm']['max']:.1f} | "
                  f"{s['safety']['targets_clamped_cycles']} | {s['innovation_rejects']} |", flush=True)
