"""Hostile and broken bus traffic from a third node on the embedded rig's bus, during lockstep runs.

- garbage on the drives' own TPDO COB-IDs (random length 0-8, random bytes): dropped (wrong length)
  or rejected (a position or tension no drive and rope can reach in a period) and counted in the
  records; repeated rejections fault that drive by name (`tpdo`); the drives never have to stop it;
- random frames on ids no node uses: nothing changes, the run finishes as without them;
- >= 100,000 random frames on every COB-ID with every length (seeded): no exception, no target
  outside the drives' limits, and the run finishes or stops in control with a named fault.

"A target within the drives' limits": every RPDO the controller sent while enabling the drives'
operation (controlword 0x0F, quick stop inactive) moves at most drive.max_speed_m_s x period from
the previous one, and its step changes by at most drive.max_accel_m_s2 x period^2 (+1 count of
rounding each).
"""

from __future__ import annotations

import csv
import logging
import threading
from pathlib import Path

import can
import numpy as np
import pytest

from controller.commands.run import run_embedded
from controller.loop.runner import RunOptions
from controller.loop.safety import SafetyLimits
from controller.loop.supervision import FAULT_KINDS
from protocol.robot import load_robot

ROBOT = load_robot()
RATE = 100.0
LIM = SafetyLimits.from_robot(ROBOT, 1.0 / RATE)
USED = ({0x000, 0x080} | {base + n for base in (0x080, 0x180, 0x200, 0x580, 0x600, 0x700) for n in (1, 2, 3, 4)}
        | {0x700 + 127})


def third_node(ids, per_sync, total, seed, start_sync=15, lengths=range(0, 9)):
    """rig_hooks: from the ``start_sync``-th SYNC on, a third bus object on the rig's channel sends
    ``per_sync`` random frames (ids drawn from ``ids``, lengths from ``lengths``) at every SYNC,
    ``total`` in all. Returns (hooks, state) with state["sent"] the count."""
    rng = np.random.default_rng(seed)
    ids = np.asarray(sorted(ids))
    lengths = np.asarray(list(lengths))
    state = {"sent": 0, "bus": None}

    def hooks(rig, adapter, ctl):
        bus = can.Bus(interface="virtual", channel=ctl.bus.channel_id)
        state["bus"] = bus
        count = [0]
        orig = rig.sync

        def sync():
            count[0] += 1
            if count[0] >= start_sync and state["sent"] < total:
                n = min(per_sync, total - state["sent"])
                cobs = rng.choice(ids, n)
                dlcs = rng.choice(lengths, n)
                payload = rng.integers(0, 256, size=(n, 8), dtype=np.uint8)
                for j in range(n):
                    bus.send(can.Message(arbitration_id=int(cobs[j]), data=bytes(payload[j, :dlcs[j]]),
                                         is_extended_id=False))
                    state["sent"] += 1
            orig()

        rig.sync = sync
    return hooks, state


def controller_targets(run_dir):
    """Per drive, the targets of the controller's own RPDOs sent with 'enable operation' (0x0F)."""
    out = {c: [] for c in (0x201, 0x202, 0x203, 0x204)}
    for m in can.LogReader(str(Path(run_dir) / "can.log")):
        if m.is_rx or m.arbitration_id not in out or len(m.data) != 6:
            continue
        cw = int.from_bytes(m.data[:2], "little")
        target = int.from_bytes(m.data[2:6], "little", signed=True)
        out[m.arbitration_id].append((cw & 0x8F == 0x0F, target))
    return out


def assert_targets_within_limits(run_dir):
    for cob, seq in controller_targets(run_dir).items():
        run = []
        for enabled, t in seq + [(False, 0)]:
            if enabled:
                run.append(t)
                continue
            if len(run) >= 2:
                steps = np.diff(run)
                assert np.abs(steps).max() <= LIM.clamp_step_counts + 1, (hex(cob), np.abs(steps).max())
                if len(steps) >= 2:
                    assert np.abs(np.diff(steps)).max() <= LIM.clamp_accel_counts + 2, hex(cob)
            run = []


@pytest.fixture
def no_thread_errors():
    errors = []
    old = threading.excepthook
    threading.excepthook = lambda args: errors.append(args)
    yield errors
    threading.excepthook = old


def _opts(tmp_path, run_id, **kw):
    base = dict(rate_hz=RATE, paced=False, realtime=False, log_dir=str(tmp_path), run_id=run_id,
                tpdo_wait_lockstep_s=0.2)
    base.update(kw)
    return RunOptions(**base)


def test_garbage_on_the_drives_tpdo_ids_is_rejected_counted_and_faults_the_drive_by_name(tmp_path, no_thread_errors):
    hooks, st = third_node([0x181, 0x182, 0x183, 0x184], per_sync=8, total=4000, seed=3900)
    summary, ctl = run_embedded(ROBOT, _opts(tmp_path, "garbage", duration_s=6.0), rig_hooks=hooks)
    st["bus"].shutdown()
    assert not no_thread_errors
    sa = summary["safety"]
    rejected = sum(sa["tpdo_rejected"].values())
    bad = sum(sa["tpdo_bad_length"].values())
    assert rejected > 0 and bad > 0
    # counted in cycles.csv too (cumulative), and run.json holds the same summary
    with open(Path(summary["run_dir"]) / "cycles.csv") as f:
        rows = list(csv.DictReader(f))
    assert int(rows[-1]["tpdo_rejected"]) == rejected + bad
    # the controller stopped it, by name, in control; the drives never had to (no EMCY, e.g. 0x8612)
    assert summary["stop_reason"] == "fault"
    f = summary["faults"][0]
    assert f["kind"] == "tpdo" and f["node"] in (1, 2, 3, 4) and "rejected" in f["reason"]
    emcys = [m for m in can.LogReader(str(Path(summary["run_dir"]) / "can.log"))
             if 0x081 <= m.arbitration_id <= 0x084 and m.is_rx and len(m.data) == 8 and m.data[:2] != b"\0\0"]
    # EMCY COB-IDs were not fuzzed here: any EMCY would be a drive's own
    assert emcys == []
    assert_targets_within_limits(summary["run_dir"])


# The fast tier sends a tenth of the frames over a quarter of the run; the slow tier all of them.
@pytest.mark.parametrize("total, duration_s", [(5_065, 3.0), pytest.param(50_650, 12.0, marks=pytest.mark.slow)])
def test_random_traffic_on_unused_ids_changes_nothing(tmp_path, no_thread_errors, total, duration_s):
    unused = [c for c in range(0x800) if c not in USED]
    hooks, st = third_node(unused, per_sync=45, total=total, seed=12)
    summary, _ = run_embedded(ROBOT, _opts(tmp_path, "unused", duration_s=duration_s), rig_hooks=hooks)
    st["bus"].shutdown()
    assert not no_thread_errors
    assert st["sent"] == total
    assert summary["stop_reason"] == "finished" and summary["faults"] == []
    assert summary["tracking_error_mm"]["max"] < 2.0
    sa = summary["safety"]
    assert sum(sa["tpdo_rejected"].values()) == 0 and sa["targets_clamped_cycles"] == 0


# The fast tier fuzzes with 10,000 frames at that SYNC, the slow tier with the 100,000.
@pytest.mark.parametrize("total", [10_000, pytest.param(100_000, marks=pytest.mark.slow)])
def test_fuzz_100k_frames_every_cob_id_every_length(tmp_path, no_thread_errors, caplog, total):
    caplog.set_level(logging.ERROR)
    # All 100,000 at one SYNC of the cyclic phase: such traffic (random RPDOs, NMT, EMCY and heartbeat
    # frames among it) ends any run within a few cycles (the drives' EMCY 0x8210 on a short RPDO, an
    # EMCY or heartbeat the controller cannot tell from a drive's): the frames must all be on the bus
    # while the controller runs.
    # They go out before that SYNC's TPDOs (the hook runs first), and the lockstep loop waits for
    # those TPDOs up to 10 s: the controller is mid-cycle, reading the frames, all the while.
    hooks, st = third_node(range(0x800), per_sync=total, total=total, seed=2026, start_sync=16)
    summary, ctl = run_embedded(ROBOT, _opts(tmp_path, "fuzz", duration_s=3.0, tpdo_wait_lockstep_s=10.0),
                                rig_hooks=hooks)
    st["bus"].shutdown()
    assert st["sent"] == total
    assert not no_thread_errors
    # No exception in the controller: its listener never raises and python-can's notifier never died
    # (it would log through "can"). canopen's own handlers (the controller's RemoteNodes' EMCY /
    # heartbeat / SDO consumers, the emulated drives' SDO servers) catch what they cannot unpack and
    # log it at ERROR on "canopen.*": allowed.
    bad = [r for r in caplog.records if not r.name.startswith("canopen")]
    assert not bad, [r.getMessage() for r in bad][:5]
    assert summary["stop_reason"] in ("finished", "fault")
    if summary["stop_reason"] == "fault":
        f = summary["faults"][0]
        assert f["kind"] in FAULT_KINDS and f["reason"]
    assert_targets_within_limits(summary["run_dir"])
    assert summary["cycles"] > 0
