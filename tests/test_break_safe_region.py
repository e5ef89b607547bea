"""The break-safe region (controller/loop/break_safe_region.py): a map's nodes, the conservative judgement
between them, and the description's `[safety] break_safe_map` / `require_break_safe` in `cablebot run`
(refused path, or the unsafe share in the summary) and in the service's job checks."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from controller.commands.break_safe_study import COLUMNS
from controller.loop.break_safe_region import BreakSafeRegion, from_description, made_for, resolve_map
from controller.loop.trajectory import Trajectory
from protocol.errors import InputError
from protocol.robot import load_robot

ROBOT = load_robot()
ROOT = Path(__file__).resolve().parents[1]
XS = YS = (-10.0, 0.0, 10.0)
ZS = (1.0, 2.0)


def write_map(path: Path, uncaught: dict, faster: dict | None = None, xs=XS, ys=YS, robot=ROBOT) -> Path:
    """A map on xs x ys x ZS where every cable's break is caught at 1 m/s except ``uncaught`` (node ->
    cables); ``faster`` (node -> cables): caught, but only at 2 m/s (a row at 1 m/s not caught first).
    Beside it the record of the robot it was made for (``robot``; None: no record)."""
    faster = faster or {}
    if robot is not None:
        path.with_suffix(".json").write_text(json.dumps({"made_for": made_for(robot)}))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for z in ZS:
            for y in ys:
                for x in xs:
                    for c in (1, 2, 3, 4):
                        bad = c in uncaught.get((x, y, z), ())
                        slow = c in faster.get((x, y, z), ())
                        w.writerow({"x_m": x, "y_m": y, "z_m": z, "cable": c, "v_max_m_s": 1.0,
                                    "catchable": not (bad or slow)})
                        if slow:
                            w.writerow({"x_m": x, "y_m": y, "z_m": z, "cable": c, "v_max_m_s": 2.0,
                                        "catchable": True})
    return path


def test_a_node_is_safe_when_every_cables_break_is_caught_at_the_drives_speed(tmp_path):
    reg = BreakSafeRegion.load(write_map(tmp_path / "m.csv", {(10.0, 10.0, 1.0): [3]},
                                         faster={(-10.0, -10.0, 2.0): [1]}), ROBOT)
    assert reg.why((0.0, 0.0, 1.0)) is None and reg.why((0.0, 0.0, 2.0)) is None
    w = reg.why((10.0, 10.0, 1.0))
    assert "cable 3" in w and "(10, 10, 1)" in w
    # caught only by a winch twice as fast: not safe with the description's drives (1 m/s)
    w = reg.why((-10.0, -10.0, 2.0))
    assert w and "cable 1" in w and "1 m/s" in w


def test_between_nodes_every_corner_around_the_pose_must_be_safe(tmp_path):
    reg = BreakSafeRegion.load(write_map(tmp_path / "m.csv", {(10.0, 10.0, 1.0): [3]}), ROBOT)
    assert "cable 3" in reg.why((5.0, 5.0, 1.0))          # its cell has the unsafe corner
    assert reg.why((-5.0, 5.0, 1.0)) is None               # the next cell has none
    assert "cable 3" in reg.why((5.0, 5.0, 1.5))           # between heights: both heights' corners
    assert reg.why((5.0, 5.0, 2.0)) is None
    assert reg.why((0.0, 5.0, 1.0)) is None                # on a grid line: two corners, both safe
    assert "cable 3" in reg.why((10.0, 5.0, 1.0))          # on the edge: the unsafe corner is one of two


def test_outside_the_map_nothing_is_known(tmp_path):
    reg = BreakSafeRegion.load(write_map(tmp_path / "m.csv", {}), ROBOT)
    assert reg.why((0.0, 0.0, 2.2)) is None                # within Z_TOLERANCE_M of the top height
    for pose in ((12.0, 0.0, 1.0), (0.0, -11.0, 1.0), (0.0, 0.0, 2.3), (0.0, 0.0, 0.7)):
        assert "outside the break-safe map" in reg.why(pose), pose


def test_the_paths_unsafe_share_counts_its_samples(tmp_path):
    reg = BreakSafeRegion.load(write_map(tmp_path / "m.csv", {(10.0, 0.0, 1.0): [2, 4]}), ROBOT)
    t = Trajectory("t", [(-10.0, 0.0, 1.0), (10.0, 0.0, 1.0)])
    s = reg.path_share(t, step_m=1.0)
    # the two waypoints, then x = -9..9 every metre: unsafe for x > 0 (y = 0 is a grid line, so the
    # cell there has the corners (0, 0) and (10, 0), and (10, 0) is unsafe): x = 1..9 and waypoint 2
    assert s["samples"] == 21 and s["unsafe_samples"] == 10
    assert "cables 2, 4" in s["first_unsafe"] and "waypoint 2" in s["first_unsafe"]


def test_a_bad_map_is_a_one_line_input_error(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        BreakSafeRegion.load(tmp_path / "none.csv", ROBOT)
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(InputError, match="is not a break-safe map"):
        BreakSafeRegion.load(tmp_path / "bad.csv", ROBOT)


def test_a_relative_map_is_found_beside_the_description(tmp_path):
    (tmp_path / "robot.toml").write_text((ROOT / "protocol/robots/thesis.toml").read_text())
    robot = load_robot(tmp_path / "robot.toml")
    assert resolve_map("maps/m.csv", robot) == tmp_path / "maps/m.csv"


def _run(tmp_path, *sets):
    traj = tmp_path / "path.csv"
    traj.write_text("-3,-4,1\n5,5,1\n")
    return subprocess.run([sys.executable, "-m", "controller", "run", "--lockstep", "--plant", "static",
                           "--trajectory", str(traj), "--no-report", "--json", "--log-dir", str(tmp_path / "logs"),
                           *[a for s in sets for a in ("--set", s)]],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)


def test_run_refuses_a_path_leaving_the_region_when_required_and_reports_its_share_otherwise(tmp_path):
    # the map: x, y in -10..10 at z 1, 2; a break of cable 1 not caught at (10, 10, 1): the path from
    # (-3, -4, 1) to (5, 5, 1) is safe up to (0, 0, 1), not after it
    m = write_map(tmp_path / "m.csv", {(10.0, 10.0, 1.0): [1]})
    p = _run(tmp_path, f'safety.break_safe_map="{m}"', "safety.require_break_safe=true")
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "not break-safe" in lines[0] and "cable 1" in lines[0], p.stderr
    p = _run(tmp_path, f'safety.break_safe_map="{m}"')
    assert p.returncode == 0, p.stderr
    bs = json.loads(p.stdout)["break_safety"]
    assert bs["required"] is False and 0.0 < bs["unsafe_share"] < 1.0 and "cable 1" in bs["first_unsafe"]
    p = _run(tmp_path, 'safety.break_safe_map=""', "safety.require_break_safe=true")
    assert p.returncode == 2 and "needs safety.break_safe_map" in p.stderr


def test_a_map_made_for_another_robot_is_stale(tmp_path):
    # made for winches of 1 m/s, the description's are 2 m/s: a required region refuses the run (exit 2,
    # one line naming the quantity), an unrequired one reports the share and why it may not hold;
    # a map without its record is stale too
    m = write_map(tmp_path / "m.csv", {(10.0, 10.0, 1.0): [1]})
    p = _run(tmp_path, f'safety.break_safe_map="{m}"', "safety.require_break_safe=true", "drive.max_speed_m_s=2")
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert "stale" in lines[0] and "drive.max_speed_m_s 1.0 against the description's 2.0" in lines[0], lines
    robot = ROBOT.with_overrides([f'safety.break_safe_map="{m}"'])
    assert from_description(robot).stale is None
    reg = from_description(robot.with_overrides(["effector.mass_kg=300"]))
    assert "mass_kg 258.6 against the description's 300" in reg.stale
    bare = write_map(tmp_path / "bare.csv", {}, robot=None)
    reg = from_description(ROBOT.with_overrides([f'safety.break_safe_map="{bare}"']))
    assert "no record of the robot it was made for" in reg.stale
    from controller.loop.break_safe_region import combined_check

    with pytest.raises(InputError, match="stale"):
        combined_check(lambda pose: None, reg, True)
    assert combined_check(lambda pose: None, reg, False)((0.0, 0.0, 1.0)) is None   # not required: no refusal


def test_the_service_refuses_a_job_leaving_the_region(tmp_path):
    from controller.mechanics.model import RobotModel
    from controller.service import codec
    from controller.service.codec import Request
    from controller.service.control import Control
    from controller.service.jobs import SNAP_INDEX, ServiceLoop
    from controller.service.motion import OnlineMotion
    from controller.service.states import IDLE

    m = write_map(tmp_path / "m.csv", {(10.0, 10.0, 1.0): [1]})
    robot = ROBOT.with_overrides([f'safety.break_safe_map="{m}"', "safety.require_break_safe=true"])
    svc = ServiceLoop(robot, OnlineMotion(robot.start_pose, 0.5, 0.5, 0.1), str(tmp_path), 100.0)
    snap = list(svc.snapshot)
    snap[SNAP_INDEX["state"]] = IDLE
    snap[SNAP_INDEX["x"]], snap[SNAP_INDEX["y"]], snap[SNAP_INDEX["z"]] = robot.start_pose
    svc.snapshot = tuple(snap)
    c = Control(svc, RobotModel.from_description(robot))
    r = c.handle(Request(1, "goto", {"pose_m": [5.0, 5.0, 1.0]}))
    assert not r["ok"] and r["error"]["code"] == codec.REFUSED and "not break-safe" in r["error"]["message"]
    r = c.handle(Request(2, "goto", {"pose_m": [-5.0, -8.0, 1.0]}))
    assert r["ok"], r


def test_the_packaged_thesis_map_is_the_descriptions_and_holds_the_centre_only():
    """thesis.toml names the packaged map (protocol/robots/thesis_break_safe.csv, `cablebot study
    break-safe`'s): the pond's centre is break-safe at the sweep's heights, the thesis path's start
    is not (a break of cable 1 there is not caught)."""
    reg = from_description(ROBOT)
    assert reg is not None and Path(reg.path).name == "thesis_break_safe.csv"
    assert reg.stale is None   # its record (thesis_break_safe.json) is this description's
    assert list(reg.zs) == [1.0, 1.5, 2.0] and reg.xs[0] == -36.0 and reg.ys[-1] == 22.0
    for z in reg.zs:
        assert reg.why((0.0, 0.0, z)) is None
    assert reg.safe.sum() == 3
    assert "cable 1" in reg.why(ROBOT.start_pose)
