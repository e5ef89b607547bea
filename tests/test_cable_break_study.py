"""`cablebot study cable-break` (controller/commands/cable_break_study.py): its cases, its input
errors, and its Dask cluster: every case's row comes back, a case that raises or whose worker dies is
reported as crashed and is not run again; and (slow) one real pair of cases against their run folders.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.commands import cable_break_study as cbs
from controller.loop.trajectory import load_trajectory
from protocol.robot import load_robot

ROBOT = load_robot()
ROOT = Path(__file__).resolve().parents[1]


def test_the_grid_is_every_pose_and_time_by_cable_and_response():
    cases = cbs.grid_cases([(0, 0, 1), (20, 10, 2)], [1, 3], cbs.RESPONSES, {"thesis": [5.0]})
    assert len(cases) == (2 + 1) * 2 * 2
    assert len({c.name for c in cases}) == len(cases)
    assert cases[0].name == "rest_0_0_1_c1_recover"
    assert {c.kind for c in cases} == {"rest", "path"}


def test_a_path_case_starts_at_its_legs_first_waypoint_with_the_path_from_there():
    j = cbs._j_max(ROBOT)
    traj = load_trajectory("thesis", j_max=j)
    for t in (0.0, 5.0, traj.duration_s * 0.6):
        wps, at = cbs._path_window("thesis", t, ROBOT)
        leg = max((lg for lg in traj.legs if lg.t0 <= t), key=lambda lg: lg.t0)
        assert np.allclose(wps[0], leg.p0) and 0.0 <= at < leg.t_total + 1e-9
        # the window, timed the same way, is at the break where the path is at t
        win = cbs._window_trajectory(wps, ROBOT)
        assert np.allclose(win.pose_at(at), traj.pose_at(t), atol=1e-9)


@pytest.mark.parametrize("argv,msg", [
    (["--pose", "1,2"], "--pose '1,2': expected X,Y,Z"),
    (["--pose", "0,0,9"], "z = 9 m is outside the workspace"),
    (["--at", "thesis"], "expected PATH:S"),
    (["--at", "thesis:-1"], "S must lie in"),
    (["--cable", "5"], "--cable 5: the robot has cables 1..4"),
    (["--workers", "0"], "--workers 0: must be at least 1"),
    (["--tabulate", "--cable", "1"], "--tabulate runs nothing"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, argv, msg):
    p = subprocess.run([sys.executable, "-m", "controller", "study", "cable-break", "--out", str(tmp_path), *argv],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and msg in lines[0], p.stderr


def test_its_options_belong_to_it(tmp_path):
    p = subprocess.run([sys.executable, "-m", "controller", "study", "snapshot", "--cable", "1", "--out", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2 and "cable-break's options" in p.stderr


def _rest_row(pose, cable, response, lowest, at_rest, peak):
    row = {k: None for k in cbs.COLUMNS}
    row.update(case=cbs.Case("rest", cable, response, pose=pose).name, response=response, kind="rest", cable=cable,
               status="ok", x0_m=pose[0], y0_m=pose[1], z0_m=pose[2], break_x_m=pose[0], break_y_m=pose[1],
               break_z_m=pose[2], lowest_z_m=lowest, below_surface=lowest < 0,
               at_rest_after_s=at_rest, end_x_m=0.0, end_y_m=0.0, end_z_m=max(lowest, 0.5), peak_tension_N=peak)
    return row


def test_the_map_splits_the_rest_cases_and_tabulate_reruns_nothing(tmp_path):
    """The break-safe map's verdict joins each rest case: (0, 0, 1) with cable 1 is catchable (holding
    catches it), (20, 10, 2) with cable 3 is not (it falls to the pond bottom whatever the winches do);
    the summary counts the catchable ones' outcomes and the others apart with their evidence.
    ``--tabulate`` recomputes that from the CSV in --out and keeps the crashed cases' tracebacks."""
    rows = [_rest_row((0.0, 0.0, 1.0), 1, "recover", -0.1, 12.0, 60000.0),
            _rest_row((20.0, 10.0, 2.0), 3, "recover", -3.0, None, 20000.0)]
    cbs.join_map(rows, ROBOT)
    assert rows[0]["map_catchable"] is True and rows[1]["map_catchable"] is False
    assert rows[1]["map_best_lowest_z_m"] == pytest.approx(-3.0, abs=0.05)
    m = cbs.summary(rows, ROBOT.tension_max)["recover"]["map"]
    assert m == {"catchable": 1, "catchable_below_surface": 1, "catchable_at_rest_within_30s": 1,
                 "catchable_above_max_N": 1, "uncatchable": 1,
                 "uncatchable_best_lowest_z_m": [round(rows[1]["map_best_lowest_z_m"], 3)]}
    for r in rows:
        r["map_catchable"] = r["map_best_lowest_z_m"] = None
    cbs.write_rows(tmp_path / "cable_break.csv", rows)
    (tmp_path / "cable_break_crashed.json").write_text('[{"case": "x", "traceback": "kept"}]\n')
    p = subprocess.run([sys.executable, "-m", "controller", "study", "cable-break", "--tabulate", "--json",
                        "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["summary"]["recover"]["map"] == m
    assert "kept" in (tmp_path / "cable_break_crashed.json").read_text()
    back = list(csv.DictReader(open(tmp_path / "cable_break.csv")))
    assert [r["map_catchable"] for r in back] == ["True", "False"]


# ---- the cluster --------------------------------------------------------------------------------------
# (module-level, so that the workers can unpickle them)

def _task(robot, case, runs_dir):
    """A stand-in case: cable 2 raises out of the task, cable 3 kills its worker process; each start
    is counted."""
    marks = Path(runs_dir) / f"{case.name}.starts"
    with open(marks, "a") as f:
        f.write("x")
    if case.cable == 2:
        raise RuntimeError("a case that raises")
    if case.cable == 3:
        os._exit(13)
    row = {k: None for k in cbs.COLUMNS}
    row.update(case=case.name, response=case.response, cable=case.cable, status="ok", lowest_z_m=1.0)
    return row


def test_every_case_comes_back_and_none_is_retried(tmp_path):
    cases = cbs.grid_cases([(0, 0, 1)], [1, 2, 3, 4], ["quick-stop"])
    seen = []
    rows = cbs.run_cases(ROBOT, cases, tmp_path, workers=2, task=_task,
                         on_done=lambda r, done, total: seen.append((r["case"], done, total)))
    assert [r["case"] for r in rows] == [c.name for c in cases]          # every case, in order
    assert sorted(d for _, d, _ in seen) == [1, 2, 3, 4] and {t for *_, t in seen} == {4}
    status = {r["cable"]: r for r in rows}
    assert status[1]["status"] == status[4]["status"] == "ok"
    assert status[2]["status"] == "crashed" and "a case that raises" in status[2]["error"]
    assert status[3]["status"] == "crashed" and status[3]["error"]              # its worker died
    runs = tmp_path / "cable_break_runs"
    for c in cases:   # each case started once: the dead worker's case was not handed to another
        assert (runs / f"{c.name}.starts").read_text() == "x", c.name


def test_a_case_that_raises_is_its_own_row(tmp_path):
    row = cbs.run_case(ROBOT, cbs.Case("path", 1, "recover", path="nowhere", t_s=0.0), str(tmp_path))
    assert row["status"] == "crashed" and row["case"] == "nowhere_0s_c1_recover"
    assert "nowhere" in row["error"] and "Traceback" in row["traceback"]


# ---- one real pair (lockstep, dynamic plant) ------------------------------------------------------------

@pytest.mark.slow
def test_a_pair_of_cases_is_its_run_folders_figures(tmp_path):
    p = subprocess.run([sys.executable, "-m", "controller", "study", "cable-break", "--pose", "0,0,1", "--cable", "3",
                        "--workers", "2", "--out", str(tmp_path), "--json"],
                       capture_output=True, text=True, cwd=ROOT, timeout=1200)
    assert p.returncode == 0, p.stderr[-2000:]
    out = json.loads(p.stdout)
    assert out["cases"] == 2 and out["crashed"] == 0
    rows = list(csv.DictReader(open(out["csv"])))
    assert {r["response"] for r in rows} == {"recover", "quick-stop"}
    for r in rows:
        run = json.loads((Path(r["run_dir"]) / "run.json").read_text())
        pf = run["summary"]["post_fault"]
        assert float(r["lowest_z_m"]) == pytest.approx(pf["lowest_z_m"])
        assert float(r["end_z_m"]) == pytest.approx(pf["pose_end_m"][2])
        assert float(r["peak_tension_N"]) == pytest.approx(pf["peak_tension_N"])
        assert [f["kind"] for f in run["summary"]["faults"]][0] == "cable-break"
    qs = next(r for r in rows if r["response"] == "quick-stop")
    # issue 25's table, (0, 0, 1) with cable 3 broken: z 0.86 m 20 s after the break, never below 0.5 m
    assert float(qs["lowest_z_m"]) > 0.5 and qs["recovery_outcome"] == ""
    assert Path(out["png"]).stat().st_size > 10_000
