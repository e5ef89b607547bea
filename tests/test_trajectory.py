"""Trajectories: packaged paths, waypoint files, trapezoidal timing within limits, feasibility refusal."""

import json
from pathlib import Path

import numpy as np
import pytest

from controller.loop.trajectory import Trajectory, check_feasible, load_trajectory
from protocol.errors import InputError

SNAPSHOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "thesis_snapshot.json"


def test_thesis_path_is_the_snapshots_25_poses():
    t = load_trajectory("thesis")
    assert t.waypoints.shape == (25, 3)
    if SNAPSHOT.exists():  # CI has ../shared beside the clone
        ref = json.loads(SNAPSHOT.read_text())["trajectory_poses_m"]
        assert np.allclose(t.waypoints, ref)
    # up, the diagonal (11 collinear segments merged), down: three legs, stops only at the corners
    assert len(t.legs) == 3
    assert t.length_m == pytest.approx(1.0 + 10.0 + 1.0)


def test_timing_respects_speed_and_acceleration_limits_and_visits_every_waypoint():
    t = load_trajectory("thesis", v_max=0.8, a_max=0.5)
    dt = 0.001
    ts = np.arange(0.0, t.duration_s + 0.1, dt)
    p = np.array([t.pose_at(x) for x in ts])
    v = np.diff(p, axis=0) / dt
    speed = np.linalg.norm(v, axis=1)
    acc = np.linalg.norm(np.diff(v, axis=0) / dt, axis=1)
    assert speed.max() <= 0.8 + 1e-6
    assert acc.max() <= 0.5 + 1e-2  # finite differences across the trapezoid's corners
    assert np.allclose(p[0], t.waypoints[0]) and np.allclose(p[-1], t.waypoints[-1])
    for w in t.waypoints:
        assert np.min(np.linalg.norm(p - w, axis=1)) < 1e-3
    # continuous in position
    assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) <= 0.8 * dt + 1e-9


def test_short_leg_gets_a_triangle_profile():
    t = Trajectory("x", [[0, 0, 1], [0.1, 0, 1]], v_max=1.0, a_max=1.0)
    leg = t.legs[0]
    assert leg.v_peak == pytest.approx(np.sqrt(0.1)) and leg.t_total == pytest.approx(2 * np.sqrt(0.1))
    assert t.pose_at(leg.t_total / 2)[0] == pytest.approx(0.05)


def test_move_from_the_estimated_start_is_prepended():
    t = load_trajectory("thesis").with_start([0.1, 0.2, 1.0])
    assert np.allclose(t.pose_at(0.0), [0.1, 0.2, 1.0])
    assert np.allclose(t.pose_at(1e9), [3, 4, 1])
    assert t.waypoint_label(0) == "the start pose" and t.waypoint_label(3) == "waypoint 3"


def test_sweep_covers_most_of_the_pond_between_z_1_and_2():
    t = load_trajectory("sweep")
    wp = t.waypoints
    assert wp[:, 0].max() - wp[:, 0].min() >= 0.85 * 80.9
    assert wp[:, 1].max() - wp[:, 1].min() >= 0.85 * 50.0
    assert wp[:, 2].min() >= 1.0 and wp[:, 2].max() <= 2.0
    far = {(int(np.sign(x)), int(np.sign(y))) for x, y, _ in wp if abs(x) > 30 and abs(y) > 20}
    assert far == {(-1, -1), (1, -1), (-1, 1), (1, 1)}  # through all four far corners


def test_csv_and_toml_waypoint_files(tmp_path):
    f = tmp_path / "a.csv"
    f.write_text("x,y,z\n# comment\n0,0,1\n1,0,1\n\n1,1,1.5\n")
    t = load_trajectory(str(f))
    assert t.waypoints.shape == (3, 3) and t.source == str(f)
    g = tmp_path / "b.toml"
    g.write_text("max_speed_m_s = 0.3\n[[waypoint]]\npose_m = [0, 0, 1]\n[[waypoint]]\npose_m = [2, 0, 1]\n")
    t = load_trajectory(str(g))
    assert t.v_max == 0.3 and t.legs[0].v_peak == pytest.approx(0.3)


@pytest.mark.parametrize("text, where", [
    ("0,0,1\n1,x,1\n", "line 2"),
    ("0,0,1\n1,2\n", "line 2"),
    ("0,0,1\n0,0,1\n1,1,nan\n", "line 3"),
])
def test_a_bad_csv_names_the_line(tmp_path, text, where):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(InputError, match=where):
        load_trajectory(str(f))


def test_a_bad_toml_names_the_waypoint(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[[waypoint]]\npose_m = [0, 0, 1]\n[[waypoint]]\npose_m = [0, 1]\n")
    with pytest.raises(InputError, match="waypoint 2"):
        load_trajectory(str(f))
    f.write_text("[[waypoint]\n")
    with pytest.raises(InputError, match="invalid TOML"):
        load_trajectory(str(f))


def test_unknown_name_is_refused():
    with pytest.raises(InputError, match="neither a named path"):
        load_trajectory("no-such-path")


def test_feasibility_check_names_the_waypoint_and_the_reason():
    t = Trajectory("x", [[0, 0, 1], [5, 0, 1], [5, 0, 9]])

    def check(p):
        return "too high" if p[2] > 4.0 else None

    with pytest.raises(InputError, match=r"waypoint 3 \(5\.0, 0\.0, 9\.0\) is infeasible: too high"):
        check_feasible(t, check)
    t2 = Trajectory("y", [[0, 0, 1], [5, 0, 1]])
    with pytest.raises(InputError, match="segment from waypoint 1 to waypoint 2"):
        check_feasible(t2, lambda p: "bad middle" if 2.0 < p[0] < 3.0 else None)
    assert check_feasible(t2, lambda p: None) >= 20


def test_default_limits_cover_the_thesis_path_from_the_configured_start_within_30_s():
    from protocol.robot import load_robot

    robot = load_robot()
    t = load_trajectory("thesis")
    # the thesis robot rests at the path's first pose: no extra move before the path
    assert np.allclose(robot.start_pose, t.waypoints[0])
    ts = t.with_start(robot.start_pose)
    assert len(ts.legs) == len(t.legs) and ts.length_m == pytest.approx(12.0)
    assert 20.0 < ts.duration_s < 30.0
    v_drive = float(robot.section("drive")["max_speed_m_s"])
    assert max(ts.speed_at(x) for x in np.arange(0.0, ts.duration_s, 0.01)) <= min(t.v_max, v_drive) + 1e-9


def test_start_move_only_is_the_leg_from_the_estimate_to_the_first_waypoint():
    t = load_trajectory("thesis")
    m = t.start_move_only([-3.0, -4.0, 0.5])
    assert m.waypoints.shape == (2, 3) and np.allclose(m.waypoints[1], t.waypoints[0])
    assert m.length_m == pytest.approx(0.5)
    labels = [label for _, label in m.samples(0.25)]
    assert labels[0].startswith("the start pose") and labels[1].startswith("waypoint 1 ")
    assert any(label.startswith("the segment from the start pose to waypoint 1") for label in labels)
