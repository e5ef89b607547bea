"""The 8-cable robot on two SocketCAN lines, vcan0 and vcan1: ``cablebot run`` and ``python -m
winch_emulator`` as separate processes, ``candump -l`` on each line.

What the in-process test (tests/test_real_drives.py, 500 Hz lockstep on two virtual buses) cannot
show: two kernel interfaces, the preflight's per-line rows on them, SYNC and heartbeat on both from
the one loop, each drive's frames only on its own line. The guest's software emulation sustains a
few Hz for 8 cables (``CABLEBOT_HIL_RATE_8``, default 2 Hz); the bus load at 500 Hz is computed from
the frames each line carried per cycle (worst-case stuffing), as test_e does for one line.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import time
from pathlib import Path

import pytest

from hil_support import (SLOW, Candump, Proc, read_candump_log, receivers, run_dir_from_json, start_controller,
                         vcan_up)
from protocol import busload
from protocol import objects as obj
from protocol.robot import load_robot

pytestmark = pytest.mark.vcan

REPO = Path(__file__).resolve().parents[2]
EIGHT = str(REPO / "protocol" / "robots" / "eight_cables.toml")
LINES = ('bus.line=[{name = "a", interface = "socketcan", channel = "vcan0"}, '
         '{name = "b", interface = "socketcan", channel = "vcan1"}]')
RATE_HZ = float(os.environ.get("CABLEBOT_HIL_RATE_8", "2"))
PATH_SPEED_M_S = float(os.environ.get("CABLEBOT_HIL_PATH_SPEED", "0.2"))
PERIOD_S = 1.0 / RATE_HZ
ROBOT = load_robot(EIGHT, [LINES])
HB_TIMEOUT_MS = max(float(ROBOT.section("bus")["drive_heartbeat_timeout_ms"]), 4000.0 * PERIOD_S)
PROC_TIMEOUT_S = 900.0 if SLOW > 1 else 180.0


def test_the_8_cable_robot_runs_on_vcan0_and_vcan1(vcan0, tmp_path):
    ok, why = vcan_up("vcan1")
    assert ok, f"vcan1: {why} (tests/hil/run_suite.py creates vcan0 and vcan1)"
    before = (receivers("vcan0"), receivers("vcan1"))
    emulator = Proc("emulator", [sys.executable, "-m", "winch_emulator", "--interface", "socketcan", "--channel", "vcan0",
                                 "--robot", EIGHT, "--set", LINES, "--plant", "static",
                                 "--period-ms", f"{1000 * PERIOD_S:g}"], tmp_path / "emulator")
    deadline = time.monotonic() + 60 * SLOW
    while receivers("vcan0") <= before[0] or receivers("vcan1") <= before[1]:
        assert emulator.popen.poll() is None and time.monotonic() < deadline, emulator.describe()
        time.sleep(0.1)
    dumps = [Candump(tmp_path / "a", "vcan0"), Candump(tmp_path / "b", "vcan1")]
    duration = 4.0
    # the thesis path at the scenarios' slow path speed (test_scenarios.py): a skipped period in the
    # guest must not turn into a following error
    from controller.loop.trajectories_data import THESIS_POSES_M

    path = tmp_path / "thesis_slow.toml"
    path.write_text("\n".join(['name = "thesis"', f"max_speed_m_s = {PATH_SPEED_M_S}"]
                              + [f"[[waypoint]]\npose_m = [{float(p[0])!r}, {float(p[1])!r}, {float(p[2])!r}]"
                                 for p in THESIS_POSES_M]) + "\n")
    ctl = start_controller(tmp_path, RATE_HZ, duration, tmp_path / "logs",
                           ["--robot", EIGHT, "--set", LINES, "--no-realtime", "--no-report", "--trajectory", str(path),
                            "--feedforward", "off", "--mass-estimation", "off",
                            "--set", f"bus.master_heartbeat_timeout_ms={HB_TIMEOUT_MS:.0f}",
                            "--set", f"bus.drive_heartbeat_timeout_ms={HB_TIMEOUT_MS:.0f}"])
    try:
        rc = ctl.wait(PROC_TIMEOUT_S)
    finally:
        if ctl.popen.poll() is None:
            ctl.stop(signal.SIGKILL)
        time.sleep(1.0 + 0.1 * SLOW)
        logs = [d.stop() for d in dumps]
        emulator.stop(signal.SIGINT)
    assert rc == 0, ctl.describe()
    summary, run_dir = run_dir_from_json(ctl.stdout())
    assert summary["stop_reason"] == "finished" and summary["faults"] == [], summary["faults"]
    assert [l["drives"] for l in summary["bus_lines"]] == [[1, 2, 3, 4], [5, 6, 7, 8]]
    n_cycles = summary["cycles"]
    for line, (log, nodes) in enumerate(zip(logs, ([1, 2, 3, 4], [5, 6, 7, 8]))):
        frames = read_candump_log(log)
        ids = {f.can_id for f in frames}
        others = [5, 6, 7, 8] if line == 0 else [1, 2, 3, 4]
        # each line carries its own drives' TPDOs and the master's SYNC and heartbeat, none of the other's
        assert {obj.COB_TPDO1 + n for n in nodes} <= ids and obj.COB_SYNC in ids
        assert obj.COB_HEARTBEAT + int(ROBOT.section("bus")["master_node_id"]) in ids
        assert not ids & {obj.COB_TPDO1 + n for n in others} and not ids & {obj.COB_RPDO1 + n for n in others}
        syncs = [k for k, f in enumerate(frames) if f.can_id == obj.COB_SYNC]
        assert len(syncs) >= n_cycles
        window = frames[syncs[len(syncs) - n_cycles]:syncs[-1]]  # whole cycles: n_cycles - 1 of them
        # Heartbeats are sent on a timer (0x1017, 100 ms), not per SYNC: at the guest's 2 Hz each cycle holds
        # ~20 of them, which scaled to 500 Hz would count 10000 heartbeats a second. They are counted at their
        # own rate over the window's wall time, the cyclic frames per cycle, as the preflight does.
        is_hb = [obj.COB_HEARTBEAT < f.can_id <= obj.COB_HEARTBEAT + 0x7F for f in window]
        cyclic = [(f.can_id, f.data, f.extended) for f, hb in zip(window, is_hb) if not hb]
        timed = [(f.can_id, f.data, f.extended) for f, hb in zip(window, is_hb) if hb]
        elapsed = window[-1].t - window[0].t
        bitrate = float(ROBOT.section("bus")["bitrate_bit_s"])
        worst = busload.bits_of_frames(cyclic, exact=False)
        load_500 = (busload.bus_load(worst / (n_cycles - 1), 500.0, bitrate)
                    + busload.bits_of_frames(timed, exact=False) / elapsed / bitrate)
        print(f"line {line}: {len(cyclic) / (n_cycles - 1):.2f} cyclic frames per cycle, "
              f"{len(timed) / elapsed:.1f} heartbeats/s, load at 500 Hz {load_500:.3f}")
        assert load_500 < float(ROBOT.section("bus")["max_load"]), (line, load_500)
