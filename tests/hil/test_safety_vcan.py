"""Safety supervision on vcan: a cable break played by the emulator process (``python -m winch_emulator
--scenario FILE``) is named by the controller process (``cablebot run --interface socketcan``) as
``cable-break`` of that drive, every drive is quick-stopped in one cycle, and ``cablebot run`` exits 3.

At the guest's 4 Hz the break debounce (20 ms) is one cycle: the break is named in the cycle its
TPDO first shows the collapsed load cell, or the next (a TPDO can straddle a SYNC on a real bus).
"""

from __future__ import annotations

import signal

import pytest

from hil_support import read_cycles, read_events, run_dir_from_json
from test_scenarios import NODES, PERIOD_S, PROC_TIMEOUT_S, RUNNING, _controller, _emulator, _no_traceback
from protocol.cia402 import State
from protocol.robot import load_robot

pytestmark = pytest.mark.vcan

ROBOT = load_robot()
SLACK_N = float(ROBOT.section("tension")["slack_N"])
BREAK_NODE = NODES[1]
#: The break, s after every drive is in OPERATION ENABLED: a few periods into the motion.
BREAK_AT_S = 8.0 * PERIOD_S


def _run_break(tmp_path, name: str, *controller_args: str):
    """The emulator process playing the break of BREAK_NODE at BREAK_AT_S, the controller process
    (``cablebot run``, its extra arguments) until it exits: 3 (a fault stop) without a traceback in
    either. Returns (run.json's summary, the run's folder)."""
    scenario = tmp_path / "break.toml"
    scenario.write_text(f'[[event]]\nat_s = {BREAK_AT_S!r}\nkind = "break-cable"\nnode = {BREAK_NODE}\n')
    emulator = _emulator(tmp_path / "emulator", "--scenario", str(scenario))
    ctl = _controller(tmp_path, name, 120.0, "--skip-preflight", *controller_args)
    try:
        rc = ctl.wait(PROC_TIMEOUT_S)
    finally:
        if ctl.popen.poll() is None:
            ctl.stop(signal.SIGKILL)
        emulator.stop(signal.SIGINT)
    _no_traceback(ctl)
    _no_traceback(emulator)
    assert rc == 3, ctl.describe()
    return run_dir_from_json(ctl.stdout())


def test_a_cable_break_on_the_emulator_process_is_named_and_stops_every_drive(vcan0, tmp_path):
    summary, run_dir = _run_break(tmp_path, "break")
    f = summary["faults"][0]
    assert summary["stop_reason"] == "fault" and f["kind"] == "cable-break" and f["node"] == BREAK_NODE, summary
    rows = read_cycles(run_dir)
    col = f"tension_meas_{NODES.index(BREAK_NODE) + 1}"
    # the first cycle of the motion (or after) whose reading collapsed; its row already records the
    # quick stop (phase 2) when the break is named in that very cycle
    k0 = next(int(r["cycle"]) for r in rows if r["phase"] == RUNNING)
    c_break = next(int(r["cycle"]) for r in rows
                   if int(r["cycle"]) >= k0 and r[col] != "" and float(r[col]) < SLACK_N)
    assert 0 <= f["cycle"] - c_break <= 2, (c_break, f)
    # the quick stop: one event, and every drive in QUICK STOP ACTIVE within a few cycles of it
    events = read_events(run_dir)
    qs = [e for e in events if e["kind"] == "quick_stop"]
    assert qs and qs[0]["cycle"] == f["cycle"]
    qs_code = str(int(State.QUICK_STOP_ACTIVE))
    stopped = [int(r["cycle"]) for r in rows
               if int(r["cycle"]) >= f["cycle"] and all(r[f"state_{i}"] == qs_code for i in range(1, len(NODES) + 1))]
    assert stopped and stopped[0] - c_break <= 5, (c_break, stopped[:3])


def test_a_cable_break_with_the_recovery_ends_recovered_on_the_remaining_cables(vcan0, tmp_path):
    """The same break with ``[safety] cable_break_response = "recover"`` (controller/loop/recovery.py):
    only the broken cable's drive is quick-stopped; the controller, with nothing but its own estimate on
    the three remaining cables (the emulator is another process: no truth), moves them to a target they
    can hold (or holds their lengths where every target would pay a cable out), sees the platform at
    rest there and stops the drives: recovered, above the pond."""
    summary, run_dir = _run_break(tmp_path, "recover", "--set", "safety.cable_break_response=recover")
    assert [f["kind"] for f in summary["faults"]] == ["cable-break"] and summary["faults"][0]["node"] == BREAK_NODE
    rec = summary["recovery"]
    assert rec is not None and rec["outcome"] == "recovered", rec
    h_min = float(ROBOT.section("safety")["recovery_height_m"])
    assert rec["pose_m"][2] >= h_min - 0.05 and rec["recovered_after_s"] is not None, rec
    rows = read_cycles(run_dir)
    assert any(r["phase"] == "5" for r in rows)   # the recovery ran (phase 5)
    # the broken cable's drive alone was quick-stopped at the break: the others stayed enabled then
    k = summary["faults"][0]["cycle"]
    broken = NODES.index(BREAK_NODE)
    qs, oe = str(int(State.QUICK_STOP_ACTIVE)), str(int(State.OPERATION_ENABLED))
    row = next(r for r in rows if int(r["cycle"]) >= k and r[f"state_{broken + 1}"] == qs)
    assert int(row["cycle"]) - k <= 5, (k, row["cycle"])
    assert all(row[f"state_{i + 1}"] == oe for i in range(len(NODES)) if i != broken), row
    events = read_events(run_dir)
    assert [e for e in events if e["kind"] == "recovery" and e["detail"].get("step") == "recovered"]
