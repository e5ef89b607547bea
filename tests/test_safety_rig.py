"""Lockstep integration tests of the safety supervision: one per detection, each with a scenario file
(tests/safety_scenarios/), on the embedded rig (the static twin, and the dynamic plant where
parametrised), measured from the run folder.

``python tests/test_safety_rig.py OUT_DIR`` runs every detection once and prints the latency
table (event -> quick stop, cycles and ms) measured from the run folders it writes.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from controller.commands.run import exit_code, run_embedded
from controller.loop.runner import RunOptions
from protocol.cia402 import CW_QUICK_STOP, State
from protocol.robot import load_robot
from winch_emulator.scenario import load_scenario

HERE = Path(__file__).parent / "safety_scenarios"
QS = int(State.QUICK_STOP_ACTIVE)
RATE = 100.0
#: Each detection on the static twin and on the dynamic (MoorDyn) plant.
PLANTS = ("static", "dynamic")
PERIOD_MS = 1000.0 / RATE


def run_scenario(tmp, name, run_id=None, sets=(), plant_sets=(), plant="static", duration_s=30.0, hooks=None, **kw):
    robot = load_robot(overrides=list(sets))
    plant_robot = robot.with_overrides(list(plant_sets), flag="--plant-set")
    scenario = load_scenario(HERE / f"{name}.toml", plant_robot) if name else None
    # The detections are measured up to the stop; the platform's outcome after it (recorded until at
    # rest, up to 60 s) is tests/test_post_fault.py's: 1 s of it here.
    kw.setdefault("post_fault_limit_s", 1.0)
    opts = RunOptions(rate_hz=RATE, duration_s=duration_s, paced=False, realtime=False, log_dir=str(tmp),
                      run_id=run_id or name or "run", **kw)
    summary, ctl = run_embedded(robot, opts, rig_hooks=hooks, plant_robot=plant_robot, plant=plant, scenario=scenario)
    return summary, ctl


def rows_of(run_dir):
    with open(Path(run_dir) / "cycles.csv") as f:
        return list(csv.DictReader(f))


def events_of(run_dir):
    return [json.loads(line) for line in open(Path(run_dir) / "events.jsonl")]


def col(rows, name):
    return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])


def all_quick_stopped(rows, after):
    """First cycle >= ``after`` in which every drive reports QUICK STOP ACTIVE (its TPDO of that SYNC)."""
    for r in rows:
        c = int(r["cycle"])
        if c >= after and all(int(r[f"state_{i}"]) == QS for i in range(1, 5)):
            return c
    return None


def quick_stop_rpdos(run_dir):
    """The cycle-ordered list of (index of the SYNC before, {cob: controlword}) of the controller's RPDOs."""
    out, syncs, cur = [], 0, {}
    for m in can.LogReader(str(Path(run_dir) / "can.log")):
        if m.is_rx:
            continue
        if m.arbitration_id == 0x080:
            if cur:
                out.append((syncs, cur))
            cur = {}
            syncs += 1
        elif 0x201 <= m.arbitration_id <= 0x204:
            cur[m.arbitration_id] = int.from_bytes(m.data[:2], "little")
    return out


def latency(run_dir, event_cycle):
    """(fault cycle, cycles from the event to the quick-stop command, to every drive in QUICK STOP ACTIVE)."""
    ev = events_of(run_dir)
    qs = [e for e in ev if e["kind"] == "quick_stop"]
    assert qs, "no quick stop"
    c_cmd = qs[0]["cycle"]
    c_all = all_quick_stopped(rows_of(run_dir), c_cmd)
    return c_cmd, c_cmd - event_cycle, (None if c_all is None else c_all - event_cycle)


def first_fault(summary):
    assert summary["stop_reason"] == "fault", summary["stop_reason"]
    return summary["faults"][0]


# ---- the detections ------------------------------------------------------------------------------------

def cable_break(tmp, plant="static"):
    s, _ = run_scenario(tmp, "cable_break", plant=plant)
    rows = rows_of(s["run_dir"])
    t2 = col(rows, "tension_true_2")
    c_break = int(rows[int(np.nonzero(t2 == 0.0)[0][0])]["cycle"])
    return s, c_break


@pytest.mark.parametrize("plant", PLANTS)
def test_cable_break_is_named_and_every_drive_quick_stopped_within_50_ms(tmp_path, plant):
    s, c_break = cable_break(tmp_path, plant)
    f = first_fault(s)
    assert f["kind"] == "cable-break" and f["node"] == 2, f
    assert exit_code(s) == 3
    c_cmd, d_cmd, d_all = latency(s["run_dir"], c_break)
    assert d_all is not None and d_all * PERIOD_MS <= 50.0, (c_break, c_cmd, d_all)
    # the quick stop went to every drive in one cycle, in the RPDOs after the detection's SYNC
    rp = dict(quick_stop_rpdos(s["run_dir"]))
    stopped = [cws for _, cws in sorted(rp.items()) if all(not cw & CW_QUICK_STOP for cw in cws.values())]
    assert stopped and sorted(stopped[0]) == [0x201, 0x202, 0x203, 0x204]
    # only the broken cable is blamed; the run folder says so on the events timeline
    assert {g["node"] for g in s["faults"]} == {2}
    faults = [e for e in events_of(s["run_dir"]) if e["kind"] == "fault"]
    assert faults[0]["detail"]["kind"] == "cable-break"


def frozen_encoder(tmp, name="frozen_encoder", node=1, plant="static"):
    s, _ = run_scenario(tmp, name, plant=plant)
    rows = rows_of(s["run_dir"])
    L = col(rows, f"length_meas_{node}")
    f = s["faults"][0] if s["faults"] else None
    end = f["cycle"] if f else len(rows) - 1
    # the freeze: the first cycle from which the reading stays the same up to the detection
    c = end
    while c > 0 and L[c - 1] == L[end]:
        c -= 1
    return s, int(rows[c]["cycle"]) + 1  # the first repeated reading


@pytest.mark.parametrize("plant", PLANTS)
@pytest.mark.parametrize("name, node", [("frozen_encoder", 1), ("frozen_encoder_slow", 2)])
def test_a_frozen_encoder_during_motion_is_named_within_half_a_second(tmp_path, name, node, plant):
    s, c_freeze = frozen_encoder(tmp_path, name, node, plant)
    f = first_fault(s)
    assert f["kind"] == "encoder" and f["node"] == node, f
    c_cmd, d_cmd, d_all = latency(s["run_dir"], c_freeze)
    assert 0 < d_cmd * PERIOD_MS <= 500.0
    assert exit_code(s) == 3


def slack(tmp):
    # the load cells read 11 kN low (a mis-calibrated amplifier), i.e. what slack cables show
    s, _ = run_scenario(tmp, "slack", plant_sets=["load_cell.offset_N=-11000"])
    ev = events_of(s["run_dir"])
    c_run = [e for e in ev if e["kind"] == "start" and e["detail"].get("step") == "motion"][0]["cycle"]
    return s, c_run


def test_slack_is_named_within_its_debounce_plus_one_cycle(tmp_path):
    from controller.loop.safety import SafetyLimits

    s, c_run = slack(tmp_path)
    f = first_fault(s)
    assert f["kind"] == "slack", f
    lim = SafetyLimits.from_robot(load_robot(), 1.0 / RATE)
    # the readings are below slack_N from the first cycle of the motion phase
    assert f["cycle"] - c_run + 1 <= lim.slack_cycles + 1


def overload(tmp, plant="static"):
    s, _ = run_scenario(tmp, "overload", sets=["tension.max_N=17000"], plant=plant)
    rows = rows_of(s["run_dir"])
    T = np.array([col(rows, f"tension_meas_{i}") for i in range(1, 5)])
    over = np.nonzero((T > 17000).any(axis=0))[0]
    return s, int(rows[int(over[0])]["cycle"])


@pytest.mark.parametrize("plant", PLANTS)
def test_overload_is_named_within_its_debounce_plus_one_cycle(tmp_path, plant):
    from controller.loop.safety import SafetyLimits

    s, c_over = overload(tmp_path, plant)
    f = first_fault(s)
    assert f["kind"] == "overload", f
    lim = SafetyLimits.from_robot(load_robot(overrides=["tension.max_N=17000"]), 1.0 / RATE)
    assert f["cycle"] - c_over + 1 <= lim.overload_cycles + 1
    assert exit_code(s) == 3


def capacity(tmp, plant="static"):
    """The event: the plant's true mass, plus the margin, passes the path's capacity (the fault's reason)."""
    import re

    from controller.loop.safety import SafetyLimits

    s, _ = run_scenario(tmp, "payload_capacity", plant=plant)
    rows = rows_of(s["run_dir"])
    m = col(rows, "mass_true_kg")
    cap = float(re.search(r"carries at most (\d+) kg", s["faults"][0]["reason"]).group(1)) if s["faults"] else np.inf
    margin = SafetyLimits.from_robot(load_robot(), 1.0 / RATE).capacity_margin
    over = np.nonzero(m * (1.0 + margin) > cap)[0]
    return s, int(rows[int(over[0])]["cycle"]) if over.size else -1


@pytest.mark.parametrize("plant", PLANTS)
def test_a_growing_payload_is_stopped_for_capacity_before_any_overload(tmp_path, plant):
    s, c_start = capacity(tmp_path, plant)
    f = first_fault(s)
    assert f["kind"] == "capacity" and f["node"] is None, f
    assert "waypoint" in f["reason"] and "tension.max_N" in f["reason"]
    rows = rows_of(s["run_dir"])
    Ttrue = np.array([col(rows, f"tension_true_{i}") for i in range(1, 5)])
    Tmax = load_robot().tension_max
    assert np.nanmax(Ttrue) < Tmax  # it never came to the overload
    assert exit_code(s) == 3


def test_a_payload_beyond_the_path_capacity_is_refused_before_motion(tmp_path):
    seen = []

    def hooks(rig, adapter, ctl):
        orig = adapter.handle

        def handle(msg):
            if 0x201 <= msg.arbitration_id <= 0x204:
                seen.append(int.from_bytes(msg.data[:2], "little"))
            orig(msg)

        adapter.handle = handle

    s, _ = run_scenario(tmp_path, None, run_id="refused", plant_sets=["effector.mass_kg=1900"], hooks=hooks)
    assert s["stop_reason"] == "refused"
    f = s["faults"][0]
    assert f["kind"] == "capacity" and "refused" in f["reason"] and "waypoint" in f["reason"]
    assert exit_code(s) == 3
    assert seen == []  # not one RPDO: no drive was enabled


def test_cablebot_run_exits_3_when_a_safety_check_refuses_to_move_the_robot(tmp_path):
    import os
    import subprocess

    proc = subprocess.run([sys.executable, "-m", "controller", "run", "--lockstep", "--no-realtime", "--no-report",
                           "--plant", "static", "--plant-set", "effector.mass_kg=1900", "--log-dir", str(tmp_path),
                           "--run-id", "cli", "--json"], capture_output=True, text=True, timeout=300,
                          env=dict(os.environ), cwd=str(tmp_path))
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    err = [ln for ln in proc.stderr.splitlines() if ln.startswith("cablebot run:")]
    assert len(err) == 1 and "capacity" in err[0] and "waypoint" in err[0]
    summary = json.loads(proc.stdout)
    assert summary["faults"][0]["kind"] == "capacity" and summary["stop_reason"] == "refused"


def estimator(tmp, plant="static"):
    # winch 2's tower 5 m from where the model has it: lengths and tensions cannot agree
    # with the payload estimator (cablebot run's default): it latches the load cells out, and the
    # safety supervision stops the run (with mass estimation off see test_an_fpk_that_finds_no_pose...)
    s, _ = run_scenario(tmp, "estimator_anchor", plant_sets=["winch.2.anchor_m=[-42.393,28.323,7.6]"], plant=plant,
                        mass_estimation=True, feedforward=True, damping=True)
    ev = events_of(s["run_dir"])
    c_run = [e for e in ev if e["kind"] == "start" and e["detail"].get("step") == "motion"][0]["cycle"]
    return s, c_run


@pytest.mark.parametrize("plant", PLANTS)
def test_an_inconsistent_estimate_is_a_run_wide_estimator_fault(tmp_path, plant):
    s, c_run = estimator(tmp_path, plant)
    f = first_fault(s)
    assert f["kind"] == "estimator" and f["node"] is None, f
    assert (f["cycle"] - c_run) * PERIOD_MS <= 1000.0
    assert exit_code(s) == 3


def test_an_fpk_that_finds_no_pose_is_a_run_wide_estimator_fault(tmp_path):
    """Tower 2 stands 10 m from where the model has it: the FPK finds no pose at the measured lengths
    and tensions in any cycle, so the NIS window stays empty; the blind estimator is a fault of its own."""
    s, _ = run_scenario(tmp_path, "estimator_anchor", plant_sets=["winch.2.anchor_m=[-38.0,25.0,7.6]"], plant="static")
    f = first_fault(s)
    assert f["kind"] == "estimator" and f["node"] is None and "no pose measurement" in f["reason"], f
    assert exit_code(s) == 3


# ---- the latency table ------------------------------------------------------------------------------

def latency_table(out: Path) -> str:
    out.mkdir(parents=True, exist_ok=True)
    lines = ["| detection | plant | scenario | event (cycle) | fault named | quick stop commanded | every drive in QUICK STOP ACTIVE |",
             "|---|---|---|---|---|---|---|"]

    def add(label, scen, s, c_event, plant):
        f = s["faults"][0]
        c_cmd, d_cmd, d_all = latency(s["run_dir"], c_event)
        lines.append(f"| `{f['kind']}` {('node ' + str(f['node'])) if f['node'] else '(run-wide)'} | {plant} | {scen} | {label} ({c_event}) "
                     f"| cycle {f['cycle']} | +{d_cmd} cycles ({d_cmd * PERIOD_MS:.0f} ms) | "
                     + (f"+{d_all} cycles ({d_all * PERIOD_MS:.0f} ms) |" if d_all is not None else "- |"))

    for plant in PLANTS:
        s, c = cable_break(out / f"break-{plant}", plant)
        add("tension of cable 2 falls to 0", "cable_break.toml", s, c, plant)
    for plant in PLANTS:
        s, c = frozen_encoder(out / f"enc1-{plant}", "frozen_encoder", 1, plant)
        add("drive 1's reading stops (0.4 m/s)", "frozen_encoder.toml", s, c, plant)
    for plant in PLANTS:
        s, c = frozen_encoder(out / f"enc2-{plant}", "frozen_encoder_slow", 2, plant)
        add("drive 2's reading stops (0.03 m/s)", "frozen_encoder_slow.toml", s, c, plant)
    for plant in PLANTS:
        s, c = overload(out / f"over-{plant}", plant)
        add("a reading above 17 kN", "overload.toml, --set tension.max_N=17000", s, c, plant)
    s, c = slack(out / "slack")
    add("motion starts with readings under 1.5 kN", "slack.toml, --plant-set load_cell.offset_N=-11000", s, c, "static")
    for plant in PLANTS:
        s, c = estimator(out / f"est-{plant}", plant)
        add("motion starts (anchor 2 is 5 m off)", "estimator_anchor.toml, --plant-set winch.2.anchor_m=...", s, c, plant)
    for plant in PLANTS:
        s, c = capacity(out / f"cap-{plant}", plant)
        rows = rows_of(s["run_dir"])
        f = s["faults"][0]
        m = col(rows, "mass_true_kg")
        Tt = np.nanmax([col(rows, f"tension_true_{i}") for i in range(1, 5)])
        shown = f["reason"].split("show ", 1)[1].split(" kg", 1)[0]
        cap = f["reason"].split("at most ", 1)[1].split(" kg", 1)[0]
        lines.append(f"| `capacity` (run-wide) | {plant} | payload_capacity.toml | payload growing 100 kg/s from 2 s | cycle {f['cycle']}: "
                     f"true mass {m[f['cycle']]:.0f} kg, load cells {shown} kg (+10 %) > {cap} kg the rest of the path carries "
                     f"| before the event: highest true tension {Tt / 1000:.1f} kN < tension.max_N "
                     f"{load_robot().tension_max / 1000:.1f} kN | - |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(latency_table(Path(sys.argv[1] if len(sys.argv) > 1 else "logs/safety-latency")))
