"""The cable-break recovery on the embedded rig (lockstep, dynamic plant): the 8-cable robot.

Seven of eight cables are still redundant for a point mass: after a break along the thesis path the
recovery brings the platform to rest on the path where it was, then flies it to the dock on the seven
and parks it there (issue 25, item 4). The truth of the plant, recorded after the fault
(post_fault.py), is the judge: the quick stop of every drive leaves it where the path was; a second
fault during the recovery ends in that quick stop.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from controller.commands.run import run_embedded
from controller.loop.runner import RunOptions
from protocol.robot import load_robot
from winch_emulator.scenario import parse_scenario

pytestmark = pytest.mark.slow

EIGHT = load_robot(Path(__file__).resolve().parents[1] / "protocol" / "robots" / "eight_cables.toml")
BREAK = '[[event]]\nat_s = 5.0\nkind = "break-cable"\nnode = 1\n'


def _run(tmp_path, response, extra=""):
    robot = EIGHT.with_overrides([f"safety.cable_break_response={response}"])
    opts = RunOptions(rate_hz=100.0, paced=False, realtime=False, log_dir=str(tmp_path), run_id=response,
                      plant="dynamic", feedforward=True, mass_estimation=True, damping=True)
    s, _ = run_embedded(robot, opts, plant="dynamic", scenario=parse_scenario(BREAK + extra, robot))
    events = [json.loads(line) for line in open(Path(s["run_dir"]) / "events.jsonl")]
    return s, events


def test_the_eight_cable_break_ends_parked_at_the_dock(tmp_path):
    s, events = _run(tmp_path, "recover")
    rc, pf = s["recovery"], s["post_fault"]
    assert rc["cable"] == 1 and rc["outcome"] == "parked at the dock", rc
    steps = [e["detail"]["step"] for e in events if e["kind"] == "recovery"]
    assert steps[:2] == ["start", "target"] and "to the dock" in steps and steps[-1] == "recovered", steps
    # the one fault is the break; the recovery's end stopped the drives without another
    assert [f["kind"] for f in s["faults"]] == ["cable-break"], s["faults"]
    # the plant's truth: never lower than the dock, at rest, within 20 mm of the dock (the swing's
    # last millimetres and the model's error on seven cables)
    dock = np.array(EIGHT.start_pose)
    assert pf["at_rest_after_s"] is not None and pf["outcome"] != "time limit", pf
    assert np.linalg.norm(np.array(pf["pose_end_m"]) - dock) <= 0.020, pf["pose_end_m"]
    assert pf["lowest_z_m"] >= dock[2] - 0.02
    max_N = float(EIGHT.section("tension")["max_N"])
    assert max(pf["peak_tensions_tower_N"]) < max_N


def test_the_quick_stop_leaves_the_platform_where_the_path_was(tmp_path):
    s, _ = _run(tmp_path, "quick-stop")
    assert s["recovery"] is None
    pf = s["post_fault"]
    # the break came ~0.8 m above the dock on the path's climb: every length held, it stays up there
    assert np.linalg.norm(np.array(pf["pose_end_m"]) - np.array(EIGHT.start_pose)) > 0.5, pf


def test_a_second_fault_during_the_recovery_ends_in_the_quick_stop(tmp_path):
    s, events = _run(tmp_path, "recover", '[[event]]\nat_s = 7.0\nkind = "raise-fault"\nnode = 3\ncode = 0x7300\n')
    rc = s["recovery"]
    assert rc["outcome"].startswith("fallback"), rc
    assert [f["kind"] for f in s["faults"]][0] == "cable-break" and len(s["faults"]) >= 2, s["faults"]
    second = s["faults"][1]
    assert second["node"] == 3 and second["cycle"] >= 700, second
    # every drive quick-stopped in the second fault's cycle (supervision.py's quick_stop_all)
    qs = [e for e in events if e["kind"] == "quick_stop" and e["cycle"] == second["cycle"]]
    assert qs and qs[0]["node"] in (None, 3), qs
