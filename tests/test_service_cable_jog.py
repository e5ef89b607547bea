"""The cable jog (each cable's length rate; needs no reference): its motion
(controller/service/cable_jog.py), the request's parsing (codec), the control thread's refusals
(control.py), `cablebot ctl jog --cable N RATE`, the state table's entries."""

from __future__ import annotations

import math

import pytest

from controller.commands.ctl import cable_rates, request_of
from controller.service import codec, states as S
from controller.service.cable_jog import CableJog
from controller.service.codec import Request, parse_request
from controller.service.control import Control
from controller.service.jobs import SNAP_INDEX, ServiceLoop
from controller.service.motion import JOG_HOLD_S, OnlineMotion
from protocol.errors import InputError
from protocol.robot import load_robot

from test_service_server import server  # noqa: F401 - the fixture (a control socket in `starting`)

DT = 0.01
CPM = 1000.0   # counts per metre (a round number: the test's, not the robot's)
TAUT = [8000.0] * 4


def _jog(**kw) -> CableJog:
    p = dict(n=4, v_max=0.2, a_max=0.5, j_max=2.0, counts_per_metre=CPM, low_N=2500.0, high_N=50000.0)
    p.update(kw)
    return CableJog(**p)


def _run(cj: CableJog, t0: float, t1: float, tensions=TAUT, renew=None):
    """Cycles from t0 to t1 (renewing with ``renew`` each cycle when given); the last state and the
    cycle at which the jog reported its rest."""
    t, at_rest = t0, None
    while t < t1 - 1e-9:
        t += DT
        if renew is not None:
            cj.command(t, renew, tensions)
        if cj.update(t, tensions) == "stopped" and at_rest is None:
            at_rest = t
    return cj.state_at(t), at_rest


# ---- the motion -------------------------------------------------------------------------------------------

def test_a_jog_not_renewed_comes_to_rest_after_its_hold_and_moves_only_its_cable():
    cj = _jog()
    cj.command(0.0, [0.05, 0.0, 0.0, 0.0], TAUT)
    (p, v, _a), at_rest = _run(cj, 0.0, 3.0)
    assert at_rest is not None and JOG_HOLD_S < at_rest < 1.5
    assert not cj.active and v == [0.0] * 4
    # paid out (positive), less than the rate times the time to rest
    assert 0.0 < p[0] < 0.05 * at_rest
    assert p[1:] == [0.0, 0.0, 0.0]


def test_a_renewed_jog_holds_its_rate_and_its_targets_follow_the_length():
    cj = _jog()
    hold = [1000, 2000, 3000, 4000]
    cj.command(0.0, [0.0, -0.1, 0.0, 0.0], TAUT)
    assert cj.targets(0.0, hold) == hold          # the base: the targets held when it began
    (p, v, _a), at_rest = _run(cj, 0.0, 2.0, renew=[0.0, -0.1, 0.0, 0.0])
    assert at_rest is None and cj.active
    assert v[1] == pytest.approx(-0.1, abs=1e-9)  # at its rate, reeled in
    tg = cj.targets(2.0, [0, 0, 0, 0])            # (the base stays the first one)
    assert tg[1] == round(2000 + p[1] * CPM) and tg[0] == 1000 and tg[2:] == [3000, 4000]
    assert p[1] < -0.15                           # 2 s at 0.1 m/s less the ramp up
    cj.stop(2.0)
    (p2, v2, _a), at_rest = _run(cj, 2.0, 3.5)
    assert at_rest is not None and v2 == [0.0] * 4 and p2[1] < p[1]


def test_the_rate_is_bounded_by_the_speed_limit_and_the_profile_is_continuous():
    cj = _jog(v_max=0.1)
    cj.command(0.0, [1.0, 0.0, 0.0, -1.0], TAUT)
    assert cj.asked == [0.1, 0.0, 0.0, -0.1]
    last = cj.state_at(0.0)
    t = 0.0
    for _ in range(200):
        t += DT
        cj.command(t, [1.0, 0.0, 0.0, -1.0], TAUT)
        cj.update(t, TAUT)
        p, v, a = cj.state_at(t)
        assert all(abs(x) <= 0.1 + 1e-9 for x in v) and all(abs(x) <= 0.5 + 1e-9 for x in a)
        assert all(abs(p[i] - last[0][i]) <= 0.1 * DT + 1e-9 for i in range(4))
        last = (p, v, a)


def test_the_load_cells_bound_it_a_slack_cable_is_not_paid_out_an_overloaded_robot_not_reeled_in():
    cj = _jog()
    slack = [2400.0, 8000.0, 8000.0, 8000.0]       # cable 1 at or below the floor
    cj.command(0.0, [0.05, 0.05, 0.0, -0.05], slack)
    assert cj.rates == [0.0, 0.05, 0.0, -0.05] and "cable 1" in cj.limited[0]
    cj.command(0.0, [-0.05, 0.0, 0.0, 0.0], slack)  # reeling it in is how it comes back
    assert cj.rates == [-0.05, 0.0, 0.0, 0.0]
    high = [8000.0, 8000.0, 51000.0, 8000.0]
    cj.command(0.0, [-0.05, 0.05, 0.0, 0.0], high)  # reeling any cable in raises every tension
    assert cj.rates == [0.0, 0.05, 0.0, 0.0]
    cj.command(0.0, [0.0, 0.0, 0.05, 0.0], [8000.0, 8000.0, math.nan, 8000.0])  # no reading: not moved
    assert cj.rates == [0.0, 0.0, 0.0, 0.0]
    # while it runs: a cable that reaches the floor comes to rest, the others go on
    cj = _jog()
    cj.command(0.0, [0.05, 0.05, 0.0, 0.0], TAUT)
    _run(cj, 0.0, 0.5, renew=[0.05, 0.05, 0.0, 0.0])
    _run(cj, 0.5, 2.0, tensions=slack, renew=[0.05, 0.05, 0.0, 0.0])
    _p, v, _a = cj.state_at(2.0)
    assert v[0] == 0.0 and v[1] == pytest.approx(0.05)


def test_one_rate_per_cable():
    with pytest.raises(ValueError, match="3 cable rates for 4 cables"):
        _jog().command(0.0, [0.1, 0.0, 0.0], TAUT)


# ---- the request, the client, the table ---------------------------------------------------------------------

def test_the_request_carries_either_a_velocity_or_cable_rates():
    r = parse_request(b'{"id": 1, "cmd": "jog", "args": {"cable_m_s": [0.05, 0, 0, -0.02]}}')
    assert isinstance(r, Request) and r.args == {"cable_m_s": [0.05, 0.0, 0.0, -0.02]}
    for args, why in (('{"cable_m_s": [0.1], "velocity_m_s": [0, 0, 0]}', "either"), ("{}", "either"),
                      ('{"cable_m_s": []}', "1 to 64"), ('{"cable_m_s": 0.1}', "list"),
                      ('{"cable_m_s": [0.1, "x"]}', "finite"), ('{"cable_m_s": [0.1, NaN]}', "finite"),
                      ('{"cable_m_s": [' + ",".join(["0"] * 65) + "]}", "1 to 64")):
        e = parse_request(('{"id": 2, "cmd": "jog", "args": ' + args + "}").encode())
        assert isinstance(e, codec.Error) and e.code == codec.BAD_REQUEST and why in e.message, (args, e)


def test_ctl_jog_cable_names_a_cable_and_its_rate():
    assert request_of("jog", ["--cable", "2", "0.05", "--for", "1.5"]) == ("jog", {"cables": [(2, 0.05)]}, 1.5)
    assert request_of("jog", ["--cable", "1", "-0.02", "--cable", "4", "0.01"])[1] == {"cables": [(1, -0.02), (4, 0.01)]}
    assert cable_rates([(2, 0.05)], 4) == [0.0, 0.05, 0.0, 0.0]
    for words in (["--cable", "2"], ["--cable", "0", "0.1"], ["--cable", "x", "0.1"], ["--cable", "2", "fast"],
                  ["--cable", "2", "0.1", "--cable", "2", "0.2"], ["--cable", "2", "0.1", "3"],
                  ["--cable", "2", "inf"]):
        with pytest.raises(InputError):
            request_of("jog", words)
    with pytest.raises(InputError, match="4 cables"):
        cable_rates([(5, 0.1)], 4)


def test_the_table_lets_a_cable_jog_run_in_needs_reference_only():
    m = S.StateMachine(state=S.NEEDS_REFERENCE)
    assert m.fire(S.START_JOB) is None
    assert m.fire(S.JOG_CABLE) == S.NEEDS_REFERENCE and m.fire(S.JOG_CABLE_DONE) == S.NEEDS_REFERENCE
    assert m.fire(S.REFERENCED) == S.IDLE
    for st in (S.IDLE, S.MOVING, S.PAUSED, S.STOPPING, S.FAULTED, S.STARTING):
        assert S.StateMachine(state=st).fire(S.JOG_CABLE) is None


# ---- the control thread's refusals ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def robot():
    return load_robot(None)


def _control(robot, tmp_path, state: str, **fields) -> Control:
    from controller.mechanics.model import RobotModel

    svc = ServiceLoop(robot, OnlineMotion(robot.start_pose, 0.5, 0.5, 0.1), str(tmp_path), 100.0)
    snap = list(svc.snapshot)
    snap[SNAP_INDEX["state"]] = state
    snap[SNAP_INDEX["x"]], snap[SNAP_INDEX["y"]], snap[SNAP_INDEX["z"]] = robot.start_pose
    for k, v in fields.items():
        snap[SNAP_INDEX[k]] = v
    svc.snapshot = tuple(snap)
    return Control(svc, RobotModel.from_description(robot))


def _req(cmd, args, rid=1):
    return Request(rid, cmd, args)


def test_needs_reference_takes_a_cable_jog_but_no_cartesian_one(robot, tmp_path):
    c = _control(robot, tmp_path, S.NEEDS_REFERENCE)
    r = c.handle(_req("jog", {"velocity_m_s": [0.05, 0.0, 0.0]}))
    assert not r["ok"] and r["error"]["code"] == codec.REFUSED and "cable_m_s" in r["error"]["message"]
    r = c.handle(_req("jog", {"cable_m_s": [0.05, 0.0, 0.0]}))
    assert not r["ok"] and "4 cables" in r["error"]["message"]
    assert not c.svc.inbox
    r = c.handle(_req("jog", {"cable_m_s": [0.05, 0.0, 0.0, 0.0]}))
    assert r["ok"] and c.svc.inbox[-1] == ("jog", {"cable_m_s": [0.05, 0.0, 0.0, 0.0]}, r["result"]["job"])
    job = r["result"]["job"]
    r2 = c.handle(_req("jog", {"cable_m_s": [0.05, 0.0, 0.0, 0.0]}, 2))   # a renewal: the same job
    assert r2["ok"] and r2["result"]["job"] == job and len(c.svc.inbox) == 2
    r = c.handle(_req("jog", {"velocity_m_s": [0.0, 0.05, 0.0]}, 3))
    assert not r["ok"]
    c.job_ended(job)
    r = c.handle(_req("goto", {"pose_m": [-3.0, -3.5, 1.0]}, 4))           # still no reference
    assert not r["ok"] and "needs-reference" in r["error"]["message"]


def test_a_cable_jog_is_refused_while_a_job_runs_or_the_service_is_not_at_rest(robot, tmp_path):
    for state, fields in ((S.MOVING, {"job_id": 7, "job_kind": "goto"}), (S.PAUSED, {"job_id": 7, "job_kind": "path"}),
                          (S.STOPPING, {"job_id": 7, "job_kind": "goto"}), (S.FAULTED, {}), (S.STARTING, {})):
        c = _control(robot, tmp_path, state, **fields)
        r = c.handle(_req("jog", {"cable_m_s": [0.05, 0.0, 0.0, 0.0]}))
        assert not r["ok"] and r["error"]["code"] == codec.REFUSED, (state, r)
        assert not c.svc.inbox
    c = _control(robot, tmp_path, S.IDLE)
    assert c.handle(_req("jog", {"velocity_m_s": [0.05, 0.0, 0.0]}))["ok"]      # a Cartesian jog runs
    r = c.handle(_req("jog", {"cable_m_s": [0.05, 0.0, 0.0, 0.0]}, 2))
    assert not r["ok"] and "Cartesian jog runs" in r["error"]["message"]
    c = _control(robot, tmp_path, S.NEEDS_REFERENCE, job_id=3, job_kind="jog")  # (weighing: the loop refuses)
    r = c.handle(_req("jog", {"cable_m_s": [0.05, 0.0, 0.0, 0.0]}))
    assert not r["ok"] and r["error"]["code"] == codec.REFUSED
    c = _control(robot, tmp_path, S.IDLE)
    r = c.handle(_req("jog", {"cable_m_s": [0.0, 0.0, -0.05, 0.0]}))   # referenced: the Cartesian jog's
    assert not r["ok"] and "velocity_m_s" in r["error"]["message"] and not c.svc.inbox


def test_ctl_jog_cable_over_the_socket(server, capsys):  # noqa: F811
    from controller.cli import main

    sock = str(server.path)
    assert main(["ctl", "--socket", sock, "jog", "--cable", "2", "0.05"]) == 3     # refused: starting
    assert "starting" in capsys.readouterr().err
    assert main(["ctl", "--socket", sock, "jog", "--cable", "0", "0.05"]) == 2     # bad input
