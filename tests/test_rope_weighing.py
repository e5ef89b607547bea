"""The payload weighed in the loop with the ropes' modes (controller/loop/rope_weighing.py,
``cablebot run --weighing rope-modes``).

- The weigher alone, fed the static equilibrium's lengths and tensions along a quasi-static move: the
  model's mass is weighed through the modes' rebuilds, and in lockstep each rebuild is applied exactly
  ``due_cycles`` after it was asked for (so a lockstep run is reproducible).
- On the embedded rig (dynamic plant, lockstep, `cablebot run`'s defaults but the weighing) along 8 m
  lanes from rest: 50 kg picked up while moving through the pond's centre is weighed within 2 kg 2 s
  after it is aboard (the release: without it, up to 4.8 kg short from then on) and the
  wrench's mass follows the weighed one; from rest at the west end, where the default weighing's mass
  drifts and its supervision stops the run, the weighed mass holds.
- The options it needs are checked before anything is built (exit 2).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from protocol.errors import InputError
from protocol.robot import load_robot

from controller.loop.rope_weighing import RopeModeWeighing, WeighingParams
from controller.loop.runner import RunOptions, check_options
from controller.mechanics.ipk import ConsistentIPK
from controller.mechanics.model import RobotModel

ROBOT = load_robot()
MODEL = RobotModel.from_description(ROBOT)
START = (-36.0, -11.0, 1.5)   # the sweep's second lane at the pond's west end (tests/test_sweep_oracles.py)


def _static(ipk, pose):
    """The static equilibrium's unstretched lengths (m) and tower tensions (N) at ``pose`` (the model's mass)."""
    r = ipk.solve(np.asarray(pose, dtype=float))
    assert r.converged
    L = np.array(r.lengths_m, dtype=float)
    return L, np.hypot(np.asarray(r.H_N), np.asarray(r.V_N) + MODEL.w * L)


def test_the_models_mass_is_weighed_through_the_rebuilds_each_applied_at_its_due_cycle():
    ipk = ConsistentIPK(MODEL, "exact")
    p = WeighingParams(rebuild_m=0.3, due_cycles=15)
    w = RopeModeWeighing(MODEL, 0.01, START, (0.5 * MODEL.mass, 3.0 * MODEL.mass), p, wait=True)
    try:
        asked, applied, masses = [], [], []
        for k in range(3200):
            # 1.2 m east in 30 s, smoothly, then held. (Slow: the filter's known input, the static pose's
            # acceleration, rings the modes as the plant's ropes would ring, and these static tensions do
            # not; at 0.12 m/s^2 the weighed mass moves by 0.9 kg, here by < 0.1.)
            s = min(k * 0.01, 30.0)
            x = START[0] + 1.2 * (s / 30.0 - math.sin(2.0 * math.pi * s / 30.0) / (2.0 * math.pi))
            L, T = _static(ipk, (x, START[1], START[2]))
            before_due, before = w._due, w.rebuilds
            w.step(L, T, True)
            if before_due < 0 <= w._due:
                asked.append(k)
            if w.rebuilds > before:
                applied.append(k)
            masses.append(w.mass_kg)
        assert w.rebuild_failures == 0 and w.fpk_failures == 0
        assert len(applied) >= 3, (asked, applied)              # 1.2 m at 0.3 m a rebuild
        assert applied == [a + p.due_cycles for a in asked[:len(applied)]], (asked, applied)
        # built where the platform was when asked: the carried modes' pose is the static pose then
        assert abs(w.filter.pose_m[0] - START[0] - 1.2) < 0.35
        m = np.array(masses[5:])
        assert np.all(np.isfinite(m))
        # no payload, no ring: the model's mass, through the modes' rebuilds
        assert np.max(np.abs(m - MODEL.mass)) < 0.2, float(np.max(np.abs(m - MODEL.mass)))
    finally:
        w.close()
    assert not w._builder._thread.is_alive()


def test_the_weighing_options_are_refused_where_they_cannot_work():
    base = dict(mass_estimation=True, method="consistent")
    check_options(ROBOT, RunOptions(weighing="rope-modes", **base))
    with pytest.raises(InputError, match="--weighing bogus"):
        check_options(ROBOT, RunOptions(weighing="bogus", **base))
    with pytest.raises(InputError, match="needs --mass-estimation on"):
        check_options(ROBOT, RunOptions(weighing="rope-modes", mass_estimation=False))
    with pytest.raises(InputError, match="not with --rope-identification on"):
        check_options(ROBOT, RunOptions(weighing="rope-modes", rope_identification=True, **base))
    stiff = ROBOT.with_overrides(["cable.axial_stiffness_N=inf"])
    with pytest.raises(InputError, match="axial_stiffness_N is inf"):
        check_options(stiff, RunOptions(weighing="rope-modes", **base))


CENTRE = (-8.0, 0.0, 1.5)     # 8 m east from here passes the pond's centre


def _lane_run(tmp_path, weighing, payload_kg=50.0, duration_s=9.0, start=START):
    """``duration_s`` along a lane 8 m east from ``start`` with ``payload_kg`` picked up at 2 s over 1 s
    (0: none); running rows, summary, controller."""
    from controller.commands.run import run_embedded
    from winch_emulator.scenario import load_scenario

    traj = tmp_path / "lane.csv"
    traj.write_text(f"{start[0]},{start[1]},{start[2]}\n{start[0] + 8.0},{start[1]},{start[2]}\n")
    scen_path = tmp_path / "pick.toml"
    scen_path.write_text(f'[[event]]\nat_s = 2.0\nkind = "payload"\nmass_kg = {payload_kg}\nramp_s = 1.0\n'
                         if payload_kg else "")
    robot = ROBOT.with_overrides([f"effector.start_pose_m=[{start[0]}, {start[1]}, {start[2]}]"])
    opts = RunOptions(rate_hz=100.0, duration_s=duration_s, trajectory=str(traj), paced=False, realtime=False,
                      log_dir=str(tmp_path), run_id=weighing, feedforward=True, mass_estimation=True, damping=True,
                      weighing=weighing, post_fault_limit_s=0.0)
    scen = load_scenario(str(scen_path), robot) if payload_kg else None
    summary, ctl = run_embedded(robot, opts, plant="dynamic", scenario=scen)
    with open(Path(summary["run_dir"]) / "cycles.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "1"]
    return rows, summary, ctl


def _col(rows, name):
    return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])


def test_fifty_kg_picked_up_while_moving_is_weighed_within_2_kg_2_s_after_it_is_aboard(tmp_path):
    # The biases' random walk alone (2 N/s^0.5) is slow to take up 50 kg (~130 N a cable): without the
    # release (measured, both releases made no-ops) the weighed mass is up to 4.8 kg short from 2 s after.
    rows, summary, ctl = _lane_run(tmp_path, "rope-modes", 50.0, 9.0, CENTRE)
    assert summary["stop_reason"] == "finished", summary["faults"]
    t = _col(rows, "t_s")
    t = t - t[0]
    mw, mt = _col(rows, "mass_weighed_kg"), _col(rows, "mass_true_kg")
    assert np.all(np.isfinite(mw[t > 0.5]))
    arrived = t[int(np.flatnonzero(mt > ROBOT.mass + 1.0)[0])]       # the payload's first kilogram aboard
    aboard = t[int(np.flatnonzero(mt >= ROBOT.mass + 50.0 - 1e-6)[0])]
    before = (t > 0.5) & (t < arrived)
    assert np.max(np.abs(mw[before] - mt[before])) < 2.0
    after = t >= aboard + 2.0
    assert after.sum() > 200
    assert np.max(np.abs(mw[after] - mt[after])) < 2.0, float(np.max(np.abs(mw[after] - mt[after])))
    ws = summary["weighing"]
    assert ws["source"] == "rope-modes" and ws["releases"] >= 1 and ws["rebuilds"] >= 5
    assert ws["rebuild_failures"] == 0
    # the wrench's mass is the weighed one's low-pass (payload.mass_filter_s), not the estimator's
    cyc = ctl.cycle
    assert cyc.weigher is not None
    lp, a = mw[0], cyc._mass_alpha
    for v in mw[1:]:
        lp += a * (v - lp)
    assert abs(cyc.mass_used - lp) < 0.5, (cyc.mass_used, lp)
    assert not cyc.weigher._builder._thread.is_alive()   # the helper is stopped with the run


def test_from_rest_at_the_west_end_the_weighing_holds_the_mass_where_the_estimators_drifts(tmp_path):
    # Measured on the default weighing: the payload estimator's mass drifts from 258.6 to 243 kg in the
    # first 1.9 s of this lane and its supervision stops the run (an `estimator` fault); the ropes'
    # ringing at the start from rest is what the modes carry.
    rows, summary, _ = _lane_run(tmp_path, "rope-modes", 0.0, 6.0, START)
    assert summary["stop_reason"] == "finished", summary["faults"]
    t = _col(rows, "t_s")
    t = t - t[0]
    mw = _col(rows, "mass_weighed_kg")[t > 0.5]
    assert np.all(np.isfinite(mw))
    assert np.max(np.abs(mw - ROBOT.mass)) < 3.0, float(np.max(np.abs(mw - ROBOT.mass)))
