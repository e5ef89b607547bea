"""Real drives as they come: the master configures their PDOs, the load cell can be anywhere, more than one bus.

Lockstep embedded rig (controller + emulator on python-can's virtual bus, static plant): today's
drive against servo drive B (another EDS, identity and factory mapping, the tension on an analog
input in raw counts) and against a CiA 404 load-cell node per winch; a refused mapping; a silent
load-cell node; the 8-cable robot at 500 Hz on two bus lines. A short stretch of the thesis path in
the fast tier, the whole path under ``slow``.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
import itertools
from pathlib import Path

import can
import canopen
import numpy as np
import pytest

from controller.commands.run import run_embedded
from controller.deploy.preflight import check_bus_loads
from controller.loop.pdo_config import PdoConfigError, configure_pdos, read_pdos
from controller.loop.runner import RunOptions
from controller.loop.supervision import ConfigurationError
from protocol import objects as obj
from protocol.pdo_layout import DriveLayout, LoadCellSource, MapEntry, PdoSpec, drive_layout, resolve_eds
from protocol.robot import load_robot
from winch_emulator.models import ANALOG_OFFSET_N, ANALOG_SCALE_N
from winch_emulator.node import CanAdapter
from winch_emulator.rig import Rig

#: servo drive B as the description names it: its EDS, and its analog input 1 as the load cell
SERVO_B = ["drive.eds=servo_drive_b.eds", "load_cell.object=0x2401:01", "load_cell.bits=16", "load_cell.signed=true",
           f"load_cell.raw_scale_N={ANALOG_SCALE_N}", f"load_cell.raw_offset_N={ANALOG_OFFSET_N}"]
#: a CiA 404 load-cell amplifier per winch, node ids 33..36
CIA404 = ["load_cell.source=node"] + [f"winch.{k}.load_cell_node_id={32 + k}" for k in range(1, 5)]
EIGHT = str(Path(__file__).resolve().parents[1] / "protocol" / "robots" / "eight_cables.toml")
B_EDS = resolve_eds("servo_drive_b.eds")
_channels = itertools.count()


def _run(tmp_path, name, overrides=(), plant_overrides=None, duration=1.5, rate=100.0, robot=None, hooks=None, **kw):
    robot = robot or load_robot(None, list(overrides))
    plant_robot = robot if plant_overrides is None else robot.with_overrides(plant_overrides, flag="--plant-set")
    opts = RunOptions(rate_hz=rate, duration_s=duration, paced=False, realtime=False, log_dir=str(tmp_path), run_id=name,
                      **kw)
    summary, ctl = run_embedded(robot, opts, rig_hooks=hooks, plant_robot=plant_robot, plant="static")
    with open(Path(summary["run_dir"]) / "cycles.csv") as f:
        rows = list(csv.DictReader(f))
    return summary, rows


def _col(rows, name):
    return np.array([float(r[name]) if r[name] not in ("", "nan") else np.nan for r in rows])


def _capture(store):
    def hooks(rig, adapter, ctl):
        store["adapter"] = adapter
        store["factory"] = [(tuple(p.mapping() for p in n.comm.rpdos), tuple(p.mapping() for p in n.comm.tpdos))
                            for n in adapter.nodes]
    return hooks


def _same_run(a_rows, b_rows, a, b, noise_N, whole=False):
    """Two runs of the same path: the same tracking, each load cell reading its rope's tension with the
    cell's noise (and nothing else: no bias, no scale, no lost resolution).

    A short stretch is also compared cycle by cycle (the same cycles, the same noise draws). Over the
    whole path the runs may differ by a few cycles in length (the mass weighed at rest settles a few
    cycles sooner or later on readings that differ by their quantisation), and the commands of the two
    runs drift apart by micrometres, which a 56 m steel rope turns into newtons (~360 N per mm): there
    each run's readings are compared with its own plant's tensions."""
    assert a["stop_reason"] == b["stop_reason"] == "finished" and a["faults"] == b["faults"] == []
    if whole:
        assert abs(a["cycles"] - b["cycles"]) <= 10
    else:
        assert a["cycles"] == b["cycles"]
    assert b["tracking_error_mm"]["max"] < max(2.0, 1.05 * a["tracking_error_mm"]["max"])
    # the tracking of the two runs agrees to a fraction of a millimetre (the noise of a 5 N cell moves
    # the estimated pose by less than that)
    assert abs(b["tracking_error_mm"]["rms"] - a["tracking_error_mm"]["rms"]) < (0.1 if whole else 0.05)
    assert abs(b["tracking_error_mm"]["max"] - a["tracking_error_mm"]["max"]) < (0.2 if whole else 0.05)
    for i in range(1, 5):
        for rows in (a_rows, b_rows):
            e = _col(rows, f"tension_meas_{i}") - _col(rows, f"tension_true_{i}")
            e = e[np.isfinite(e)]
            assert e.size > 100
            # reading - truth: the cell's noise, sigma noise_N (a sample of n has a sd of ~1/sqrt(2n))
            assert abs(e.mean()) < 4.0 * noise_N / np.sqrt(e.size) + 0.1, (i, e.mean())
            assert abs(e.std() / noise_N - 1.0) < 5.0 / np.sqrt(2 * e.size) + 0.02, (i, e.std())
        if whole:
            continue
        ta, tb = _col(a_rows, f"tension_meas_{i}"), _col(b_rows, f"tension_meas_{i}")
        ok = np.isfinite(ta) & np.isfinite(tb)
        # the same cell read the same way (the same noise draws): the readings differ by the two
        # quantisations and by the tensions of commands that differ by a few um, inside the cell's noise
        d = np.abs(ta[ok] - tb[ok])
        assert np.median(d) < noise_N and np.max(d) < 3.0 * noise_N


@pytest.fixture(scope="module")
def today(tmp_path_factory):
    """Today's drives on the first 1.5 s of the thesis path: what the other runs are compared with."""
    return _run(tmp_path_factory.mktemp("today"), "today")


def test_the_master_maps_servo_drive_b_from_its_factory_layout_and_it_tracks_like_todays_drive(tmp_path, today):
    noise = float(load_robot().section("load_cell")["noise_N"])
    a, a_rows = today
    seen = {}
    b, b_rows = _run(tmp_path, "servo-b", SERVO_B, hooks=_capture(seen))
    # the drives came up with their own mapping: RPDO1 = controlword, TPDO1 = statusword, TPDO2 = sw + position
    assert seen["factory"][0] == (((0x60400010,), (0x60400010, 0x607A0020)), ((0x60410010,), (0x60410010, 0x60640020)))
    # and the master wrote the description's layout: RPDO1 = cw + target, TPDO1 = sw + position + analog
    # input 1, SYNC 1; RPDO2 and TPDO2 not valid
    for n in seen["adapter"].nodes:
        r1, r2 = n.comm.rpdos
        t1, t2 = n.comm.tpdos
        assert r1.mapping() == (0x60400010, 0x607A0020) and r1.type == 1 and not r1.cob & obj.COB_ID_INVALID
        assert t1.mapping() == (0x60410010, 0x60640020, 0x24010110) and t1.type == 1
        assert t1.cob == 0x180 + n.node_id
        assert r2.cob & obj.COB_ID_INVALID and t2.cob & obj.COB_ID_INVALID
    _same_run(a_rows, b_rows, a, b, noise)
    ev = (Path(b["run_dir"]) / "events.jsonl").read_text()
    assert '"step": "PDO configuration"' in ev and "0x2401:01/16" in ev


def test_a_load_cell_on_a_cia404_node_gives_todays_run(tmp_path, today):
    noise = float(load_robot().section("load_cell")["noise_N"])
    a, a_rows = today
    seen = {}
    c, c_rows = _run(tmp_path, "cia404", CIA404, hooks=_capture(seen))
    lcs = seen["adapter"].load_cell_nodes
    assert [x.node_id for x in lcs] == [33, 34, 35, 36]
    # the master set each amplifier's TPDO1 to SYNC 1 (factory: every 100 ms) and its heartbeat
    assert all(x.tpdo_type == 1 and x.heartbeat_ms == 100 and x.tpdo_sent > 100 for x in lcs)
    # the drives' TPDO1 no longer carries 0x2100: statusword + position only
    assert all(n.comm.tpdos[0].mapping() == (0x60410010, 0x60640020) for n in seen["adapter"].nodes)
    _same_run(a_rows, c_rows, a, c, noise)


def test_a_drive_that_refuses_the_load_cell_object_fails_the_configuration_naming_it(tmp_path):
    # The controller's description expects today's drives; the drive of cable 2 is servo drive B,
    # which has no 0x2100: it refuses to map it (0x06040041).
    with pytest.raises(ConfigurationError) as err:
        _run(tmp_path, "refused", plant_overrides=["winch.2.eds=servo_drive_b.eds"])
    msg = str(err.value)
    assert msg.startswith("drive 2: TPDO1 mapping 0x1A00:03 = 0x21000010 (object 0x2100:00/16) refused: "
                          "SDO abort 0x06040041"), msg


def test_cablebot_run_says_a_refused_mapping_in_one_line_exits_3_and_records_it(tmp_path):
    # cli.md: the configuration phase refusing to move the robot is exit 3 (as a failed preflight), not
    # an internal error (1); the run folder keeps the refusal (the summary's fault, the events)
    p = subprocess.run([sys.executable, "-m", "controller", "run", "--plant-set", "winch.2.eds=servo_drive_b.eds",
                        "--duration", "1", "--lockstep", "--no-report", "--log-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 3, p.stderr
    assert p.stderr.count("\n") == 1 and p.stderr.startswith("cablebot run: refused: drive 2: TPDO1 mapping 0x1A00:03"), p.stderr
    (run,) = [d for d in tmp_path.iterdir() if (d / "run.json").exists()]
    summary = json.loads((run / "run.json").read_text())["summary"]
    assert summary["stop_reason"] == "refused" and summary["cycles"] == 0
    (f,) = summary["faults"]
    assert f["kind"] == "configuration" and f["reason"].startswith("drive 2: TPDO1 mapping") and f["cycle"] == -1
    events = [json.loads(x) for x in (run / "events.jsonl").read_text().splitlines()]
    assert [e["detail"]["reason"] for e in events if e["kind"] == "stop"] == ["refused"]


@pytest.fixture
def drive_b():
    """Servo drive B (node 1, PRE-OPERATIONAL) and a canopen RemoteNode on its EDS."""
    channel = f"real-drives-{next(_channels)}"
    robot = load_robot(None, SERVO_B)
    emu = can.Bus(interface="virtual", channel=channel)
    rig = Rig(robot, plant=None, seed=1, period_s=0.01)
    adapter = CanAdapter(emu, rig)
    adapter.start()
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05
    net.connect(interface="virtual", channel=channel, receive_own_messages=False)
    node = canopen.RemoteNode(1, B_EDS)
    net.add_node(node)
    try:
        yield node, adapter, robot
    finally:
        net.disconnect()
        adapter.stop()
        emu.shutdown()


def test_a_mapping_longer_than_a_frame_is_refused_with_0x06040042(drive_b):
    node, adapter, robot = drive_b
    lay = drive_layout(robot, 0)
    long = PdoSpec(1, (MapEntry(0x6041, 0, 16), MapEntry(0x6064, 0, 32), MapEntry(0x2401, 1, 16), MapEntry(0x2401, 2, 16)))
    bad = DriveLayout(1, lay.rpdos, (long,), lay.load_cell, lay.eds)
    with pytest.raises(PdoConfigError) as err:
        configure_pdos(node, bad, "drive 1")
    assert "drive 1: TPDO1 configuration (0x6041:00/16 + 0x6064:00/32 + 0x2401:01/16 + 0x2401:02/16, 80 bits) " \
           "refused: SDO abort 0x06040042" in str(err.value)
    # the drive kept no half mapping valid: TPDO1 is not valid after the refusal
    assert adapter.nodes[0].comm.tpdos[0].cob & obj.COB_ID_INVALID


def test_the_pdos_read_back_are_those_written(drive_b):
    node, adapter, robot = drive_b
    before = {(s.kind, s.number): s for s in read_pdos(node)}
    assert before[("TPDO", 2)].enabled and before[("TPDO", 2)].event_timer_ms == 10
    got = configure_pdos(node, drive_layout(robot, 0), "drive 1")
    after = {(s.kind, s.number): s for s in got}
    assert after[("TPDO", 1)].describe() == "TPDO1 0x181 type 1: 0x6041:00/16 + 0x6064:00/32 + 0x2401:01/16"
    assert not after[("TPDO", 2)].enabled and not after[("RPDO", 2)].enabled
    assert after == {(s.kind, s.number): s for s in read_pdos(node)}


def test_a_silent_cia404_load_cell_is_a_named_fault_of_its_cable(tmp_path):
    def silence(kind):
        def hooks(rig, adapter, ctl):
            lc = adapter.load_cell_nodes[1]   # cable 2's amplifier, node 34
            orig = lc.on_sync
            count = [0]

            def on_sync():
                count[0] += 1
                if count[0] == 60:
                    if kind == "heartbeat":
                        lc.heartbeat_stopped = True
                    else:
                        lc.heartbeat_stopped = lc.muted = True
                orig()
            lc.on_sync = on_sync
        return hooks

    s, _ = _run(tmp_path, "lc-heartbeat", CIA404, duration=2.0, hooks=silence("heartbeat"))
    f = s["faults"][0]
    assert (f["kind"], f["node"]) == ("heartbeat", 34), s["faults"]
    assert f["reason"].startswith("cable 2: load cell node 34: heartbeat lost")
    s, _ = _run(tmp_path, "lc-silent", CIA404, duration=2.0, hooks=silence("all"))
    f = s["faults"][0]
    assert (f["kind"], f["node"]) == ("tpdo", 34), s["faults"]
    assert f["reason"].startswith("cable 2: load cell node 34: no TPDO for")
    assert s["stop_reason"] == "fault"


def test_load_cell_heartbeats_heard_before_the_cyclic_phase_are_not_stale_in_it(tmp_path):
    # With the mass weighed at rest the configuration phase lasts seconds of SYNCs, and the CiA 404
    # nodes' heartbeats arrive in it: their stamps move with the cycle numbering like the drives'.
    s, _ = _run(tmp_path, "weighed", CIA404, duration=0.3, mass_estimation=True)
    assert s["stop_reason"] == "finished" and s["faults"] == [], s["faults"]


def test_the_8_cable_robot_runs_at_500_hz_on_two_bus_lines_each_under_max_load(tmp_path):
    robot = load_robot(EIGHT)
    # one bus cannot carry 8 drives at 500 Hz; each of the two lines carries 4
    one = load_robot(EIGHT, [f"winch.{k}.bus=a" for k in range(5, 9)])
    assert [r.ok for r in check_bus_loads(one, 500.0)] == [False, True]
    rows = check_bus_loads(robot, 500.0)
    assert [r.name for r in rows] == ["bus load (line a)", "bus load (line b)"] and all(r.ok for r in rows)
    s, cyc = _run(tmp_path, "eight", robot=robot, rate=500.0, duration=0.5)
    assert s["stop_reason"] == "finished" and s["faults"] == [] and s["tracking_error_mm"]["max"] < 2.0
    lines = s["bus_lines"]
    assert [l["drives"] for l in lines] == [[1, 2, 3, 4], [5, 6, 7, 8]]
    for l in lines:
        # measured over the cyclic phase (worst-case stuffing of every frame seen on that line)
        assert 0.45 < l["load_mean"] < l["max_load"], lines
    # every cycle heard every drive on both lines
    assert np.all(_col(cyc, "tpdo_age_8")[_col(cyc, "phase") == 1] == 0)


@pytest.mark.slow
@pytest.mark.parametrize("what", ["servo-b", "cia404"])
def test_the_whole_thesis_path_with_servo_drive_b_and_with_cia404_load_cells(tmp_path, what):
    noise = float(load_robot().section("load_cell")["noise_N"])
    a, a_rows = _run(tmp_path, "today", duration=None)
    b, b_rows = _run(tmp_path, what, SERVO_B if what == "servo-b" else CIA404, duration=None)
    _same_run(a_rows, b_rows, a, b, noise, whole=True)


def test_canopens_own_basenode402_maps_and_drives_servo_drive_b():
    """canopen's CiA 402 master, with its own PDO API, configures servo drive B from its factory
    mapping (TPDO1 = statusword only, event driven) and drives it in CSP: lockstep rig, canopen's SYNC
    producer and a periodic RPDO1 at 10 ms."""
    channel = f"real-drives-402-{next(_channels)}"
    robot = load_robot(None, SERVO_B)
    emu = can.Bus(interface="virtual", channel=channel)
    rig = Rig(robot, plant=None, seed=1, period_s=0.01)
    adapter = CanAdapter(emu, rig)
    adapter.start()
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05
    net.connect(interface="virtual", channel=channel, receive_own_messages=False)
    node = canopen.BaseNode402(1, B_EDS)
    net.add_node(node)
    try:
        node.nmt.state = "PRE-OPERATIONAL"
        node.tpdo.read()
        node.rpdo.read()
        assert [v.index for v in node.tpdo[1]] == [obj.STATUSWORD] and node.tpdo[1].trans_type == 255
        t1 = node.tpdo[1]
        t1.clear()
        t1.add_variable(obj.STATUSWORD)
        t1.add_variable(obj.POSITION_ACTUAL_VALUE)
        t1.add_variable(0x2401, 1)
        t1.trans_type, t1.enabled = 1, True
        node.tpdo[2].enabled = False
        r1 = node.rpdo[1]
        r1.clear()
        r1.add_variable(obj.CONTROLWORD)
        r1.add_variable(obj.TARGET_POSITION)
        r1.trans_type, r1.enabled = 1, True
        node.rpdo[2].enabled = False
        node.tpdo.save()
        node.rpdo.save()
        d = adapter.nodes[0].comm
        assert d.tpdos[0].mapping() == (0x60410010, 0x60640020, 0x24010110) and d.tpdos[1].cob & obj.COB_ID_INVALID
        node.setup_402_state_machine(read_pdos=True)
        node.nmt.state = "OPERATIONAL"
        net.sync.start(0.01)   # lockstep: the drive's time (and heartbeat) moves with SYNC
        node.nmt.wait_for_heartbeat(5.0)
        start = node.sdo[obj.POSITION_ACTUAL_VALUE].raw
        node.rpdo_pointers[obj.TARGET_POSITION].raw = start
        r1.start(0.01)
        node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
        deadline = time.monotonic() + 10.0
        while node.state != "OPERATION ENABLED":
            assert time.monotonic() < deadline, f"stuck in {node.state}"
            try:
                node.state = "OPERATION ENABLED"
            except RuntimeError:  # its per-step time-outs are short for a loaded machine: walk on
                pass
        # CSP: the drive follows a target 2000 counts away, and its TPDO1 reports where it is
        node.rpdo_pointers[obj.TARGET_POSITION].raw = start + 2000
        deadline = time.monotonic() + 10.0
        while abs(node.tpdo_values[obj.POSITION_ACTUAL_VALUE] - (start + 2000)) > 2:
            assert time.monotonic() < deadline, node.tpdo_values
            time.sleep(0.01)
        # and analog input 1 (no plant: no tension) reads ADC counts: 0 N = 250 counts, within the cell's noise
        raw = node.tpdo_values[0x2401]
        assert abs(raw * ANALOG_SCALE_N + ANALOG_OFFSET_N) < 4 * float(robot.section("load_cell")["noise_N"])
    finally:
        net.sync.stop()
        for rpdo in node.rpdo.values():
            rpdo.stop()
        net.disconnect()
        adapter.stop()
        emu.shutdown()


def test_the_preflight_checks_each_bus_line_its_drives_and_its_load(tmp_path):
    tag = next(_channels)
    chans = [f"real-drives-line-a-{tag}", f"real-drives-line-b-{tag}"]
    lines = ", ".join(f'{{name = "{n}", interface = "virtual", channel = "{c}"}}' for n, c in zip("ab", chans))
    robot = load_robot(EIGHT, [f"bus.line=[{lines}]"])
    emu = [can.Bus(interface="virtual", channel=c) for c in chans]
    rig = Rig(robot, plant=None, seed=1, period_s=0.002)
    adapter = CanAdapter(emu, rig)
    adapter.start()
    try:
        from controller.deploy.preflight import run_preflight

        report = run_preflight(robot, "virtual", "unused", 500.0, timeout_s=0.3,
                               realtime_probe=lambda p, c: {}, sysfs_root=str(tmp_path))
    finally:
        adapter.stop()
        for b in emu:
            b.shutdown()
    rows = {r.name: r for r in report.rows}
    for k, line in ((1, "a"), (5, "b")):
        assert rows[f"drive {k} (node {k})"].ok and rows[f"drive {k} (node {k}) PDO mapping"].ok
        assert rows[f"bus load (line {line})"].ok and "4 x RPDO 6 B" in rows[f"bus load (line {line})"].detail
        assert f"virtual bus {chans['ab'.index(line)]!r}" in rows[f"interface (line {line})"].detail
    assert not [r.name for r in report.failures if r.name.startswith(("drive", "bus load", "interface"))]
