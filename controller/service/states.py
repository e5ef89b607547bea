"""The service's state machine, as a table (like CiA 402's in protocol/cia402.py).

States (cli.md): ``starting`` (configuring, enabling, checking the reference), ``needs-reference``
(enabled and holding, the reference unknown: nothing moves until ``reference X Y Z`` but the
operator's cable jog, which needs no pose),
``idle`` (holding, referenced: jobs may start), ``moving`` (a job's motion), ``paused`` (a job
come to rest on its path, jerk-limited, holding), ``stopping`` (the running job coming to rest, to
end; also the controlled stop on SIGTERM), ``faulted`` (the drives stopped by a fault or an
``estop``: only ``status`` and ``reset``).

:data:`TRANSITIONS` maps (state, event) to the next state; an event that is not in the table for
the current state is refused (:meth:`StateMachine.fire` returns None and changes nothing). Every
transition is handed to the ``record`` callback (the runner's recorder: one ``state`` line in
events.jsonl each).
"""

from __future__ import annotations

from typing import Any, Callable

STARTING, NEEDS_REFERENCE, IDLE, MOVING, PAUSED, STOPPING, FAULTED = (
    "starting", "needs-reference", "idle", "moving", "paused", "stopping", "faulted")
STATES = (STARTING, NEEDS_REFERENCE, IDLE, MOVING, PAUSED, STOPPING, FAULTED)

# events
READY = "ready"                  # enabled and holding, the reference known (persisted or the start pose)
UNREFERENCED = "unreferenced"    # enabled and holding, the reference not known
REFERENCED = "referenced"        # `reference X Y Z` (or park's) set the reference at rest
START_JOB = "start-job"          # a job's motion begins
PAUSE = "pause"
RESUME = "resume"
STOP = "stop"                    # `stop`, or the controlled stop: come to rest, then end
JOB_DONE = "job-done"            # the job arrived (or its jog came to rest); nothing queued
NEXT_JOB = "next-job"            # the job arrived, the next one starts
AT_REST = "at-rest"              # stopping: come to rest
FAULT = "fault"                  # a safety fault, a drive fault, an estop
RESET = "reset"                  # the operator's reset, every cause gone
RESET_UNREFERENCED = "reset-unreferenced"  # the same, before any reference was set
JOG_CABLE = "jog-cable"          # a cable jog (each cable's length rate) begins: needs no reference
JOG_CABLE_DONE = "jog-cable-done"  # a cable jog in needs-reference came to rest (the reference still unknown)

_ANY_BUT_FAULTED = (STARTING, NEEDS_REFERENCE, IDLE, MOVING, PAUSED, STOPPING)

TRANSITIONS: dict[tuple[str, str], str] = {
    (STARTING, READY): IDLE,
    (STARTING, UNREFERENCED): NEEDS_REFERENCE,
    (NEEDS_REFERENCE, REFERENCED): IDLE,
    # the operator's way to the dock before `reference`: the state stays needs-reference, the jog its job
    (NEEDS_REFERENCE, JOG_CABLE): NEEDS_REFERENCE,
    (NEEDS_REFERENCE, JOG_CABLE_DONE): NEEDS_REFERENCE,
    (IDLE, REFERENCED): IDLE,
    (IDLE, START_JOB): MOVING,
    (MOVING, PAUSE): PAUSED,
    (PAUSED, RESUME): MOVING,
    (MOVING, STOP): STOPPING,
    (PAUSED, STOP): STOPPING,
    (IDLE, STOP): STOPPING,
    (NEEDS_REFERENCE, STOP): STOPPING,
    (MOVING, JOB_DONE): IDLE,
    (MOVING, NEXT_JOB): MOVING,
    (STOPPING, AT_REST): IDLE,
    (FAULTED, RESET): IDLE,
    (FAULTED, RESET_UNREFERENCED): NEEDS_REFERENCE,
    **{(s, FAULT): FAULTED for s in _ANY_BUT_FAULTED},
}

#: States in which the drives hold still (a job may start, a reference be set, the reference persisted).
AT_REST_STATES = (NEEDS_REFERENCE, IDLE)
#: States in which a job is running (its motion or its rest on the path).
JOB_STATES = (MOVING, PAUSED, STOPPING)


class StateMachine:
    """The current state and the table; ``record(from, to, event, detail)`` is called on each change."""

    def __init__(self, record: Callable[[str, str, str, Any], None] | None = None, state: str = STARTING) -> None:
        if state not in STATES:
            raise ValueError(f"state {state!r}: expected one of {STATES}")
        self.state = state
        self.record = record
        self.transitions = 0

    def allowed(self, event: str) -> bool:
        return (self.state, event) in TRANSITIONS

    def fire(self, event: str, detail: Any = None) -> str | None:
        """Take the transition of ``event``; the new state, or None (refused: not in the table)."""
        nxt = TRANSITIONS.get((self.state, event))
        if nxt is None:
            return None
        prev, self.state = self.state, nxt
        self.transitions += 1
        if self.record is not None:
            self.record(prev, nxt, event, detail)
        return nxt

    def events_from(self, state: str | None = None) -> list[str]:
        """The events the table accepts in ``state`` (default: the current one)."""
        s = self.state if state is None else state
        return [e for (st, e) in TRANSITIONS if st == s]
