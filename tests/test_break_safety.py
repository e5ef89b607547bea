"""The break-safe map (controller/offline/break_safety.py, controller/commands/break_safe_study.py): the
reduced model against the dynamic plant, the search's motions within the limits, and the study's
command: its input errors, its CSV and summary, and the sweep's share."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.commands import break_safe_study as bss
from controller.mechanics.model import RobotModel
from controller.offline.break_safety import BreakSafety, Limits, SearchSettings
from protocol.robot import load_robot

ROBOT = load_robot()
MODEL = RobotModel.from_description(ROBOT)
ROOT = Path(__file__).resolve().parents[1]

# The dynamic plant's quick stop at issue 25's twelve cases: the lowest z after the break (m), measured
# with `cablebot study cable-break --quick` (MoorDyn, 20 segments, 1 ms sub-steps; docs/cable-break.md,
# "Measured: four cables, issue 25's twelve cases", the quick-stop column).
PLANT_QUICK_STOP_LOWEST_Z = {
    ((-3, -4, 1), 1): -0.92, ((-3, -4, 1), 3): 0.70, ((0, 0, 1), 1): 0.54, ((0, 0, 1), 3): 0.54,
    ((20, 10, 2), 1): 1.71, ((20, 10, 2), 3): -3.04, ((-30, -18, 1), 1): -3.03, ((-30, -18, 1), 3): 0.53,
    ((30, -18, 3), 1): 2.34, ((30, -18, 3), 3): 1.98, ((35, 20, 1), 1): 0.27, ((35, 20, 1), 3): -3.02,
}


@pytest.fixture(scope="module")
def bs() -> BreakSafety:
    return BreakSafety(MODEL, Limits.of(ROBOT))


def test_with_no_cable_broken_the_platform_stays_at_rest(bs):
    """The reduced model's forces are the consistent IPK's equilibrium: on all four cables, every winch
    holding, the platform does not move (a sign or a Newton error in the catenary forces would)."""
    for pose in ((0.0, 0.0, 1.0), (30.0, -18.0, 3.0)):
        st = bs.start(pose, cable=0)   # (no cable 0: all four remain)
        assert len(st["remaining"]) == 4
        m = bs._run(st, np.zeros((4, bs.settings.segments)))
        assert m.status == "ok"
        assert np.linalg.norm(np.subtract(m.end_m, pose)) < 1e-4 and m.end_speed_m_s < 1e-4
        assert abs(m.lowest_z_m - pose[2]) < 1e-4


def test_the_hold_motion_falls_where_the_dynamic_plants_quick_stop_falls(bs):
    """Every winch holding (the quick stop's motion): the reduced model puts the platform below the
    surface in exactly the four of issue 25's twelve cases where the dynamic plant goes there, and never
    higher than the plant by more than 0.1 m (it has no rope inertia and no damping: it falls harder)."""
    for (pose, cable), plant_low in PLANT_QUICK_STOP_LOWEST_Z.items():
        m = bs.hold(pose, cable)
        assert (m.lowest_z_m < 0.0) == (plant_low < 0.0), (pose, cable, m.lowest_z_m, plant_low)
        assert m.lowest_z_m <= plant_low + 0.1, (pose, cable, m.lowest_z_m, plant_low)


def test_a_catch_is_a_motion_within_the_limits_that_keeps_the_platform_up(bs):
    """(-36, -22, 1) with cable 2 broken: holding puts it in the pond; the search finds a motion within
    the drives' limits that keeps it above the surface and every tension within max_N, and running that
    motion again gives the same figures."""
    r = bs.catch((-36.0, -22.0, 1.0), 2)
    assert r.hold.lowest_z_m < 0.0
    assert r.catchable and r.best.lowest_z_m >= 0.0 and r.best.peak_tension_N <= MODEL.Tmax
    assert np.all(np.abs(r.best.speeds_m_s) <= bs.limits.v_max + 1e-12)
    again = bs._run(bs.start((-36.0, -22.0, 1.0), 2), r.best.speeds_m_s)
    assert again.lowest_z_m == r.best.lowest_z_m and again.peak_tension_N == r.best.peak_tension_N


def test_a_platform_that_falls_through_the_sag_is_not_caught(bs):
    """Issue 25's (20, 10, 2) with cable 3: even every remaining cable reeled in at the limits from the
    start, the platform reaches the pond bottom; the search finds nothing better."""
    r = bs.catch((20.0, 10.0, 2.0), 3)
    assert r.status == "uncatchable" and r.best.status == "reached the pond bottom"
    assert r.evaluations > 100   # (both steps of the search ran)


def test_the_winch_limits_bound_the_motion():
    """A target speed beyond the drives' limit is the limit: asking 100 m/s of a 0.5 m/s winch is the
    same motion as asking 0.5 m/s, and another motion than a 1 m/s winch's."""
    st = None
    ends = []
    for v, ask in ((0.5, 100.0), (0.5, 0.5), (1.0, 100.0)):
        b = BreakSafety(MODEL, Limits(v, 2.0 * v), SearchSettings(horizon_s=3.0))
        st = b.start((0.0, 0.0, 1.0), 1)
        ends.append(b._run(st, np.full((3, b.settings.segments), -ask)).end_m)
    assert ends[0] == ends[1]
    assert np.linalg.norm(np.subtract(ends[0], ends[2])) > 0.1


def test_the_sweeps_share_is_its_time_in_the_region(tmp_path):
    """On a map of the sweep's extent: every node safe, the whole sweep; a break not caught on the
    middle row (y = 0) at the drives' speed but caught at 2 m/s, only part of it at 1 m/s and all at 2."""
    from test_break_safe_region import ZS, write_map

    xs, ys = (-36.0, 0.0, 36.0), (-22.0, 0.0, 22.0)
    safe = write_map(tmp_path / "safe.csv", {}, xs=xs, ys=ys)
    mid = write_map(tmp_path / "mid.csv", {}, faster={(x, 0.0, z): [1] for x in xs for z in ZS}, xs=xs, ys=ys)
    assert bss.sweep_share(ROBOT, safe, [1.0])["share_break_safe"]["1"] == 1.0
    s = bss.sweep_share(ROBOT, mid, [1.0, 2.0])["share_break_safe"]
    assert 0.0 < s["1"] < 1.0 and s["2"] == 1.0


@pytest.mark.parametrize("argv,msg", [
    (["--height", "9"], "--height '9': expected a number in [0, 5]"),
    (["--winch-speed", "fast"], "--winch-speed 'fast': expected a number"),
    (["--cable", "5"], "--cable 5: the robot has cables 1..4"),
    (["--pose", "0,0,1"], "--pose, --at and --response are cable-break's options"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, argv, msg):
    p = subprocess.run([sys.executable, "-m", "controller", "study", "break-safe", "--out", str(tmp_path), *argv],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and msg in lines[0], p.stderr


def test_the_quick_study_writes_its_map_and_counts(tmp_path):
    """`cablebot study break-safe --quick` on a local cluster of one worker, cable 3 only: a row per
    pose and speed tried (a caught case is not tried faster), the summary's counts from those rows."""
    p = subprocess.run([sys.executable, "-m", "controller", "study", "break-safe", "--quick", "--cable", "3",
                        "--winch-speed", "2", "--workers", "1", "--json", "--out", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    rows = list(csv.DictReader(open(out["csv"])))
    assert {(float(r["x_m"]), float(r["y_m"])) for r in rows} == {(x, y) for x in (-36.0, 0.0, 36.0)
                                                                  for y in (-22.0, 0.0, 22.0)}
    for pose in {(r["x_m"], r["y_m"]) for r in rows}:
        tried = [r for r in rows if (r["x_m"], r["y_m"]) == pose]
        speeds = [float(r["v_max_m_s"]) for r in tried]
        assert speeds[0] == 1.0 and speeds == sorted(speeds)
        assert all(r["catchable"] == "False" for r in tried[:-1])   # tried faster only when not caught
    s = out["summary"]
    caught1 = sum(r["catchable"] == "True" and r["v_max_m_s"] == "1.0" for r in rows)
    assert s["catchable"]["1"] == caught1 and s["poses_break_safe"]["1"] == caught1
    assert s["winch_speeds_m_s"] == [1.0, 2.0] and 0.0 <= s["sweep"]["share_break_safe"]["1"] <= 1.0
    assert Path(out["png"]).stat().st_size > 10_000
    assert out["crashed"] == 0
    # beside the map, the record of the robot it was made for (a description naming it is checked)
    from controller.loop.break_safe_region import made_for, staleness
    from protocol.robot import load_robot

    assert s["made_for"]["fingerprint"] == made_for(load_robot())["fingerprint"]
    assert staleness(out["csv"], load_robot()) is None
    assert "drive.max_speed_m_s" in staleness(out["csv"], load_robot().with_overrides(["drive.max_speed_m_s=2"]))
