"""The embedded rig computes each period's plant motion at the next SYNC (before the TPDOs) instead of
right after the TPDOs (winch_emulator.node.CanAdapter, ``defer_advance``), so that the loop computes
while the emulator waits, not alongside it. The physics must not change: a lockstep run records the
same plant, the same readings and the same commands either way."""

import csv
from pathlib import Path

import numpy as np

from controller.commands.run import run_embedded
from controller.loop.runner import RunOptions
from protocol.robot import load_robot

ROBOT = load_robot()
SAME = ("true_x", "true_y", "true_z", "mass_est_kg", "est_x", "est_z", "tension_meas_1", "tension_meas_4",
        "length_meas_2", "length_cmd_3", "state_1", "phase")


def _run(tmp_path, run_id, defer):
    def hook(rig, adapter, ctl):
        assert adapter.defer_advance  # (the embedded rig's arrangement)
        adapter.defer_advance = defer

    opts = RunOptions(rate_hz=100.0, duration_s=4.0, paced=False, realtime=False, log_dir=str(tmp_path),
                      run_id=run_id, feedforward=True, mass_estimation=True)
    summary, _ = run_embedded(ROBOT, opts, rig_hooks=hook, plant="dynamic")
    with open(Path(summary["run_dir"]) / "cycles.csv") as f:
        rows = list(csv.DictReader(f))
    return summary, {c: np.array([float(r[c]) if r[c] != "" else np.nan for r in rows]) for c in SAME}


def test_deferring_the_plant_to_the_next_sync_changes_no_figure(tmp_path):
    a, ra = _run(tmp_path, "deferred", True)
    b, rb = _run(tmp_path, "after-tpdo", False)
    assert a["stop_reason"] == b["stop_reason"] == "finished" and a["cycles"] == b["cycles"]
    assert a["faults"] == b["faults"] == []
    moving = np.nanmax(np.abs(np.diff(ra["true_x"]))) > 0 or np.nanmax(np.abs(np.diff(ra["true_z"]))) > 0
    assert moving
    for c in SAME:
        assert np.array_equal(ra[c], rb[c], equal_nan=True), c
