"""The sweep-oracles study (controller/offline/oracles.py, controller/commands/sweep_oracles.py): each
oracle really tells the controller the plant's truth, and only what it names.

A short stretch of the sweep's second lane at the pond's west end (x = -36 -> -33 m at y = -11,
z = 1.5: the grid's SW region, where the cables to the east towers are longest), started there, on the
embedded rig's dynamic plant in lockstep with `cablebot run`'s defaults, 1 s of motion: with the mass oracle the mass the estimator shows and the wrench's mass are the plant's in
every cycle while the pose estimate is the estimator's own (off the truth); with the pose oracle the
estimate's pose is the truth in every cycle (its error exactly 0) while the mass is the estimator's
own (off the truth). Without the oracles neither holds (the estimator's pose is mm off the truth, its
mass a fraction of a kg off there). The whole sweep's runs are the study's, not tests'. (Started at
rest in the far corner itself, (-36, -22, 1), the ropes' start transient swings cable 2's load cell
between 1.9 and 6.4 kN in the first 0.4 s, and a run may stop on a cable-break detection: not a place
for a test of something else.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.errors import InputError
from protocol.robot import load_robot

from controller.commands.sweep_oracles import run_oracle
from controller.offline.oracles import ORACLES, TruthOracle
from controller.offline.sweep_regions import REGIONS, load_cycles, region_index, region_rows

START = (-36.0, -11.0, 1.5)


@pytest.fixture(scope="module")
def west(tmp_path_factory):
    """The robot started at the lane's west end, and a waypoint file along the lane from there."""
    d = tmp_path_factory.mktemp("west")
    path = d / "west.csv"
    path.write_text(f"{START[0]},{START[1]},{START[2]}\n{START[0] + 3.0},{START[1]},{START[2]}\n")
    robot = load_robot().with_overrides([f"effector.start_pose_m=[{START[0]}, {START[1]}, {START[2]}]"])
    return robot, str(path), d


def _running(run_dir):
    c = load_cycles(run_dir)
    run = c["phase"] == 1
    return {k: v[run] for k, v in c.items()}


def _oracle_run(west, oracle):
    """1 s of the west lane's stretch with ``oracle``: the result and its running cycles (at least 90)."""
    robot, traj, d = west
    res = run_oracle(robot, oracle, d / "runs", duration_s=1.0, plant="dynamic", trajectory=traj)
    assert res.summary["stop_reason"] == "finished"
    c = _running(res.summary["run_dir"])
    assert len(c["t_s"]) >= 90
    return res, c


def test_the_mass_oracle_gives_the_estimator_and_the_wrench_the_plants_mass_and_leaves_the_pose(west):
    res, c = _oracle_run(west, "mass")
    assert res.oracle.told > len(c["t_s"]) and res.oracle.missed == 0
    # every cycle: the estimator's mass is the plant's (set, not estimated), and so the wrench's
    assert np.all(np.isfinite(c["mass_true_kg"]))
    assert np.max(np.abs(c["mass_est_kg"] - c["mass_true_kg"])) < 1e-9
    m_true = res.controller.mass_true_final
    assert res.controller.cycle.mass_used == pytest.approx(m_true, abs=1e-9)
    assert res.controller.cycle.known_mass_kg == pytest.approx(m_true, abs=1e-9)
    # the pose estimate is the estimator's own: off the truth by more than round-off (> 1 um)
    assert np.nanmax(c["pose_error_mm"]) > 1e-3


def test_the_pose_oracle_gives_the_cycle_the_plants_pose_and_leaves_the_mass(west):
    res, c = _oracle_run(west, "pose")
    assert res.oracle.missed == 0
    # every cycle: what the loop reads of the estimate is the plant's pose (the runner's pose error
    # is |truth - estimator.pose| of the same cycle)
    assert np.all(np.isfinite(c["pose_error_mm"]))
    assert np.max(c["pose_error_mm"]) == 0.0
    est = res.controller.cycle.estimator
    assert np.all(np.isfinite(est.velocity))
    # the mass is the estimator's own: it differs from the plant's (by more than a gram), and the
    # wrench is not told it
    assert np.max(np.abs(c["mass_est_kg"] - c["mass_true_kg"])) > 1e-3
    assert math.isnan(res.controller.cycle.known_mass_kg)


def test_an_oracle_without_truth_leaves_the_cycle_alone_and_counts_it():
    class Est:
        def __init__(self):
            self.pose = np.array([1.0, 2.0, 3.0])
            self.velocity = np.zeros(3)
            self.mass_estimate = 250.0

        def set_mass(self, m):
            self.mass_estimate = m

    class Cyc:
        known_mass_kg = math.nan
        estimator = Est()

    o = TruthOracle("both", lambda: None)
    cyc = Cyc()
    o.before_estimate(cyc)
    o.after_estimate(cyc)
    assert (o.told, o.missed) == (0, 1)
    assert cyc.estimator.pose.tolist() == [1.0, 2.0, 3.0] and math.isnan(cyc.known_mass_kg)
    with pytest.raises(ValueError):
        TruthOracle("mass and pose", lambda: None)
    assert ORACLES == ("none", "mass", "pose", "both")


def test_the_regions_are_a_3x3_grid_over_the_workspace_named_by_compass():
    xb, yb = (-40.45, 40.45), (-25.0, 25.0)
    pts = {"NW": (-36, 22), "N": (0, 22), "NE": (36, 22), "W": (-36, 0), "C": (0, 0), "E": (36, 0),
           "SW": (-36, -22), "S": (0, -11), "SE": (36, -11)}
    x = np.array([p[0] for p in pts.values()], dtype=float)
    y = np.array([p[1] for p in pts.values()], dtype=float)
    assert [REGIONS[i] for i in region_index(x, y, xb, yb)] == list(pts)
    # the box's own edges fall in the edge regions
    assert [REGIONS[i] for i in region_index(np.array([40.45, -40.45]), np.array([25.0, -25.0]), xb, yb)] == ["NE", "SW"]
    cyc = {"phase": np.array([1, 1, 1, 0.0]), "desired_x": np.array([0.0, 0.0, 36.0, 0.0]),
           "desired_y": np.array([0.0, 0.0, 22.0, 0.0]), "desired_z": np.full(4, 1.0),
           "true_z": np.array([0.997, 0.996, 1.01, 0.0]), "tracking_error_mm": np.array([3.0, 4.0, 10.0, 99.0]),
           "pose_error_mm": np.array([1.0, 1.0, 1.0, 1.0]), "mass_est_kg": np.array([250.0, 252.0, 254.0, 0.0]),
           "mass_true_kg": np.full(4, 250.0), "damping_active": np.array([1.0, 0.0, 1.0, 0.0]),
           "estimate_source": np.array([2.0, 1.0, 3.0, 2.0])}
    rows = {r["region"]: r for r in region_rows(cyc, xb, yb, "none")}
    assert rows["C"]["cycles"] == 2 and rows["C"]["tracking_rms_mm"] == pytest.approx(math.sqrt(12.5))
    assert rows["C"]["tracking_max_mm"] == 4.0 and rows["C"]["mass_error_mean_kg"] == pytest.approx(1.0)
    assert rows["C"]["z_error_mean_mm"] == pytest.approx(-3.5)
    assert rows["C"]["damping_on"] == 0.5 and rows["C"]["tensions_used"] == 0.5 and rows["NE"]["tensions_used"] == 0.0
    assert rows["NE"]["tracking_max_mm"] == 10.0 and rows["NE"]["mass_error_max_kg"] == 4.0
    assert rows["all"]["cycles"] == 3 and rows["all"]["tracking_max_mm"] == 10.0  # (not the stopped cycle's 99)
    assert rows["SW"]["cycles"] == 0 and math.isnan(rows["SW"]["tracking_rms_mm"])


def test_the_study_refuses_its_options_on_another_study_and_tabulate_with_nothing_run(tmp_path, capsys):
    from controller.cli import main

    assert main(["study", "snapshot", "--oracle", "mass", "--out", str(tmp_path)]) == 2
    assert "sweep-oracles' options" in capsys.readouterr().err
    assert main(["study", "sweep-oracles", "--tabulate", "--out", str(tmp_path)]) == 2
    assert "no oracle run folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["study", "sweep-oracles", "--oracle", "truth", "--out", str(tmp_path)])
    assert exc.value.code == 2
