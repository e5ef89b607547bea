"""A cable jog in `needs-reference` on the embedded rig (`cablebot serve`, static plant, paced at
100 Hz), through the socket: the named cable's length moves (its drive's RPDO targets in can.log),
the others' do not, it stops when not renewed and at a `stop`, the state stays `needs-reference`, and `reference`
at the pose the robot came to ends it in `idle` (the operator's way to the dock)."""

from __future__ import annotations

import time

import pytest

from protocol.robot import load_robot
from protocol.units import scaling_from_robot
from service_harness import Serve, dist_mm, events, rpdo_targets

pytestmark = [pytest.mark.slow, pytest.mark.paced]

RATE = 0.05   # m/s, cable 1 paid out
#: How often the client renews a jog, s: a pendant's or a joystick's rate, well inside the jog's 0.3 s
#: hold. (Renewing as fast as the socket answers fills the loop's command queue, which takes at most 4
#: a cycle: the contract's `busy`.)
RENEW_S = 0.05


def test_a_cable_jog_in_needs_reference_moves_its_cable_stops_when_not_renewed_or_stopped(tmp_path):
    robot = load_robot(None)
    nodes = list(robot.node_ids)
    cpm = scaling_from_robot(robot).counts_per_metre
    srv = Serve(tmp_path, tmp_path / "state")
    try:
        c, s = srv.up()
        assert s["state"] == "needs-reference"
        c.ok("subscribe", {"rate_hz": 5})
        p0 = s["truth"]["pose_m"]
        # one request, never renewed: it holds its rate for 0.3 s and comes to rest by itself
        job = c.ok("jog", {"cable_m_s": [RATE, 0.0, 0.0, 0.0]})["job"]
        assert c.wait_job(job, 15)["outcome"] == "done"
        s = c.status()
        assert s["state"] == "needs-reference" and s["job"] is None and s["reference"] is None
        k_done = s["cycle"]
        c.wait(lambda s: s["cycle"] >= k_done + 50, 20, what="0.5 s at rest")
        # renewed for 1.5 s of the rig's time: it goes on at its rate
        job = c.ok("jog", {"cable_m_s": [RATE, 0.0, 0.0, 0.0]})["job"]
        k_start = c.status()["cycle"]
        while c.status()["cycle"] < k_start + 150:
            time.sleep(RENEW_S)
            assert c.ok("jog", {"cable_m_s": [RATE, 0.0, 0.0, 0.0]})["job"] == job
            assert c.status()["state"] == "needs-reference"
        assert c.wait_job(job, 15)["outcome"] == "done"
        s = c.status()
        k_end = s["cycle"]
        c.wait(lambda s: s["cycle"] >= k_end + 50, 20, what="0.5 s after the jog")
        moved = s["truth"]["pose_m"]
        assert dist_mm(moved, p0) > 5.0   # the robot went somewhere the lengths alone tell
        # cable 3 reeled in, renewed, then `stop`: it comes to rest at once, outcome stopped
        job = c.ok("jog", {"cable_m_s": [0.0, 0.0, -RATE, 0.0]})["job"]
        k_start = c.status()["cycle"]
        while c.status()["cycle"] < k_start + 50:
            time.sleep(RENEW_S)
            c.ok("jog", {"cable_m_s": [0.0, 0.0, -RATE, 0.0]})
        c.ok("stop")
        assert c.wait_job(job, 15)["outcome"] == "stopped"
        assert c.status()["state"] == "needs-reference"
        # the dock's procedure: the pose surveyed there given, the service idle
        c.ok("reference", {"pose_m": c.status()["truth"]["pose_m"]})
        s = c.wait(lambda s: s["state"] == "idle", 20, what="idle after the reference")
        assert s["reference"]["source"] == "set" and dist_mm(s["pose_m"], s["truth"]["pose_m"]) <= 10.0
        c.close()
    finally:
        rc = srv.terminate()
    assert rc == 0, srv.err()
    run = srv.run_dir()
    trans = [(e["detail"]["from"], e["detail"]["to"], e["detail"]["event"]) for e in events(run) if e["kind"] == "service"]
    k_ref = next(e["cycle"] for e in events(run) if e["kind"] == "service" and e["detail"]["event"] == "referenced")
    sent = rpdo_targets(run)
    # One RPDO per drive per cycle from cycle 0 (the index is the cycle). Up to the reference weighed the
    # service holds the targets (and its jogs move them); from there the IPK's lengths at the pose given,
    # rounded to counts, take over: within a count of where the cables were (1 count = 24 um).
    assert all(len(v) == len(sent[nodes[0]]) for v in sent.values())
    targets = {n: v[:k_ref] for n, v in sent.items()}
    for n in nodes:
        assert max(abs(x - targets[n][-1]) for x in sent[n][k_ref:]) <= 1, (n, sorted(set(sent[n][k_ref:]))[:5])
    for n in (nodes[1], nodes[3]):
        assert len(set(targets[n])) == 1, (n, sorted(set(targets[n]))[:5])   # only cables 1 and 3 moved
    t3 = targets[nodes[2]]
    steps3 = [b - a for a, b in zip(t3, t3[1:])]
    assert all(-RATE / 100.0 * cpm - 1 <= d <= 0 for d in steps3)   # reeled in, at most its rate
    assert 0 < t3[0] - t3[-1] < RATE * 1.0 * cpm   # 0.5 s at its rate and the stop's ramp
    t1 = targets[nodes[0]]
    steps = [b - a for a, b in zip(t1, t1[1:])]
    assert all(d >= 0 for d in steps)    # paid out, never reeled in
    assert all(d <= RATE / 100.0 * cpm + 1 for d in steps)   # at most its rate's step per cycle (+1: rounding)
    moves = [i for i, d in enumerate(steps) if d]
    # two motions: the short one (not renewed) and the renewed one, each ending at rest
    gaps = [b - a for a, b in zip(moves, moves[1:]) if b - a > 20]
    assert len(gaps) == 1, gaps
    split = next(i for a, i in zip(moves, moves[1:]) if i - a > 20)
    short = t1[split] - t1[moves[0]]
    long = t1[moves[-1] + 1] - t1[split]
    assert 0 < short < RATE * 0.6 * cpm            # 0.3 s at 0.05 m/s and its ramps: under 30 mm
    assert long > RATE * 1.2 * cpm > 2 * short     # 1.5 s renewed: over 60 mm
    assert t1[-1] == t1[moves[-1] + 1]             # at rest after it, until the reference
    assert trans.count(("needs-reference", "needs-reference", "jog-cable")) == 3
    assert trans.count(("needs-reference", "needs-reference", "jog-cable-done")) == 3
    assert ("needs-reference", "idle", "referenced") in trans
