"""Payload estimation and feed-forward in the loop: lockstep runs on the embedded rig, asserted on the
recorded cycles (cycles.csv), never on wall-clock time.

On the static plant (in equilibrium at every SYNC, no inertia) the robot's description (the rig's,
``plant_robot``) has an end-effector 100 kg heavier than the controller's model; the robot rests at
the start pose, on the longer cables that the heavier platform needs there.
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


def _run(tmp_path, run_id, **kw):
    base = dict(rate_hz=100.0, duration_s=10.0, paced=False, realtime=False, log_dir=str(tmp_path), run_id=run_id)
    base.update(kw)
    heavy = ROBOT.with_overrides([f"effector.mass_kg={HEAVY}"])
    summary, ctl = run_embedded(ROBOT, RunOptions(**base), plant="static", plant_robot=heavy)
    with open(Path(summary["run_dir"]) / "cycles.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "1"]
    return summary, rows


def _col(rows, name):
    return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])


@pytest.mark.slow
def test_a_platform_100_kg_heavier_than_the_model_static_plant(tmp_path):
    off, rows_off = _run(tmp_path, "off", mass_estimation=False)
    on, rows_on = _run(tmp_path, "on", mass_estimation=True)
    assert off["stop_reason"] == on["stop_reason"] == "finished"
    # today: the model's mass for ever, the platform low by tens of mm as soon as it moves
    assert off["mass_estimate_kg"] is None
    assert np.nanmax(_col(rows_off, "tracking_error_mm")) > 15.0
    assert np.allclose(_col(rows_off, "mass_est_kg"), ROBOT.mass)
    # with the estimate: weighed at rest before the motion, used every cycle
    m = _col(rows_on, "mass_est_kg")
    assert abs(m[0] - HEAVY) < 2.0
    assert abs(on["mass_estimate_kg"]["final"] - HEAVY) < 5.0  # (accelerating on the static plant: see below)
    tr = _col(rows_on, "tracking_error_mm")
    # the static plant has no inertia (it moves without a net force while the path accelerates, which
    # no real platform does): the estimate errs there by m a / g; at rest and cruising it is right
    assert np.nanmax(tr) < 0.5 * np.nanmax(_col(rows_off, "tracking_error_mm"))
    assert np.sqrt(np.nanmean(tr ** 2)) < 5.0


# ---- the dynamic plant (MoorDyn, 20 segments, 2 % damping: the plant's defaults) ----------------------
# Each run below is the thesis path's first 16 s (the vertical leg up, whose acceleration rings the
# 0.81 Hz vertical mode, and 9 s of the horizontal leg) at 100 Hz in lockstep.

def _dyn(tmp_path, run_id, robot=ROBOT, plant_robot=None, hooks=None, scenario=None, duration=16.0, **kw):
    base = dict(rate_hz=100.0, duration_s=duration, paced=False, realtime=False, log_dir=str(tmp_path),
                run_id=run_id, feedforward=True, mass_estimation=True, damping=True,
                post_fault_limit_s=1.0)  # (what the platform does after a fault: tests/test_post_fault.py)
    base.update(kw)
    summary, ctl = run_embedded(robot, RunOptions(**base), rig_hooks=hooks, plant="dynamic",
                                plant_robot=plant_robot, scenario=scenario)
    with open(Path(summary["run_dir"]) / "cycles.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "1"]
    return summary, rows


def _rms(a):
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a * a)))


@pytest.mark.slow
def test_dynamic_plant_feedforward_and_mass_estimation_track_within_1_mm_rms(tmp_path):
    on, rows_on = _dyn(tmp_path, "on")
    off, rows_off = _dyn(tmp_path, "off", feedforward=False, mass_estimation=False, damping=False)
    assert on["stop_reason"] == off["stop_reason"] == "finished" and on["plant"] == "dynamic"
    tr_on, tr_off = _col(rows_on, "tracking_error_mm"), _col(rows_off, "tracking_error_mm")
    assert _rms(tr_on) <= 1.0 and np.nanmax(tr_on) <= 3.0
    # without the inertial term the same jerk-limited path rings the vertical mode
    assert _rms(tr_off) > 2.0 * _rms(tr_on)
    m = _col(rows_on, "mass_est_kg")
    assert np.nanmax(np.abs(m - ROBOT.mass)) < 8.0  # the estimate stays near the true (= model) mass


@pytest.mark.slow
def test_the_estimator_can_take_the_ropes_vertical_inertia_off_the_load_cells(tmp_path):
    # payload.tension_inertia_N_s2_m (off by default): the thesis path's vertical legs accelerate the
    # 560 kg of rope too, which the tower tensions carry and the quasi-static catenaries do not explain.
    kz = ROBOT.with_overrides(["payload.tension_inertia_N_s2_m=450"])
    on, rows_on = _dyn(tmp_path, "kz", robot=kz, plant_robot=ROBOT, duration=None)
    off, rows_off = _dyn(tmp_path, "nokz", duration=None)
    assert on["stop_reason"] == off["stop_reason"] == "finished"
    pe_on, pe_off = _col(rows_on, "pose_error_mm"), _col(rows_off, "pose_error_mm")
    # measured 0.60 / 1.54 mm rms / max with it, 2.05 / 6.27 without
    assert _rms(pe_on) <= 1.0 and np.nanmax(pe_on) <= 3.0
    assert np.nanmax(pe_off) > 2.0 * np.nanmax(pe_on) and _rms(pe_off) > 2.0 * _rms(pe_on)
    m_on, m_off = _col(rows_on, "mass_est_kg"), _col(rows_off, "mass_est_kg")
    assert np.nanmax(np.abs(m_on - ROBOT.mass)) < 3.5 < np.nanmax(np.abs(m_off - ROBOT.mass))
    tr = _col(rows_on, "tracking_error_mm")
    assert _rms(tr) <= 1.0 and np.nanmax(tr) <= 3.0


@pytest.mark.slow
def test_dynamic_plant_a_100_kg_payload_ramped_in_during_the_motion(tmp_path):
    from winch_emulator.scenario import load_scenario

    path = tmp_path / "payload.toml"
    path.write_text('[[event]]\nat_s = 6.0\nkind = "payload"\nmass_kg = 100.0\nramp_s = 1.0\n')
    scen = load_scenario(str(path), ROBOT)
    on, rows_on = _dyn(tmp_path, "pon", scenario=scen)
    off, rows_off = _dyn(tmp_path, "poff", scenario=scen, mass_estimation=False)
    mt, m = _col(rows_on, "mass_true_kg"), _col(rows_on, "mass_est_kg")
    t = _col(rows_on, "t_s")
    t = t - t[0]
    end = t[int(np.nonzero(mt >= np.nanmax(mt) - 1e-6)[0][0])]
    assert abs(np.nanmax(mt) - (ROBOT.mass + 100.0)) < 1e-6
    late = t >= end + 2.0
    # weighed: within 10 kg of the truth from 2 s after the ramp on (the platform rings on its 2 %
    # damped vertical mode, excited by the payload's own arrival, and the estimate with it)
    assert np.nanmax(np.abs(m[late] - mt[late])) < 10.0
    assert abs(np.nanmean(m[late]) - np.nanmean(mt[late])) < 2.0
    # the ~120 mm offset of the model's mass is gone; what is left is the ringing
    tr_on, tr_off = _col(rows_on, "tracking_error_mm"), _col(rows_off, "tracking_error_mm")
    late_off = _col(rows_off, "t_s") - _col(rows_off, "t_s")[0] >= end + 2.0
    assert np.nanmean(tr_off[late_off]) > 90.0
    assert np.nanmean(tr_on[late]) < 0.3 * np.nanmean(tr_off[late_off])


def test_dynamic_plant_one_load_cell_20_percent_high_is_rejected_and_the_mass_held(tmp_path):
    # drive 2's load cell reads 20 % high from the start (`--plant-set winch.2.load_cell_gain=1.2`)
    bad = ROBOT.with_overrides(["winch.2.load_cell_gain=1.2"], "--plant-set")
    on, rows = _dyn(tmp_path, "bad", plant_robot=bad)
    # The estimator rejects the cell and latches the load cells out; the safety supervision then
    # stops the run in control, run-wide ("estimator": no pose explains lengths and tensions).
    assert on["stop_reason"] == "fault", on["stop_reason"]
    f = on["faults"][0]
    assert f["kind"] == "estimator" and f["node"] is None and "load cells disagree" in f["reason"], f
    assert on["load_cell_rejects"] > 0
    m = _col(rows, "mass_est_kg")
    # Held at the model's: no wild mass. The cell 20 % high would weigh the platform tens of kg heavy
    # if it were believed; before the latch the estimate may move by what the first cycles' mean of the
    # consistency test lets through (0.9 g on one CPU, none on another: the FPK's convergence at its
    # cap on these inconsistent tensions is a threshold decision), far below the weighing's 0.5 kg.
    assert np.nanmax(np.abs(m - ROBOT.mass)) < 0.5
    assert np.nanmax(_col(rows, "tracking_error_mm")) <= 5.0


@pytest.mark.slow
def test_dynamic_plant_100_kg_heavier_than_the_model_from_the_start(tmp_path):
    """The robot is 100 kg heavier than its description: the estimator weighs it at rest, the encoder
    reference is set again for that mass (a heavier platform hangs on longer cables at the start
    pose), and the path is tracked as with the right description."""
    heavy = ROBOT.with_overrides([f"effector.mass_kg={HEAVY}"])
    on, rows_on = _dyn(tmp_path, "hon", plant_robot=heavy)
    off, rows_off = _dyn(tmp_path, "hoff", plant_robot=heavy, mass_estimation=False)
    m = _col(rows_on, "mass_est_kg")
    assert abs(m[0] - HEAVY) < 2.0 and abs(on["mass_estimate_kg"]["final"] - HEAVY) < 5.0
    tr_on, tr_off = _col(rows_on, "tracking_error_mm"), _col(rows_off, "tracking_error_mm")
    assert _rms(tr_on) <= 2.0 and np.nanmax(tr_on) <= 5.0
    assert np.nanmax(tr_off) > 20.0
    with open(Path(on["run_dir"]) / "events.jsonl") as f:
        weighed = [line for line in f if "mass estimated at rest" in line]
    assert len(weighed) >= 2  # weighed, reference set again, weighed again


@pytest.mark.slow
def test_the_payload_floor_an_oracle_mass_still_rings_on_the_heavy_ropes_and_not_on_light_ones(tmp_path):
    """The +100 kg ramp's floor (controller/commands/payload_floor.py): told the plant's true mass every
    cycle (no estimator lag, no low-pass), the wrench's quasi-static lengths still leave the platform
    and its ropes (which weigh twice the platform) ringing above the issue's 1 mm 3 s after the ramp;
    with ropes a tenth as dense the same oracle is under 1 mm within 3 s, and the estimate within 2 kg
    within 2 s: the floor is the ropes', not the estimator's."""
    from controller.commands.payload_floor import Arrangement, figures, run_one

    def one(arr, run_id):
        summary, rows = run_one(ROBOT, arr, 100.0, 1.0, 6.0, 16.0, 100.0, str(tmp_path), run_id)
        assert summary["stop_reason"] == "finished", (arr, summary["stop_reason"])
        return figures(rows, None)

    est = one(Arrangement("estimate", False), "floor_est")
    oracle = one(Arrangement("oracle", True), "floor_oracle")
    light = one(Arrangement("oracle, ropes x0.1", True, 0.1), "floor_light")
    assert abs(est["ramp_end_s"] - 7.0) < 0.05 and abs(oracle["ramp_end_s"] - 7.0) < 0.05
    # the oracle removes the estimate's lag (the drop while the payload arrives: 221 mm with the
    # estimate, 14 mm told the mass) ...
    assert oracle["peak_mm"] < 0.15 * est["peak_mm"]
    # ... but the ringing 3 s after the ramp stays above the target (measured 7.2 mm max from 3 s),
    assert oracle["max_mm_from_3s"] > 3.0
    assert oracle["under_mm_after_s"]["1.0"] is None or oracle["under_mm_after_s"]["1.0"] > 3.0
    # and the estimator, running beside it, swings with it (2.04 kg from 2 s after; 0.41 on light ropes)
    assert oracle["mass_err_max_kg_from_2s"] > 3.0 * light["mass_err_max_kg_from_2s"]
    # light ropes: the same oracle meets both of the payload targets
    assert light["under_mm_after_s"]["1.0"] is not None and light["under_mm_after_s"]["1.0"] <= 3.0
    assert light["max_mm_from_3s"] < 1.0
    assert light["mass_within_2kg_after_s"] is not None and light["mass_within_2kg_after_s"] <= 2.0


def test_the_payload_floor_study_rejects_bad_input(capsys, tmp_path):
    from controller.commands.payload_floor import main

    assert main(["--seconds", "8"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: payload_floor: --seconds") and "\n" not in err
    assert main(["--mass-kg", "nan"]) == 2
    assert "--mass-kg" in capsys.readouterr().err
    assert main(["--rate", "5000", "--log-dir", str(tmp_path)]) == 2  # the loop's own check, before any run
    assert "--rate" in capsys.readouterr().err and not any(tmp_path.iterdir())


def test_the_payload_floor_times_stay_under_to_the_end_and_skip_cycles_without_a_value():
    from controller.commands.payload_floor import _stays_below

    t = np.arange(10.0)
    x = np.array([9.0, 9.0, 3.0, 0.5, np.nan, 0.5, 2.0, 0.5, 0.5, 0.5])
    assert _stays_below(t, x, 1.0, 2.0) == 5.0     # from t = 7 on (the NaN at t = 4 is no evidence)
    assert _stays_below(t, x, 5.0, 0.0) == 2.0
    assert _stays_below(t, x, 10.0, 0.0) == 0.0
    x[-1] = 1.5
    assert _stays_below(t, x, 1.0, 2.0) is None    # above the limit at the run's end: not settled
