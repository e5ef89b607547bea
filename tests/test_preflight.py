"""Preflight (controller/deploy/preflight.py, `cablebot check`): interface, bus load, real time, kernel, drives.

The interface rows are tested on `ip -details -statistics -json link show` output in iproute2's
format (keys of iplink_can.c); the drive rows against the emulated drives on python-can's in-process
virtual bus, all present, one missing, one whose TPDO mapping differs (reported: the master re-maps it).
"""

from __future__ import annotations

import json
import os
import shutil

import pytest

from controller.cli import main
from controller.commands.check import EXIT_PREFLIGHT_FAILED
from controller.deploy.preflight import (CheckRow, PreflightReport, check_bus_load, check_interface, kernel_rows,
                                  link_rows, parse_ip_link, probe_realtime, read_ip_link, realtime_rows,
                                  run_preflight)
from protocol.robot import load_robot


def _can_link(name="can0", state="ERROR-ACTIVE", bitrate=1000000, txqlen=1000, up=True, xstats=None, berr=(0, 0)):
    """One link as iproute2 prints it for a SocketCAN controller (-details -statistics -json)."""
    return json.dumps([{
        "ifindex": 5, "ifname": name,
        "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"] if up else ["NOARP", "ECHO"],
        "mtu": 16, "qdisc": "pfifo_fast", "operstate": "UP" if up else "DOWN", "linkmode": "DEFAULT",
        "group": "default", "txqlen": txqlen, "link_type": "can", "promiscuity": 0,
        "linkinfo": {"info_kind": "can",
                     "info_data": {"ctrlmode": [], "state": state,
                                   "berr_counter": {"tx": berr[0], "rx": berr[1]}, "restart_ms": 100,
                                   "bittiming": {"bitrate": bitrate, "sample_point": "0.875", "tq": 125,
                                                 "prop_seg": 3, "phase_seg1": 3, "phase_seg2": 1, "sjw": 1, "brp": 1},
                                   "bittiming_const": {"name": "mcp251x", "tseg1": {"min": 3, "max": 16},
                                                       "tseg2": {"min": 2, "max": 8}, "sjw": {"min": 1, "max": 4},
                                                       "brp": {"min": 1, "max": 64}, "brp_inc": 1},
                                   "clock": 8000000},
                     "info_xstats": xstats or {"restarts": 0, "bus_error": 0, "arbitration_lost": 0,
                                               "error_warning": 0, "error_passive": 0, "bus_off": 0}},
        "num_tx_queues": 1, "num_rx_queues": 1,
        "stats64": {"rx": {"bytes": 800, "packets": 100, "errors": 0, "dropped": 0, "over_errors": 0, "multicast": 0},
                    "tx": {"bytes": 600, "packets": 100, "errors": 0, "dropped": 0, "carrier_errors": 0, "collisions": 0}},
    }])


def _rows(text, channel="can0", bitrate=1000000):
    rows, _ = check_interface("socketcan", channel, bitrate, ip_reader=lambda ch: text)
    return {r.name: r for r in rows}


def test_healthy_can0_passes_and_reports_its_bitrate():
    rows, bitrate = check_interface("socketcan", "can0", 1000000, ip_reader=lambda ch: _can_link())
    assert bitrate == 1000000
    assert PreflightReport.from_rows(rows).ok
    assert all(r.ok for r in rows), rows


@pytest.mark.parametrize("state,ok,severity", [("ERROR-ACTIVE", True, "fail"), ("ERROR-WARNING", False, "warn"),
                                                ("ERROR-PASSIVE", False, "fail"), ("BUS-OFF", False, "fail"),
                                                ("STOPPED", False, "fail")])
def test_controller_state(state, ok, severity):
    row = _rows(_can_link(state=state, berr=(136, 0)))["controller state"]
    assert (row.ok, row.severity) == (ok, severity)
    assert state in row.detail and "tx 136" in row.detail


def test_wrong_bitrate_fails_naming_both():
    row = _rows(_can_link(bitrate=500000))["bitrate"]
    assert row.blocks and "500000" in row.detail and "1000000" in row.detail


def test_down_interface_fails_and_says_how_to_bring_it_up():
    row = _rows(_can_link(up=False))["interface up"]
    assert row.blocks and "ip link set can0 up" in row.detail


def test_small_txqueuelen_and_past_bus_off_warn_without_failing():
    rows = _rows(_can_link(txqlen=10, xstats={"restarts": 1, "bus_error": 7, "arbitration_lost": 0,
                                              "error_warning": 2, "error_passive": 1, "bus_off": 1}))
    assert rows["txqueuelen"].severity == "warn" and not rows["txqueuelen"].ok and "10" in rows["txqueuelen"].detail
    assert not rows["error counters"].ok and "bus_off 1" in rows["error counters"].detail
    assert PreflightReport.from_rows(rows.values()).ok   # warnings only


def test_vcan_has_no_bitrate():
    text = json.dumps([{"ifname": "vcan0", "flags": ["NOARP", "UP", "LOWER_UP"], "operstate": "UNKNOWN",
                        "txqlen": 1000, "linkinfo": {"info_kind": "vcan"},
                        "stats64": {"rx": {"errors": 0, "dropped": 0}, "tx": {"errors": 0, "dropped": 0}}}])
    rows, bitrate = check_interface("socketcan", "vcan0", 1000000, ip_reader=lambda ch: text)
    assert bitrate is None and PreflightReport.from_rows(rows).ok
    assert any("no bitrate" in r.detail for r in rows)


def test_missing_interface_fails():
    rows, _ = check_interface("socketcan", "can7", 1000000, ip_reader=lambda ch: None)
    assert rows[0].blocks and "can7 does not exist" in rows[0].detail


@pytest.mark.skipif(shutil.which("ip") is None and not os.path.exists("/usr/sbin/ip"), reason="iproute2 not installed")
def test_real_iproute2_output_parses():
    """This machine's own `ip` for the loopback: parsed, and refused as not a CAN interface."""
    assert read_ip_link("no-such-if0") is None
    link = parse_ip_link(read_ip_link("lo"), "lo")
    assert link.up and link.txqueuelen is not None
    rows = {r.name: r for r in link_rows(link, "lo", 1000000)}
    assert rows["interface kind"].blocks


def test_bus_load_fits_at_250_hz_and_fails_at_1_khz_with_the_figure():
    robot = load_robot()
    ok = check_bus_load(robot, 250, 1000000)
    assert ok.ok and "26.8 %" in ok.detail
    # 1055 worst-case bits per cycle (can-protocol.md 5.3) at 1 kHz plus 60 heartbeats/s of 65 bits.
    bad = check_bus_load(robot, 1000, 1000000)
    assert bad.blocks and "105.9 %" in bad.detail and "60 %" in bad.detail and "565 Hz" in bad.detail
    # The same rate on a 500 kbit/s bus doubles the load.
    assert not check_bus_load(robot, 500, 500000).ok


def test_kernel_rows_from_a_sysfs_tree(tmp_path):
    cpu = tmp_path / "sys/devices/system/cpu"
    for n, gov in ((0, "performance"), (1, "powersave")):
        (cpu / f"cpu{n}/cpufreq").mkdir(parents=True)
        (cpu / f"cpu{n}/cpufreq/scaling_governor").write_text(gov + "\n")
    (cpu / "isolated").write_text("1\n")
    (cpu / "nohz_full").write_text("1\n")
    (tmp_path / "sys/devices/system/clocksource/clocksource0").mkdir(parents=True)
    (tmp_path / "sys/devices/system/clocksource/clocksource0/current_clocksource").write_text("hpet\n")
    (tmp_path / "sys/kernel").mkdir(parents=True)
    (tmp_path / "sys/kernel/realtime").write_text("1\n")
    rows = {r.name: r for r in kernel_rows(tmp_path, uname_version="#1 SMP PREEMPT_DYNAMIC")}
    assert rows["PREEMPT_RT kernel"].ok
    assert not rows["CPU governor"].ok and "powersave: cpu1" in rows["CPU governor"].detail
    assert rows["isolated CPUs"].ok and "isolcpus 1" in rows["isolated CPUs"].detail
    assert not rows["clock source"].ok and "hpet" in rows["clock source"].detail
    (cpu / "cpu1/cpufreq/scaling_governor").write_text("performance\n")
    (tmp_path / "sys/devices/system/clocksource/clocksource0/current_clocksource").write_text("tsc\n")
    (tmp_path / "sys/kernel/realtime").unlink()
    rows = {r.name: r for r in kernel_rows(tmp_path, uname_version="#1 SMP PREEMPT_RT")}
    assert rows["CPU governor"].ok and rows["clock source"].ok and rows["PREEMPT_RT kernel"].ok
    rows = {r.name: r for r in kernel_rows(tmp_path, uname_version="#1 SMP PREEMPT_DYNAMIC")}
    assert not rows["PREEMPT_RT kernel"].ok


def test_unusable_interface_skips_the_drives():
    report = run_preflight(load_robot(), "socketcan", "can7", 250, ip_reader=lambda ch: None,
                           realtime_probe=lambda prio, cpus: {"sched_fifo": True, "priority": prio, "mlockall": True,
                                                              "affinity": [0], "notes": []})
    assert not report.ok
    assert [r.name for r in report.failures] == ["interface", "drives"]


def test_realtime_rows_report_refusals_as_warnings():
    refused = {"sched_fifo": False, "priority": 0, "mlockall": False, "affinity": [0, 1],
               "notes": ["SCHED_FIFO: Operation not permitted (needs CAP_SYS_NICE or an rtprio limit)"]}
    rows = {r.name: r for r in realtime_rows(refused, cpus=[1])}
    assert all(not r.ok and r.severity == "warn" for r in rows.values())
    assert "Operation not permitted" in rows["SCHED_FIFO"].detail
    granted = {"sched_fifo": True, "priority": 50, "mlockall": True, "affinity": [1], "notes": []}
    assert all(r.ok for r in realtime_rows(granted, cpus=[1]))


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no POSIX scheduling API")
def test_realtime_probe_leaves_the_caller_alone():
    before = (os.sched_getscheduler(0), sorted(os.sched_getaffinity(0)))
    grant = probe_realtime(50, sorted(os.sched_getaffinity(0))[:1])
    assert {"sched_fifo", "mlockall", "affinity", "notes"} <= set(grant)
    assert (os.sched_getscheduler(0), sorted(os.sched_getaffinity(0))) == before


def test_report_ok_only_without_blocking_rows():
    warn = CheckRow("txqueuelen", False, "warn", "10")
    fail = CheckRow("drive 3 (node 3)", False, "fail", "node 3 does not answer")
    assert PreflightReport.from_rows([warn]).ok
    report = PreflightReport.from_rows([warn, fail, CheckRow("interface", True, "info", "virtual")])
    assert not report.ok and report.failures == [fail] and report.warnings == [warn]
    table = report.table()
    assert "FAIL  drive 3 (node 3)" in table and "WARN" in table and "INFO" in table
    assert report.to_dict()["failures"] == ["drive 3 (node 3)"]
    with pytest.raises(ValueError):
        CheckRow("x", True, "error", "")


def test_check_refuses_bad_input_with_exit_2(capsys):
    assert main(["check", "--interface", "nosuchbus", "--channel", "x"]) == 2
    assert "nosuchbus" in capsys.readouterr().err
    assert main(["check", "--interface", "virtual", "--channel", "x", "--rate", "0"]) == 2
    assert main(["check", "--interface", "virtual", "--channel", "x", "--set", "bus.max_load=-1"]) == 2



# --------------------------------------------------------------------------- against the emulated drives

import itertools

import can
import canopen

from protocol import objects as obj
from protocol import pdo
from winch_emulator.node import CanAdapter
from winch_emulator.rig import FREE_RUNNING, LOCKSTEP, Rig

_channels = itertools.count()


@pytest.fixture
def emulated():
    """Start the emulated drives of a robot on a fresh virtual channel; yields a factory -> channel."""
    made = []

    def start(overrides=(), mode=LOCKSTEP):
        channel = f"preflight-{os.getpid()}-{next(_channels)}"
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        rig = Rig(load_robot(None, list(overrides)), plant=None, seed=1, period_s=0.01, mode=mode)
        adapter = CanAdapter(bus, rig)
        adapter.start()
        made.append((adapter, bus))
        return channel, adapter

    yield start
    for adapter, bus in made:
        adapter.stop()
        bus.shutdown()


def _check(capsys, channel, *extra, timeout="1"):
    code = main(["check", "--interface", "virtual", "--channel", channel, "--timeout", timeout, "--json", *extra])
    out = json.loads(capsys.readouterr().out)
    return code, out, {r["name"]: r for r in out["rows"]}


def test_check_passes_against_the_emulated_drives(emulated, capsys):
    channel, adapter = emulated()
    code, out, rows = _check(capsys, channel, timeout="0.3")
    assert code == 0 and out["ok"] and out["failures"] == [], out["failures"]
    for cable, nid in enumerate([1, 2, 3, 4], start=1):
        answer = rows[f"drive {cable} (node {nid})"]
        # Lockstep drives send no heartbeat without SYNC: the reset communication made them boot.
        assert answer["status"] == "PASS" and "boot-up after NMT reset communication" in answer["detail"]
        assert "product 0x" in answer["detail"]
        assert rows[f"drive {cable} (node {nid}) objects"]["status"] == "PASS"
        assert rows[f"drive {cable} (node {nid}) PDO mapping"]["status"] == "INFO"
        assert rows[f"drive {cable} (node {nid}) PDO mapping"]["detail"].endswith("the drive has it already")
    assert rows["bus load"]["status"] == "PASS" and "26.8 %" in rows["bus load"]["detail"]
    assert "no bitrate" in rows["interface"]["detail"]


def test_check_listens_to_heartbeats_without_resetting(emulated, capsys):
    channel, adapter = emulated(mode=FREE_RUNNING)   # free-running drives produce their 0x1017 heartbeat
    boots = [n.boots for n in adapter.nodes]
    code, out, rows = _check(capsys, channel)
    assert code == 0, out["failures"]
    assert "heartbeat PRE-OPERATIONAL" in rows["drive 1 (node 1)"]["detail"]
    assert [n.boots for n in adapter.nodes] == boots   # no NMT reset was needed


def test_check_fails_naming_a_missing_drive(emulated, capsys):
    # The drive of cable 3 answers as node 9; free-running, so node 9's heartbeat is on the bus.
    channel, _ = emulated(overrides=["winch.3.node_id=9"], mode=FREE_RUNNING)
    code, out, rows = _check(capsys, channel, timeout="0.3")
    assert code == EXIT_PREFLIGHT_FAILED and not out["ok"]
    assert out["failures"] == ["drive 3 (node 3)"]
    assert "node 3 does not answer: no boot-up within 0.3 s after NMT reset communication" in \
        rows["drive 3 (node 3)"]["detail"]
    assert rows["other nodes"]["detail"].endswith("[9]")
    # The table names it too.
    assert main(["check", "--interface", "virtual", "--channel", channel, "--timeout", "0.3"]) == EXIT_PREFLIGHT_FAILED
    table = capsys.readouterr().out
    assert "FAIL  drive 3 (node 3)" in table and "preflight: FAIL" in table


def test_check_reports_a_differing_pdo_mapping_that_the_master_will_write(emulated, capsys):
    channel, adapter = emulated(mode=FREE_RUNNING)   # heard by heartbeat: no reset restores the mapping
    # Unmap TPDO1 of node 2 over SDO as a configuration tool would (CiA 301 remap procedure).
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05
    net.connect(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        node = net.add_node(2, canopen.ObjectDictionary())
        cob = pdo.tpdo1_cob_id(2)
        node.sdo.download(obj.TPDO1_COMMUNICATION, obj.PDO_COB_ID, (cob | obj.COB_ID_INVALID).to_bytes(4, "little"))
        node.sdo.download(obj.TPDO1_MAPPING, 0, bytes([0]))
        node.sdo.download(obj.TPDO1_COMMUNICATION, obj.PDO_COB_ID, cob.to_bytes(4, "little"))
    finally:
        net.disconnect()
    code, out, rows = _check(capsys, channel)
    # not refused: the master writes the layout in its configuration phase; the row says what and what is there
    assert code == 0 and out["failures"] == [], out["failures"]
    row = rows["drive 2 (node 2) PDO mapping"]
    assert row["status"] == "INFO"
    assert ("will write RPDO1 0x202 type 1: 0x6040:00/16 + 0x607A:00/32; "
            "TPDO1 0x182 type 1: 0x6041:00/16 + 0x6064:00/32 + 0x2100:00/16") in row["detail"]
    assert "the drive has now: TPDO1 0x182 type 1: nothing mapped" in row["detail"]
    assert rows["drive 1 (node 1) PDO mapping"]["detail"].endswith("the drive has it already")


def test_check_fails_a_rate_whose_bus_load_exceeds_the_limit(emulated, capsys):
    channel, _ = emulated()
    code, out, rows = _check(capsys, channel, "--rate", "1000", timeout="0.3")
    assert code == EXIT_PREFLIGHT_FAILED
    assert out["failures"] == ["bus load"]
    assert "105.9 % of 1000000 bit/s at 1000 Hz" in rows["bus load"]["detail"]


def test_check_refuses_to_reset_under_another_master(emulated, capsys):
    """SYNC frames on the bus mean a controller is running: no NMT reset, and the check fails."""
    channel, adapter = emulated(mode=FREE_RUNNING)
    sync_bus = can.Bus(interface="virtual", channel=channel)
    task = sync_bus.send_periodic(can.Message(arbitration_id=obj.COB_SYNC, data=b"", is_extended_id=False), 0.02)
    try:
        boots = [n.boots for n in adapter.nodes]
        code, out, rows = _check(capsys, channel)
    finally:
        task.stop()
        sync_bus.shutdown()
    assert code == EXIT_PREFLIGHT_FAILED and "no other master" in out["failures"]
    assert [n.boots for n in adapter.nodes] == boots


def test_run_refuses_to_move_the_robot_when_the_preflight_fails(emulated, tmp_path, capsys):
    channel, adapter = emulated(overrides=["winch.3.node_id=9"])
    argv = ["run", "--interface", "virtual", "--channel", channel, "--duration", "1", "--lockstep", "--no-realtime",
            "--log-dir", str(tmp_path / "logs")]
    assert main(argv) == EXIT_PREFLIGHT_FAILED
    err = capsys.readouterr().err
    assert "FAIL  drive 3 (node 3)" in err and "not moving the robot" in err
    assert not (tmp_path / "logs").exists()          # the controller never started: no run folder
    assert all(n.nmt == obj.NMT_STATE_PRE_OPERATIONAL for n in adapter.nodes)   # nobody was started
    # --skip-preflight hands over to the controller, which then meets the missing drive itself: its
    # configuration phase refuses (exit 3 too, cli.md), in one line, and the run folder records it
    assert main(argv + ["--skip-preflight"]) == EXIT_PREFLIGHT_FAILED
    err = capsys.readouterr().err
    assert "not moving the robot" not in err
    assert err == "cablebot run: refused: no boot-up from node(s) [3] within 3.0 s\n", err
    (run,) = (tmp_path / "logs").iterdir()
    assert json.loads((run / "run.json").read_text())["summary"]["faults"][0]["kind"] == "configuration"
