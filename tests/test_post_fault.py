"""After a fault stop the run records on until the platform is at rest (controller/loop/post_fault.py).

Unit tests of the rest criterion (speed under 0.05 m/s held for 1 s) and of the recording's figures;
lockstep runs of the embedded rig with a cable break: cycles.csv goes on after the fault, with the
plant's truth, until the platform is at rest (or the limit), and run.json / events.jsonl say what
happened; without truth the run ends at the drives' stop as before; SIGTERM during the recording ends
it at once with the records kept.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
from pathlib import Path
from types import SimpleNamespace

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.commands.run import exit_code, run_embedded
from controller.loop.post_fault import LIMIT_S, REST_HOLD_S, REST_SPEED_M_S, PostFaultRecording, RestCriterion
from controller.loop.runner import RunOptions, check_options
from controller.report.budget import summary_dict
from controller.report.load import load_run
from protocol.errors import InputError
from protocol.robot import load_robot
from winch_emulator.scenario import load_scenario, parse_scenario

ROBOT = load_robot()
DT = 0.01  # 100 Hz


# ---- the rest criterion --------------------------------------------------------------------------------

def test_the_issues_criterion_is_the_default():
    assert (REST_SPEED_M_S, REST_HOLD_S, LIMIT_S) == (0.05, 1.0, 60.0)
    r = RestCriterion()
    assert (r.speed_m_s, r.hold_s) == (0.05, 1.0)


def test_at_rest_once_the_speed_stayed_under_the_threshold_for_the_hold():
    r = RestCriterion(0.05, 1.0)
    # 0.5 s fast, then slow: at rest exactly 1 s after the first slow sample (100 periods), not before
    got = [r.update(k * DT, 0.3 if k < 50 else 0.049) for k in range(300)]
    assert got.index(True) == 150 and not any(got[:150]) and all(got[150:])
    assert r.at_rest_since_s == pytest.approx(0.5) and r.rest_t_s == pytest.approx(1.5)


def test_a_fast_sample_restarts_the_hold_and_the_threshold_itself_is_not_slow():
    r = RestCriterion(0.05, 1.0)
    speeds = [0.01] * 80 + [0.05] + [0.01] * 120   # 0.05 m/s is not "under 0.05 m/s"
    got = [r.update(k * DT, v) for k, v in enumerate(speeds)]
    assert got.index(True) == 81 + 100
    r.reset()
    assert not r.update(0.0, math.nan) and r.at_rest_since_s is None  # a NaN speed is not slow


@settings(max_examples=200, deadline=None)
@given(st.lists(st.sampled_from([0.0, 0.02, 0.049, 0.05, 0.2, 1.5]), min_size=1, max_size=400))
def test_the_criterion_is_a_window_of_slow_samples(speeds):
    """At sample j: at rest iff every sample of the last 1 s (101 samples on a 10 ms grid) was slow."""
    r = RestCriterion(0.05, 1.0)
    n_hold = int(round(1.0 / DT))
    for j, v in enumerate(speeds):
        got = r.update(j * DT, v)
        want = j >= n_hold and all(s < 0.05 for s in speeds[j - n_hold:j + 1])
        assert got == want, (j, speeds[max(0, j - n_hold):j + 1])


def test_bad_criteria_are_refused():
    for args in ((0.0, 1.0), (-0.1, 1.0), (0.05, -1.0), (math.nan, 1.0)):
        with pytest.raises(ValueError):
            RestCriterion(*args)
    with pytest.raises(ValueError):
        PostFaultRecording(4, limit_s=-1.0)
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(InputError, match="post_fault_limit_s"):
            check_options(ROBOT, RunOptions(post_fault_limit_s=bad))
    check_options(ROBOT, RunOptions(post_fault_limit_s=0.0))  # 0: end when the drives have stopped


# ---- the recording, on made-up truths ------------------------------------------------------------------

def _truth(p, v, t):
    return SimpleNamespace(pose_m=np.array(p, float), velocity_m_s=np.array(v, float),
                           tensions_tower_N=np.array(t, float), mass_kg=258.6)


def _swing(k):
    """A platform dropping 0.4 m and swinging out, damped (s after the fault = k * DT)."""
    t = k * DT
    a = math.exp(-t / 0.8)
    z = 1.0 - 0.4 * (1.0 - a)                      # down to 0.6 m
    return _truth([2.0 * (1.0 - a), 0.0, z], [2.0 / 0.8 * a, 0.0, -0.4 / 0.8 * a],
                  [10e3 + 5e3 * a, 0.0, 8e3, 3e3 + 9e3 * a * (1 - a)])


def test_the_recording_starts_at_the_fault_and_ends_at_rest_with_its_figures():
    rec = PostFaultRecording(4)
    assert rec.step(0.0, 0.0, 0, False, _truth([0, 0, 1], [0, 0, 0], [1, 1, 1, 1])) is None and not rec.active
    k0 = 100
    events, k = [], 0
    while True:
        ev = rec.step((k0 + k) * DT, (k0 + k) * DT, k0 + k, True, _swing(k))
        if ev:
            events.append(ev)
        if not rec.active:
            break
        k += 1
        assert k < 6000
    assert [e[1]["step"] for e in events] == ["start", "end"]
    fig = rec.summary()
    assert fig == {k: v for k, v in events[-1][1].items() if k not in ("step", "message")}
    # the speed 2.55 exp(-t/0.8) m/s falls under 0.05 m/s at t = 0.8 ln(51) = 3.15 s; at rest 1 s later
    t_slow = 0.8 * math.log(math.hypot(2.0, 0.4) / 0.8 / 0.05)
    assert fig["outcome"] == "at rest"
    assert fig["at_rest_after_s"] == pytest.approx(t_slow, abs=DT)
    assert fig["recorded_s"] == pytest.approx(t_slow + 1.0, abs=DT)
    assert fig["fault_cycle"] == k0 and fig["fault_t_s"] == pytest.approx(k0 * DT)
    end = _swing(k)
    assert fig["pose_end_m"] == pytest.approx(list(end.pose_m)) and fig["lowest_z_m"] == pytest.approx(end.pose_m[2])
    assert fig["displacement_m"] == pytest.approx(math.dist(end.pose_m, [0.0, 0.0, 1.0]))
    assert fig["peak_speed_m_s"] == pytest.approx(math.hypot(2.0, 0.4) / 0.8)
    assert fig["peak_tensions_tower_N"] == pytest.approx([15e3, 0.0, 8e3, 3e3 + 9e3 * 0.25], rel=1e-3)
    assert fig["peak_tension_N"] == pytest.approx(15e3) and fig["peak_tension_cable"] == 1
    assert "at rest" in events[-1][1]["message"] and "lowest z 0.6" in events[-1][1]["message"]
    json.dumps(events)  # (events.jsonl)


def test_the_limit_a_stop_request_and_lost_truth_end_the_recording():
    moving = _truth([0, 0, 1], [0.3, 0, 0], [1, 0, 1, 1])
    rec = PostFaultRecording(4, limit_s=2.0)
    n = 0
    while rec.step(n * DT, n * DT, n, True, moving) is None or rec.active:
        n += 1
    assert rec.summary()["outcome"] == "time limit" and n == 200
    assert rec.summary()["speed_end_m_s"] == pytest.approx(0.3)

    rec = PostFaultRecording(4)
    rec.step(0.0, 0.0, 0, True, moving)
    assert rec.step(DT, DT, 1, True, moving, "terminated")[1]["outcome"] == "terminated" and not rec.active

    rec = PostFaultRecording(4)
    rec.step(0.0, 0.0, 0, True, moving)
    outs = [rec.step(k * DT, k * DT, k, True, None) for k in range(1, 120)]
    ends = [e for e in outs if e is not None]
    assert len(ends) == 1 and ends[0][1]["outcome"] == "truth lost" and ends[0][1]["recorded_s"] == pytest.approx(1.01)


def test_a_rearm_ends_the_recording_and_a_later_fault_is_recorded_anew():
    moving = _truth([0, 0, 1], [0.3, 0, 0], [1, 0, 1, 1])
    rec = PostFaultRecording(4)
    rec.step(0.0, 0.0, 0, True, moving)
    assert rec.step(DT, DT, 1, False, moving)[1]["outcome"] == "rearmed"
    assert rec.step(2 * DT, 2 * DT, 2, False, moving) is None
    assert rec.step(3 * DT, 3 * DT, 3, True, moving)[1]["step"] == "start" and rec.active
    assert rec.summary()["outcome"] == "rearmed"  # (the summary keeps the first)
    assert rec.finish()[1]["outcome"] == "run ended" and not rec.active and rec.recordings == 2


@pytest.mark.parametrize("outcome", ["at rest", "time limit", "interrupted", "terminated", "truth lost",
                                     "rearmed", "run ended"])
@pytest.mark.parametrize("with_truth", [True, False])
def test_every_outcome_has_a_message_and_json_figures(outcome, with_truth):
    """The end's event is written from the cycle loop: its message and figures must never raise."""
    rec = PostFaultRecording(4)
    tr = _truth([0, 0, 1], [0.3, 0, 0], [1, 0, 1, 1]) if with_truth else None
    rec.step(0.0, 0.0, 0, True, tr)
    rec.step(DT, DT, 1, True, tr)
    rec.rest.rest_t_s = DT if outcome == "at rest" and with_truth else None  # (the branch, not the physics)
    rec.rest.at_rest_since_s = 0.0 if outcome == "at rest" and with_truth else None
    kind, detail = rec._end(DT, outcome)
    assert kind == "post_fault" and detail["outcome"] == outcome and isinstance(detail["message"], str)
    json.loads(json.dumps(detail, allow_nan=False))
    if not with_truth:
        assert detail["lowest_z_m"] is None and detail["peak_tension_N"] is None and detail["pose_end_m"] is None


# ---- on the embedded rig (lockstep) --------------------------------------------------------------------

def _event(kind, at, **kw):
    body = "".join(f"{k} = {json.dumps(v)}\n" for k, v in kw.items())
    return f"[[event]]\nat_s = {at}\nkind = \"{kind}\"\n{body}\n"


def _run(tmp_path, plant, break_at, node=2, hooks=None, **kw):
    base = dict(rate_hz=100.0, duration_s=30.0, paced=False, realtime=False, log_dir=str(tmp_path), run_id="run")
    base.update(kw)
    sc = parse_scenario(_event("break-cable", break_at, node=node), ROBOT)
    s, ctl = run_embedded(ROBOT, RunOptions(**base), rig_hooks=hooks, plant=plant, scenario=sc)
    with open(Path(s["run_dir"]) / "cycles.csv") as f:
        rows = list(csv.DictReader(f))
    events = [json.loads(line) for line in open(Path(s["run_dir"]) / "events.jsonl")]
    return s, rows, events


def _col(rows, name):
    return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])


def _check_figures_against_the_rows(s, rows, events):
    """The summary's figures are those of cycles.csv's truth from the fault's cycle on."""
    fig = s["post_fault"]
    cyc = _col(rows, "cycle")
    after = cyc >= fig["fault_cycle"]
    z = _col(rows, "true_z")[after]
    assert np.all(np.isfinite(z)), "a cycle after the fault without truth"
    assert fig["lowest_z_m"] == pytest.approx(float(z.min()), abs=1e-12)
    assert fig["pose_end_m"] == pytest.approx([_col(rows, c)[-1] for c in ("true_x", "true_y", "true_z")], abs=1e-12)
    for i in range(4):
        assert fig["peak_tensions_tower_N"][i] == pytest.approx(float(_col(rows, f"tension_true_{i + 1}")[after].max()))
    assert fig["peak_tensions_tower_N"][1] == 0.0  # the broken cable
    # the run's last cycle is the recording's end, recorded_s after the fault
    assert cyc[-1] - fig["fault_cycle"] == pytest.approx(fig["recorded_s"] / 0.01, abs=1e-6)
    assert s["cycles"] == len(rows)
    pf = [e for e in events if e["kind"] == "post_fault"]
    assert [e["detail"]["step"] for e in pf] == ["start", "end"]
    assert pf[0]["cycle"] == fig["fault_cycle"] == s["faults"][0]["cycle"]
    assert pf[1]["cycle"] == cyc[-1] and pf[1]["detail"]["outcome"] == fig["outcome"]
    # the drives hold after the stop: the same target in each drive's RPDO in every cycle once they are done
    phase = _col(rows, "phase")
    done = int(np.count_nonzero(phase == 4))
    assert phase[-1] == 4 and done > 1
    held = _rpdos(s["run_dir"])[-done:]
    for cob in range(0x201, 0x205):
        assert all(cob in h for h in held), hex(cob)   # (every cycle's frames, the last one's too: drain_echoes)
        targets = {h[cob][2:6] for h in held}
        assert len(targets) == 1, (hex(cob), targets)
    # the cycle times of the recording after the stop (every drive stopped) are counted apart from those
    # of the controlled cycles, in the summary and in the report's budget
    t = _col(rows, "t_cycle_us")
    ts, tc = s["cycle_time_stopped_us"], s["cycle_time_us"]
    assert ts["cycles"] == done
    assert ts["p50"] == pytest.approx(float(np.percentile(t[phase == 4], 50)))
    assert tc["p99"] == pytest.approx(float(np.percentile(t[phase != 4], 99)))
    assert tc["max"] == pytest.approx(float(t[phase != 4].max()))
    bud = summary_dict(load_run(s["run_dir"]))
    assert bud["cycles_stopped"] == done and bud["stages"]["cycle"]["n"] == len(rows) - done


def _rpdos(run_dir):
    """The controller's RPDOs (COB-ID -> data) sent after each SYNC, in order, from can.log."""
    out, cur = [], None
    for m in can.LogReader(str(Path(run_dir) / "can.log")):
        if m.is_rx:
            continue
        if m.arbitration_id == 0x080:
            if cur:
                out.append(cur)
            cur = {}
        elif cur is not None and 0x201 <= m.arbitration_id <= 0x204:
            cur[m.arbitration_id] = bytes(m.data)
    if cur:
        out.append(cur)
    return out


def test_static_plant_cable_break_records_until_at_rest(tmp_path):
    s, rows, events = _run(tmp_path, "static", 1.0)
    assert s["stop_reason"] == "fault" and exit_code(s) == 3 and s["faults"][0]["kind"] == "cable-break"
    fig = s["post_fault"]
    assert fig["outcome"] == "at rest", fig
    _check_figures_against_the_rows(s, rows, events)
    # at rest: the plant's speed under 0.05 m/s in each of the last 1 s of cycles, and the run went
    # on past the drives' stop for it (the run ended there before)
    v = np.sqrt(sum(_col(rows, c) ** 2 for c in ("true_vx", "true_vy", "true_vz")))
    assert np.all(v[-101:] < 0.05)
    stop = next(e["cycle"] for e in events if e["kind"] == "stop")
    assert _col(rows, "cycle")[-1] >= stop + 90


def test_dynamic_plant_cable_break_records_the_swing_up_to_the_limit(tmp_path):
    # the platform swings on the three remaining cables for far longer than this 3 s limit
    s, rows, events = _run(tmp_path, "dynamic", 1.0, post_fault_limit_s=3.0)
    assert s["stop_reason"] == "fault" and exit_code(s) == 3 and s["faults"][0]["kind"] == "cable-break"
    fig = s["post_fault"]
    assert fig["outcome"] == "time limit" and fig["recorded_s"] == pytest.approx(3.0)
    assert fig["speed_end_m_s"] > 0.05 and fig["peak_speed_m_s"] > 0.3
    _check_figures_against_the_rows(s, rows, events)
    # the swing is in cycles.csv: the platform sank below where it was at the fault
    assert fig["lowest_z_m"] < fig["pose_at_fault_m"][2] - 0.05
    assert "still moving" in next(e for e in events if e["kind"] == "post_fault" and e["detail"]["step"] == "end")[
        "detail"]["message"]


def test_without_truth_the_run_ends_when_the_drives_have_stopped(tmp_path):
    def no_truth(rig, adapter, ctl):
        ctl.truth = None  # what a run on a bus sees (real drives, an emulator in another process)

    s, rows, events = _run(tmp_path, "dynamic", 1.0, hooks=no_truth)
    assert s["stop_reason"] == "fault" and exit_code(s) == 3
    assert s["post_fault"] is None and not [e for e in events if e["kind"] == "post_fault"]
    stop = next(e["cycle"] for e in events if e["kind"] == "stop")
    assert _col(rows, "cycle")[-1] == stop  # the last cycle is the one the drives were done in
    assert np.all(np.isnan(_col(rows, "true_z")))


def test_sigterm_during_the_recording_ends_it_at_once_and_keeps_the_records(tmp_path):
    seen = {"after": 0}

    def term_later(rig, adapter, ctl):
        truth = ctl.truth

        def wrapped(n):
            tr = truth(n)
            g = getattr(ctl, "group", None)
            if g is not None and g.done:
                seen["after"] += 1
                if seen["after"] == 30:  # 30 cycles into the recording after the drives' stop
                    os.kill(os.getpid(), signal.SIGTERM)
            return tr

        ctl.truth = wrapped

    s, rows, events = _run(tmp_path, "dynamic", 1.0, hooks=term_later)
    fig = s["post_fault"]
    assert fig["outcome"] == "terminated" and s["stop_reason"] == "fault" and exit_code(s) == 3
    stop = next(e["cycle"] for e in events if e["kind"] == "stop")
    cyc = _col(rows, "cycle")
    assert stop + 29 <= cyc[-1] <= stop + 31  # ended in the cycle the signal came in
    _check_figures_against_the_rows(s, rows, events)
    run = json.loads((Path(s["run_dir"]) / "run.json").read_text())
    assert run["summary"]["post_fault"]["outcome"] == "terminated"
    assert signal.getsignal(signal.SIGTERM) is not None  # (the runner put the old handler back)


@pytest.mark.slow
def test_dynamic_plant_cable_1_breaks_at_rest_at_the_centre_recorded_until_at_rest_or_60_s(tmp_path):
    """The issue's (0, 0, 1) row: the platform at rest there, cable 1 breaks, every drive quick-stopped."""
    robot = ROBOT.with_overrides(["effector.start_pose_m=[0,0,1]"])
    traj = tmp_path / "hold.csv"
    traj.write_text("0,0,1\n")
    sc = load_scenario(Path(__file__).parent / "safety_scenarios" / "cable_1_break_at_rest.toml", robot)
    opts = RunOptions(rate_hz=100.0, paced=False, realtime=False, log_dir=str(tmp_path), run_id="centre",
                      trajectory=str(traj), feedforward=True, mass_estimation=True, damping=True)
    s, _ = run_embedded(robot, opts, plant="dynamic", scenario=sc)
    with open(Path(s["run_dir"]) / "cycles.csv") as f:
        rows = list(csv.DictReader(f))
    fig = s["post_fault"]
    assert s["faults"][0]["kind"] == "cable-break" and s["faults"][0]["node"] == 1
    assert fig["outcome"] in ("at rest", "time limit")
    assert fig["recorded_s"] <= 60.0 + 1e-9
    if fig["outcome"] == "time limit":
        assert fig["recorded_s"] == pytest.approx(60.0)
    cyc = _col(rows, "cycle")
    after = cyc >= fig["fault_cycle"]
    assert np.all(np.isfinite(_col(rows, "true_z")[after]))
    assert fig["lowest_z_m"] == pytest.approx(float(_col(rows, "true_z")[after].min()), abs=1e-12)
    # above the pond all along, swinging out towards the remaining towers' triangle (docs/cable-break.md:
    # lowest z 0.54 m 0.7 s after the break, z 0.86 m 20 s after it, still moving at 60 s)
    assert 0.0 < fig["lowest_z_m"] < 1.0
    i20 = int(np.nonzero(cyc == fig["fault_cycle"] + 2000)[0][0])
    assert 0.5 < _col(rows, "true_z")[i20] < 1.0
    assert fig["displacement_m"] > 0.5
