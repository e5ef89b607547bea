"""Lockstep integration tests: the controller against the emulated drives and plant on the virtual bus."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from controller.commands.run import run_embedded
from controller.loop.runner import RunOptions
from protocol import objects as obj
from protocol.cia402 import CW_QUICK_STOP, STATUSWORD_DECODE, State, decode_statusword
from protocol.errors import InputError
from protocol.robot import load_robot

ROBOT = load_robot()


def _opts(tmp_path, **kw):
    base = dict(rate_hz=100.0, duration_s=1.0, paced=False, realtime=False, log_dir=str(tmp_path), run_id="run")
    base.update(kw)
    return RunOptions(**base)


def _at_sync(n_sync, action):
    """rig_hooks: run ``action(rig)`` at the n-th SYNC the rig sees (counted from the first)."""
    def hooks(rig, adapter, ctl):
        count = [0]
        orig = rig.sync

        def sync():
            count[0] += 1
            if count[0] == n_sync:
                action(rig)
            orig()

        rig.sync = sync
    return hooks


def _frames(run_dir):
    return list(can.LogReader(str(Path(run_dir) / "can.log")))


def _rows(run_dir):
    with open(Path(run_dir) / "cycles.csv") as f:
        return list(csv.DictReader(f))


def test_a_drive_fault_quick_stops_every_drive_in_the_same_cycle(tmp_path):
    summary, ctl = run_embedded(ROBOT, _opts(tmp_path, duration_s=3.0),
                                rig_hooks=_at_sync(120, lambda rig: rig.write_hook(1, obj.HOOK_RAISE_FAULT, obj.EMCY_OVERCURRENT)))
    assert summary["stop_reason"] == "fault"
    assert summary["faults"][0]["node"] == 2
    assert f"EMCY 0x{obj.EMCY_OVERCURRENT:04X}" in summary["faults"][0]["reason"], summary["faults"]
    frames = _frames(summary["run_dir"])
    rows = _rows(summary["run_dir"])
    # The log's SYNCs: the configuration's first, then one per cycle of cycles.csv (lockstep: none
    # skipped). The RPDOs between two SYNCs are that cycle's.
    syncs = [k for k, m in enumerate(frames) if not m.is_rx and m.arbitration_id == 0x080]
    n_config = len(syncs) - len(rows)
    assert n_config > 0 and [int(r["cycle"]) for r in rows] == list(range(len(rows)))

    def rpdos_of(cycle):
        k0 = syncs[n_config + cycle]
        k1 = syncs[n_config + cycle + 1] if n_config + cycle + 1 < len(syncs) else len(frames)
        return {m.arbitration_id: int.from_bytes(m.data[:2], "little") for m in frames[k0:k1]
                if not m.is_rx and 0x201 <= m.arbitration_id <= 0x204}

    # The fault was raised at the rig's 120th SYNC: the drive's faulted statusword answers that SYNC,
    # and the controller names it in that cycle, or in the next when the answer came after its wait
    # (a loaded machine: the emulator's thread shares the GIL).
    c = summary["faults"][0]["cycle"]
    c_raised = 120 - 1 - n_config
    assert c in (c_raised, c_raised + 1), (c, c_raised)
    over = obj.EMCY_OVERCURRENT.to_bytes(2, "little")
    first = next(k for k, m in enumerate(frames) if m.is_rx and (
        (m.arbitration_id == 0x082 and m.data[:2] == over) or (
            m.arbitration_id == 0x182 and decode_statusword(int.from_bytes(m.data[:2], "little")) in (
                State.FAULT, State.FAULT_REACTION_ACTIVE))))
    assert first >= syncs[n_config + c_raised]   # (the drive did not fault before the hook)
    if c == c_raised + 1:  # named a cycle later only because that cycle's read had not seen it
        assert int(rows[c_raised]["state_2"]) not in (State.FAULT, State.FAULT_REACTION_ACTIVE), \
            "the controller read the faulted statusword, yet named the fault a cycle late"
    # In the cycle that names it, every drive's RPDO has the quick-stop bit cleared; in the cycle
    # before, every drive ran with quick stop inactive.
    now, before = rpdos_of(c), rpdos_of(c - 1)
    assert sorted(now) == sorted(before) == [0x201, 0x202, 0x203, 0x204]
    assert all(not cw & CW_QUICK_STOP for cw in now.values()), {hex(k): hex(v) for k, v in now.items()}
    assert all(cw & CW_QUICK_STOP for cw in before.values()), {hex(k): hex(v) for k, v in before.items()}
    # and before the fault, the drives were running
    assert any(r["phase"] == "1" for r in rows) and rows[-1]["phase"] == "4"


def test_heartbeat_loss_is_detected_within_its_timeout(tmp_path):
    summary, ctl = run_embedded(ROBOT, _opts(tmp_path, duration_s=3.0),
                                rig_hooks=_at_sync(100, lambda rig: rig.write_hook(2, obj.HOOK_HEARTBEAT_STOP, 1)))
    assert summary["stop_reason"] == "fault"
    f = summary["faults"][0]
    assert f["node"] == 3 and "heartbeat" in f["reason"]
    timeout_cycles = ROBOT.section("bus")["drive_heartbeat_timeout_ms"] / 10.0
    last_hb = ctl.io.hb_cycle[2]
    late = f["cycle"] - last_hb
    assert timeout_cycles < late <= timeout_cycles + 1
    # the others kept their heartbeat: only drive 3 is blamed
    assert {g["node"] for g in summary["faults"]} == {3}


def test_a_silent_drive_is_lost_after_the_tpdo_timeout_and_alone_blamed(tmp_path):
    from controller.loop.supervision import TPDO_TIMEOUT_PERIODS

    summary, ctl = run_embedded(ROBOT, _opts(tmp_path, duration_s=3.0),
                                rig_hooks=_at_sync(100, lambda rig: rig.write_hook(1, obj.HOOK_TPDO_DROP_PER_MILLE, 1000)))
    assert summary["stop_reason"] == "fault"
    assert {f["node"] for f in summary["faults"]} == {2}
    f = summary["faults"][0]
    assert f"no TPDO for {TPDO_TIMEOUT_PERIODS + 1} cycles" in f["reason"]
    assert f["cycle"] - ctl.io.tpdo_cycle[1] == TPDO_TIMEOUT_PERIODS + 1


def test_an_infeasible_trajectory_is_refused_before_any_frame_moves_a_winch(tmp_path):
    wp = tmp_path / "bad.csv"
    wp.write_text("0,0,1\n10,5,1.5\n44,0,1.5\n")  # x = 44 lies beyond the pond (workspace |x| <= 40.45)
    seen = []

    def hooks(rig, adapter, ctl):
        orig = adapter.handle

        def handle(msg):
            seen.append(msg.arbitration_id)
            orig(msg)

        adapter.handle = handle

    with pytest.raises(InputError, match=r"waypoint 3 \(44\.0, 0\.0, 1\.5\).*outside the workspace"):
        run_embedded(ROBOT, _opts(tmp_path, trajectory=str(wp)), rig_hooks=hooks)
    time.sleep(0.2)
    assert [c for c in seen if 0x201 <= c <= 0x27F] == []  # no RPDO at all
    assert seen == []  # nothing was sent: the check comes before the configuration phase


# (100 Hz in the fast tier; the faster rates, whose runs have 2.5 and 10 times the cycles, in the slow one)
@pytest.mark.parametrize("rate", [100.0, pytest.param(250.0, marks=pytest.mark.slow),
                                  pytest.param(1000.0, marks=pytest.mark.slow)])
def test_warm_started_ipk_needs_at_most_3_iterations_per_cable_per_cycle(tmp_path, rate):
    summary, _ = run_embedded(ROBOT, _opts(tmp_path, rate_hz=rate, duration_s=1.5), plant="static")  # the static twin's bound
    assert summary["stop_reason"] == "finished"
    rows = [r for r in _rows(summary["run_dir"]) if r["phase"] == "1"]
    assert len(rows) >= 1.5 * rate - 2
    its = [int(r["ipk_iterations_max"]) for r in rows]
    assert max(its) <= 3 and min(its) >= 1
    assert all(r["ipk_status"] == "0" for r in rows)
    assert summary["tracking_error_mm"]["max"] < 2.0


def test_sigint_mid_run_keeps_every_recorded_cycle(tmp_path):
    env = dict(os.environ)
    proc = subprocess.Popen([sys.executable, "-m", "controller", "run", "--lockstep", "--duration", "60",
                             "--log-dir", str(tmp_path), "--run-id", "sig", "--no-realtime", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=str(tmp_path))
    csv_path = tmp_path / "sig" / "cycles.csv"
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:
        if csv_path.exists() and sum(1 for _ in open(csv_path)) > 80:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.decode()
    summary = json.loads(out)
    rows = _rows(tmp_path / "sig")
    run = json.loads((tmp_path / "sig" / "run.json").read_text())
    assert summary["stop_reason"] == "interrupted" == run["summary"]["stop_reason"]
    assert len(rows) == run["summary"]["cycles"] == summary["cycles"] > 80
    assert [int(r["cycle"]) for r in rows] == list(range(len(rows)))  # none lost, none doubled
    assert rows[-1]["phase"] == "4"  # a controlled stop: the drives were shut down
