"""Payload estimation and feed-forward in the loop: lockstep runs on the embedded rig, asserted on the
recorded cycles (cycles.csv), never on wall-clock time.

On the static plant (the rig's default: in equilibrium at every SYNC, no inertia) the plant is
swapped for one whose end-effector is 100 kg heavier than the controller's model.
"""

import csv
from pathlib import Path

import numpy as np
import pytest

from controller.commands.run import run_embedded
from controller.loop.runner import RunOptions
from protocol.robot import load_robot

ROBOT = load_robot()
HEAVY = ROBOT.mass + 100.0


def _heavier_static_plant(rig, adapter, ctl):
    from winch_emulator.plant import Plant

    rig.plant = Plant(ROBOT.with_overrides([f"effector.mass_kg={HEAVY}"]))
    rig.plant_state = None
    rig._settle()


def _run(tmp_path, run_id, hooks=None, **kw):
    base = dict(rate_hz=100.0, duration_s=10.0, paced=False, realtime=False, log_dir=str(tmp_path), run_id=run_id)
    base.update(kw)
    summary, ctl = run_embedded(ROBOT, RunOptions(**base), rig_hooks=hooks)
    with open(Path(summary["run_dir"]) / "cycles.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "1"]
    return summary, rows


def _col(rows, name):
    return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])


def test_a_platform_100_kg_heavier_than_the_model_static_plant(tmp_path):
    off, rows_off = _run(tmp_path, "off", _heavier_static_plant, mass_estimation=False)
    on, rows_on = _run(tmp_path, "on", _heavier_static_plant, mass_estimation=True)
    assert off["stop_reason"] == on["stop_reason"] == "finished"
    # today: the model's mass for ever, the platform ~120 mm low all along
    assert off["mass_estimate_kg"] is None
    assert np.nanmin(_col(rows_off, "tracking_error_mm")) > 100.0
    assert np.allclose(_col(rows_off, "mass_est_kg"), ROBOT.mass)
    # with the estimate: weighed at rest before the motion, used every cycle
    m = _col(rows_on, "mass_est_kg")
    assert abs(m[0] - HEAVY) < 2.0
    assert abs(on["mass_estimate_kg"]["final"] - HEAVY) < 2.0
    tr = _col(rows_on, "tracking_error_mm")
    # the static plant has no inertia (it moves without a net force while the path accelerates, which
    # no real platform does): the estimate errs there by m a / g; at rest and cruising it is right
    assert np.nanmax(tr) < 0.15 * np.nanmin(_col(rows_off, "tracking_error_mm"))
    assert np.sqrt(np.nanmean(tr ** 2)) < 10.0
