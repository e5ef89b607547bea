"""The service's state machine table (controller/service/states.py)."""

from __future__ import annotations

import pytest

from controller.service import states as S
from controller.service.codec import STATES as CONTRACT_STATES


def test_the_states_are_the_contracts():
    assert S.STATES == CONTRACT_STATES


def test_every_state_is_reachable_from_starting_and_faulted_from_every_other():
    seen, todo = {S.STARTING}, [S.STARTING]
    while todo:
        s = todo.pop()
        for (st, _e), nxt in S.TRANSITIONS.items():
            if st == s and nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    assert seen == set(S.STATES)
    for s in S.STATES:
        if s != S.FAULTED:
            assert S.TRANSITIONS[(s, S.FAULT)] == S.FAULTED


def test_a_job_cycle_records_each_transition():
    log = []
    m = S.StateMachine(lambda a, b, e, d: log.append((a, b, e)))
    assert m.fire(S.READY) == S.IDLE
    assert m.fire(S.START_JOB) == S.MOVING
    assert m.fire(S.PAUSE) == S.PAUSED
    assert m.fire(S.PAUSE) is None          # not twice: refused, nothing recorded
    assert m.fire(S.RESUME) == S.MOVING
    assert m.fire(S.JOB_DONE) == S.IDLE
    assert log == [("starting", "idle", "ready"), ("idle", "moving", "start-job"), ("moving", "paused", "pause"),
                   ("paused", "moving", "resume"), ("moving", "idle", "job-done")]
    assert m.transitions == 5


@pytest.mark.parametrize("event", [S.START_JOB, S.PAUSE, S.RESUME, S.REFERENCED, S.JOB_DONE])
def test_faulted_accepts_only_reset(event):
    m = S.StateMachine(state=S.FAULTED)
    assert m.fire(event) is None and m.state == S.FAULTED
    assert set(m.events_from()) == {S.RESET, S.RESET_UNREFERENCED}


def test_needs_reference_starts_no_job_until_referenced():
    m = S.StateMachine(state=S.STARTING)
    m.fire(S.UNREFERENCED)
    assert m.state == S.NEEDS_REFERENCE
    assert m.fire(S.START_JOB) is None
    assert m.fire(S.REFERENCED) == S.IDLE and m.fire(S.START_JOB) == S.MOVING


def test_an_unknown_state_is_refused():
    with pytest.raises(ValueError):
        S.StateMachine(state="dancing")
