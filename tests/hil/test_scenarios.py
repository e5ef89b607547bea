"""Hardware-in-loop scenarios: ``cablebot run`` and ``python -m winch_emulator`` as separate processes
on a real SocketCAN ``vcan0``, with ``candump -l`` recording the bus from a third process.

The loop rate is one the emulated (qemu TCG) guest sustains: 4 Hz by default
(``CABLEBOT_HIL_RATE``). Measured in the guest on a shared 2-core host: a cycle's compute takes
80-135 ms (the estimator 70-118 ms of it) and the TPDOs come 20-60 ms after SYNC, so at 10 Hz the
loop skipped 1-3 periods every cycle; the lockstep drives advance one period per SYNC while the
paced controller's trajectory follows the wall clock, so skipped periods turn into following errors
(EMCY 0x8611) after about 5 s. The tests check behaviour (frames, states, faults, timeouts, records);
they measure no deadline.

Scenarios (issue 6):

* (a) :func:`test_a_full_thesis_run_tracks_and_stops_in_control`: the whole thesis trajectory;
  NMT reset/start, the CiA 402 enable sequence on the bus, tracking within the embedded rig's
  bound (2 mm) on the cycles on time and within the motion of the periods missed after an overrun,
  a controlled stop.
* (d) :func:`test_d_candump_capture_agrees_with_the_controllers_can_log`: same run.
* (e) :func:`test_e_bus_load_from_the_capture_is_below_the_limit`: same run.
* (b) :func:`test_b_emulator_killed_controller_detects_and_stops`.
* (c) :func:`test_c_controller_killed_drives_quick_stop`.
* (f) :func:`test_f_a_scenario_fault_on_the_emulator_process_stops_the_run`: ``python -m winch_emulator
  --scenario FILE`` as its own process raises a drive fault at its time.

The emulator runs ``--plant static`` here (hil_support.HIL_PLANT; ``CABLEBOT_HIL_PLANT=dynamic``
overrides it): under the guest's software emulation the default dynamic plant (20 segments, 1 ms
sub-steps) costs more than a 4 Hz period. Scenario (b) runs the dynamic plant with 5 segments and
10 ms sub-steps (:data:`DYNAMIC_HIL_PLANT`), which fits.

The plant's truth for (a): the emulator does not publish its plant state, and with an external
emulator the controller reports null tracking errors (cli.md: "when the plant is known"). The
TPDOs on the bus carry every drive's encoder count at each SYNC, and the rig's length convention
(protocol/units.py, winch_emulator/rig.py) makes the paid-out unstretched length
``counts / counts_per_metre``; the plant's own solver (:class:`winch_emulator.plant.Plant`, written
independently of the controller's) then gives the pose the emulated robot has at that SYNC, which
is exactly the truth the embedded rig compares with ``desired_now``.
"""

from __future__ import annotations

import bisect
import json
import math
import os
import signal
import time
from pathlib import Path

import can
import numpy as np
import pytest

from hil_support import (CHANNEL, SLOW, Candump, Frame, Proc, read_candump_log, read_cycles, read_events,
                         receivers, run_dir_from_json, start_controller, start_emulator)
from controller.loop.estimator import PayloadParams
from protocol import busload, pdo
from protocol import objects as obj
from protocol.cia402 import State, decode_statusword
from protocol.robot import load_robot
from protocol.units import scaling_from_robot

pytestmark = pytest.mark.vcan

ROBOT = load_robot()
RATE_HZ = float(os.environ.get("CABLEBOT_HIL_RATE", "4"))
PERIOD_S = 1.0 / RATE_HZ
NODES = list(ROBOT.node_ids)
MASTER = int(ROBOT.section("bus")["master_node_id"])
BITRATE = float(ROBOT.section("bus")["bitrate_bit_s"])
MAX_LOAD = float(ROBOT.section("bus")["max_load"])
#: The embedded rig's tracking bound (tests/test_integration_rig.py): the same bound holds here.
TRACKING_BOUND_MM = 2.0
#: Running cycles of (a) that must be on time (no period skipped just before them or the cycle before)
#: for its tracking bound to be checked on them; the others are checked against the motion skipped.
MIN_ON_TIME_CYCLES = 10
#: Generous limits for one process under software emulation (behaviour, not speed).
PROC_TIMEOUT_S = 600.0 if SLOW > 1 else 180.0
RUNNING = "1"  # cycles.csv phase code of RUNNING (controller/loop/records.py)
#: The drives' consumer timeout of the master's heartbeat (0x1016), written by the controller: the
#: heartbeat goes out at most once per cycle, so at the guest's slow rate it must span several
#: periods (cablebot run refuses less than two).
MASTER_HB_TIMEOUT_MS = max(float(ROBOT.section("bus")["master_heartbeat_timeout_ms"]), 4000.0 * PERIOD_S)
#: The controller's consumer timeout of each drive's heartbeat (100 ms period): under software
#: emulation a free-running emulator process is starved for a few hundred ms now and then (seen: a
#: 376 ms gap against the packaged 300 ms, which ended a healthy run), so it spans several periods too.
DRIVE_HB_TIMEOUT_MS = max(float(ROBOT.section("bus")["drive_heartbeat_timeout_ms"]), 4000.0 * PERIOD_S)
#: The frozen-encoder debounce for the free-running scenario (c). The free-running emulator ticks its
#: drives every period on its own clock, not locked to the controller's SYNC: a tick that slips past a
#: SYNC (a starved process, or jitter where the two clocks' phases meet) leaves two TPDOs in a row with
#: the same count while the targets moved, and the packaged 100 ms (one sample at 4 Hz) calls that a
#: frozen encoder (seen in the guest: (c)'s controller stopped itself at cycle 20, before the kill).
#: It spans several periods, like the heartbeat timeouts above.
FREE_RUNNING_ENCODER_DEBOUNCE_MS = max(float(ROBOT.section("safety")["encoder_debounce_ms"]), 4000.0 * PERIOD_S)


#: Path speed of the scenarios: the thesis path's own waypoints, slower. A late cycle makes the
#: paced controller's next target jump by two periods of motion, while the lockstep drives get one
#: period to follow; at the default 0.5 m/s the drives' 2 m/s^2 acceleration limit turns one
#: skipped period into a following error (EMCY 0x8611, window 0.05 m) -- seen in the guest at
#: 4 and 10 Hz. At 0.2 m/s a skipped period costs about 0.01 m of following error.
PATH_SPEED_M_S = float(os.environ.get("CABLEBOT_HIL_PATH_SPEED", "0.2"))


def _thesis_path(out: Path) -> Path:
    """The thesis trajectory's waypoints as a trajectory file with the scenarios' path speed."""
    from controller.loop.trajectories_data import THESIS_POSES_M

    lines = [f"name = \"thesis\"", f"max_speed_m_s = {PATH_SPEED_M_S}"]
    for p in THESIS_POSES_M:
        lines += ["[[waypoint]]", f"pose_m = [{float(p[0])!r}, {float(p[1])!r}, {float(p[2])!r}]"]
    path = out / "thesis_slow.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _thesis_duration_s(path: Path) -> float:
    """Length of the whole trajectory from the configured start pose, as the controller times it."""
    from controller.loop.runner import RunOptions
    from controller.loop.trajectory import load_trajectory

    o = RunOptions()
    # the controller's jerk limit too (motion.max_jerk_m_s3: ruckig times each leg, longer than the trapezoid)
    j = ROBOT.raw.get("motion", {}).get("max_jerk_m_s3")
    traj = load_trajectory(str(path), v_max=o.v_max, a_max=o.a_max, j_max=None if j is None else float(j))
    return float(traj.with_start(ROBOT.start_pose).duration_s)


def _wait_bound(proc: Proc, before: int, what: str) -> None:
    """Wait until ``proc`` has its CAN socket bound on vcan0 (the kernel's receiver list grows)."""
    deadline = time.monotonic() + 60 * SLOW
    while receivers() <= before:
        assert proc.popen.poll() is None, f"{what} ended at start:\n{proc.describe()}"
        assert time.monotonic() < deadline, f"{what} never bound to {CHANNEL}:\n{proc.describe()}"
        time.sleep(0.1)


#: The payload estimator's load-cell hold for (b) (its disagreement must last this long to latch the
#: load cells out and stop the run). A skipped period gives the lockstep plant one period of twice
#: the path's motion, and the platform swings against the quasi-static model; on a host where the
#: guest skipped every other period, (b)'s controller latched its load cells out at cycle 22 after the
#: packaged 1 s (4 cycles at 4 Hz) and stopped itself before the kill. It spans 16 periods here, as
#: the heartbeat timeouts span 4: (b) is about the emulator's loss, not the load cells.
DYNAMIC_HIL_LOAD_CELL_HOLD_S = max(PayloadParams.from_robot(ROBOT).load_cell_hold_s, 16.0 * PERIOD_S)

#: The estimator supervision's window for (b), for the same reason. The packaged 500 ms is 50 samples
#: of the filter's NIS at 100 Hz, but 2 at the guest's 4 Hz, whose chi-square bound (191) one skipped
#: period can pass: on a CI run (b) stopped on a false `estimator` fault at cycle 23, before the
#: kill. A period was skipped at cycle 17, the payload estimator's gate released the tensions at 22
#: (NIS 529), and the 2-cycle mean was 278. Over 16 samples the bound is 69 and that run's mean at most 43.
DYNAMIC_HIL_ESTIMATOR_WINDOW_MS = max(float(ROBOT.section("safety")["estimator_window_ms"]), 16000.0 * PERIOD_S)

#: The one scenario on the dynamic plant, (b): MoorDyn with 5 segments per cable and 10 ms sub-steps
#: costs 1.5 ms per 4 Hz SYNC on the (loaded) development VM (p99 63 ms; `python -m winch_emulator
#: plant-bench --rate 4 --segments 5 --set plant.substep_s=0.01`), about 27 ms at the guest's ~18x:
#: within its 250 ms period, where the default 20 segments at 1 ms (27.6 ms p50 here) would not be.
DYNAMIC_HIL_PLANT = ["--plant-set", "plant.segments=5", "--plant-set", "plant.substep_s=0.01"]


def _emulator(out: Path, *extra: str, plant: str | None = None) -> Proc:
    before = receivers()
    assert before == 0, f"{before} CAN sockets already bound to {CHANNEL}: a process of an earlier test is still there"
    if plant == "dynamic":
        extra = (*DYNAMIC_HIL_PLANT, *extra)
    proc = start_emulator(out, ["--period-ms", f"{1000 * PERIOD_S:g}", *extra], plant=plant)
    _wait_bound(proc, before, "the emulator")
    return proc


def _controller(out: Path, run_id: str, duration_s: float, *extra: str) -> Proc:
    out.mkdir(parents=True, exist_ok=True)
    return start_controller(out, RATE_HZ, duration_s, out / "logs",
                            ["--run-id", run_id, "--no-realtime", "--no-report", "--trajectory", str(_thesis_path(out)),
                             "--set", f"bus.master_heartbeat_timeout_ms={MASTER_HB_TIMEOUT_MS:.0f}",
                             "--set", f"bus.drive_heartbeat_timeout_ms={DRIVE_HB_TIMEOUT_MS:.0f}", *extra])


def _wait_running_rows(run_csv: Path, proc: Proc, n_running: int) -> None:
    """Wait until the controller has recorded ``n_running`` cycles in RUNNING (motion under way)."""
    deadline = time.monotonic() + PROC_TIMEOUT_S
    while True:
        assert proc.popen.poll() is None, f"the controller ended before the kill:\n{proc.describe()}"
        assert time.monotonic() < deadline, f"no {n_running} RUNNING cycles in time:\n{proc.describe()}"
        if run_csv.exists():
            lines = run_csv.read_text().splitlines()
            if lines:
                phase_col = lines[0].split(",").index("phase")
                running = sum(1 for ln in lines[1:] if ln.count(",") >= phase_col
                              and ln.split(",")[phase_col] == RUNNING)
                if running >= n_running:
                    return
        time.sleep(0.2)


def _settle_capture() -> None:
    # candump writes through stdio and reads its socket in a loop: give it time to drain what the
    # kernel queued before asking it to stop.
    time.sleep(1.0 + 0.1 * SLOW)


def _no_traceback(proc: Proc) -> None:
    err = proc.stderr()
    assert "Traceback" not in err, f"{proc.name} printed a traceback:\n{err[-4000:]}"


# ----------------------------------------------------------------------------------------------
# (a), (d), (e): one full run of the thesis trajectory
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def full_run(vcan0, tmp_path_factory):
    out = tmp_path_factory.mktemp("full_run")
    emulator = _emulator(out / "emulator")
    dump = Candump(out)
    duration = math.ceil(_thesis_duration_s(_thesis_path(out)) + 1.0)
    # The emulator process runs the static plant in the guest (speed), a twin without inertia: the
    # controller's inertial feed-forward and payload estimation are for a robot with mass, so this
    # run leaves them off and checks the static twin's tracking bound (as the embedded rig's tests do).
    ctl = _controller(out, "full", duration, "--feedforward", "off", "--mass-estimation", "off")
    try:
        rc = ctl.wait(PROC_TIMEOUT_S)
    finally:
        if ctl.popen.poll() is None:
            ctl.stop(signal.SIGKILL)
        _settle_capture()
        capture = dump.stop()
        # The drives are not needed after the capture, and a second emulator on the bus would answer
        # for the same node ids in the next test.
        emulator.stop(signal.SIGINT)
    return {"out": out, "ctl": ctl, "rc": rc, "capture": capture, "duration_s": duration, "emulator": emulator}


def _summary(run) -> tuple[dict, Path]:
    assert run["rc"] == 0, run["ctl"].describe()
    return run_dir_from_json(run["ctl"].stdout())


def _cyclic_syncs(frames: list[Frame], n_cycles: int) -> list[int]:
    """Indices in ``frames`` of the SYNCs of the cyclic phase: the controller's last ``n_cycles`` SYNCs
    (each executed cycle sends exactly one; the configuration phase's SYNCs come before)."""
    syncs = [k for k, f in enumerate(frames) if f.can_id == obj.COB_SYNC]
    assert len(syncs) >= n_cycles, (len(syncs), n_cycles)
    return syncs[len(syncs) - n_cycles:]


def test_a_full_thesis_run_tracks_and_stops_in_control(full_run):
    summary, run_dir = _summary(full_run)
    _no_traceback(full_run["ctl"])
    assert summary["stop_reason"] == "finished", summary
    assert summary["faults"] == []
    assert summary["tx_drops"] == 0
    rows = read_cycles(run_dir)
    assert len(rows) == summary["cycles"]
    events = read_events(run_dir)
    steps = [e["detail"].get("step") for e in events if e["kind"] == "config" and isinstance(e["detail"], dict)]
    assert "NMT reset communication" in steps and "NMT start" in steps
    assert events[-1]["kind"] == "stop" and events[-1]["detail"]["reason"] == "finished", events[-1]

    frames = read_candump_log(full_run["capture"])
    # Controlled start on the bus: NMT reset communication, a boot-up of every drive, NMT start,
    # then the CiA 402 enable sequence until every drive reports OPERATION ENABLED.
    nmt = [(k, f.data) for k, f in enumerate(frames) if f.can_id == obj.COB_NMT]
    k_reset = next(k for k, d in nmt if d == bytes([obj.NMT_RESET_COMMUNICATION, 0]))
    k_start = next(k for k, d in nmt if d == bytes([obj.NMT_START, 0]) and k > k_reset)
    for nid in NODES:
        assert any(f.can_id == pdo.heartbeat_cob_id(nid) and f.data == b"\x00" for f in frames[k_reset:k_start]), \
            f"no boot-up of node {nid} between NMT reset and start"
    states = {nid: [] for nid in NODES}
    for f in frames[k_start:]:
        if f.can_id - 0x180 in states:
            states[f.can_id - 0x180].append(decode_statusword(pdo.decode_tpdo1(f.data).statusword))
    for nid, seq in states.items():
        assert State.OPERATION_ENABLED in seq, f"node {nid} never enabled: {sorted(set(seq))}"
        first_on = seq.index(State.OPERATION_ENABLED)
        assert State.SWITCHED_ON in seq[:first_on] or State.READY_TO_SWITCH_ON in seq[:first_on]
        # Controlled stop: the drive leaves OPERATION ENABLED through a shutdown, never a fault or a quick stop.
        last_on = len(seq) - 1 - seq[::-1].index(State.OPERATION_ENABLED)
        after = seq[last_on + 1:]
        assert after and after[-1] in (State.SWITCHED_ON, State.READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED), \
            f"node {nid} did not end shut down: {after[-5:]}"
        assert not {State.FAULT, State.FAULT_REACTION_ACTIVE, State.QUICK_STOP_ACTIVE} & set(seq), \
            f"node {nid} went through a fault or a quick stop"
    assert not [f for f in frames if 0x081 <= f.can_id <= 0x0FF and f.data[:2] != b"\x00\x00"], "EMCY during the run"

    # Tracking against the plant's truth at every SYNC of the motion (see the module docstring).
    from winch_emulator.plant import Plant

    plant = Plant(ROBOT)
    mpc = scaling_from_robot(ROBOT).metres_per_count
    syncs = _cyclic_syncs(frames, len(rows))
    bounds = syncs[1:] + [len(frames)]
    errors, late_errors, late_bounds, warm, missing = [], [], [], None, 0
    # The embedded rig's bound is for cycles on time. The position at SYNC k answers the target of
    # cycle k-2 (sent after SYNC k-2, latched at SYNC k-1, reached at SYNC k; can-protocol.md 1.7),
    # which the controller computes two periods ahead; a period skipped before cycle k-1 or k (a row's
    # `skipped` counts those just before its cycle) stretches those two periods, and the drives lag
    # by the path's motion over the periods skipped: measured in the guest, 50.0 mm per skipped period
    # at 0.2 m/s and 4 Hz, for exactly the two cycles after it. Those cycles are checked against it.
    skipped = [float(r["skipped"] or 0) for r in rows]
    first_running = next(k for k, r in enumerate(rows) if r["phase"] == RUNNING)
    for k, row in enumerate(rows):
        if row["phase"] != RUNNING:
            continue
        counts = {}
        for f in frames[syncs[k] + 1:bounds[k]]:
            nid = f.can_id - 0x180
            if nid in NODES and nid not in counts:
                counts[nid] = pdo.decode_tpdo1(f.data).position_actual
        if len(counts) < len(NODES):
            missing += 1
            continue
        state = plant.settle(np.array([counts[n] * mpc for n in NODES]), warm=warm)
        warm = state
        truth = np.asarray(state.pose_m, dtype=float)
        desired = np.array([float(row["desired_x"]), float(row["desired_y"]), float(row["desired_z"])])
        err = 1000.0 * float(np.linalg.norm(truth - desired))
        # The first two RUNNING cycles fill that pipeline: at most its two periods of motion.
        lag_periods = 2.0 if k < first_running + 2 else skipped[k - 1] + skipped[k]
        if lag_periods:
            late_errors.append(err)
            late_bounds.append(1000.0 * PATH_SPEED_M_S * PERIOD_S * lag_periods + TRACKING_BOUND_MM)
        else:
            errors.append(err)
    n_running = sum(r["phase"] == RUNNING for r in rows)
    assert missing == 0, f"{missing} of {n_running} running cycles lack a TPDO of some drive"
    errors = np.asarray(errors)
    report = {"rate_hz": RATE_HZ, "path_speed_m_s": PATH_SPEED_M_S, "cycles": len(rows), "running_cycles": n_running,
              "overruns": summary["overruns"], "cycles_at_start_or_after_a_skipped_period": len(late_errors),
              "tracking_error_mm": {"rms": float(np.sqrt(np.mean(errors ** 2))), "max": float(errors.max())}
              if len(errors) else None,
              "tracking_error_at_start_or_after_a_skipped_period_max_mm": max(late_errors, default=None),
              "skipped_periods": summary.get("skipped_periods")}
    print("full run:", json.dumps(report))
    (full_run["out"] / "tracking.json").write_text(json.dumps(report, indent=2))
    # The whole trajectory ran: the motion lasted its full duration and ended at its last waypoint.
    last = rows[-1]
    end = [float(last["desired_x"]), float(last["desired_y"]), float(last["desired_z"])]
    from controller.loop.trajectories_data import THESIS_POSES_M

    assert np.allclose(end, THESIS_POSES_M[-1], atol=1e-6), end
    assert n_running >= 0.9 * full_run["duration_s"] * RATE_HZ - summary.get("skipped_periods", 0)
    # How many cycles run on time is the guest's speed, not the controller's behaviour (a contended CI
    # host: 62 overruns in 217 running cycles; this development VM: 54 in 226): every running cycle is
    # checked, against the bound or against its lag; a handful on time is enough to check the bound with.
    assert len(errors) >= MIN_ON_TIME_CYCLES, \
        f"only {len(errors)} running cycles on time, too few to check the tracking bound with " \
        f"(a slower CABLEBOT_HIL_RATE would leave more): {report}"
    assert errors.max() < TRACKING_BOUND_MM, report
    over = [(round(e, 1), round(b, 1)) for e, b in zip(late_errors, late_bounds) if e >= b]
    assert not over, f"cycles after a skipped period lag more than the motion skipped: {over[:10]} {report}"


def test_d_candump_capture_agrees_with_the_controllers_can_log(full_run):
    _summary_, run_dir = _summary(full_run)
    # Each frame keeps the one kernel timestamp in both logs, but two sockets can be handed
    # near-simultaneous frames in different orders (seen: a drive's heartbeat and the master's
    # within 0.5 ms), so both logs are put in timestamp order and each frame of can.log is paired with
    # the capture's frame of the same content within the timestamps' rounding.
    mine = sorted(read_candump_log(run_dir / "can.log"), key=lambda f: f.t)
    dump = sorted(read_candump_log(full_run["capture"]), key=lambda f: f.t)
    assert mine, "the controller's can.log is empty"
    t0, t1 = mine[0].t, mine[-1].t
    # The same interval of the bus as candump saw it: bounded by the controller's own first and last.
    tol = 5e-6  # candump truncates to the microsecond, python-can rounds a float
    window = [f for f in dump if t0 - tol <= f.t <= t1 + tol]
    assert len(window) == len(mine), (len(window), len(mine))
    times = [f.t for f in window]
    used = [False] * len(window)
    for k, a in enumerate(mine):
        j = bisect.bisect_left(times, a.t - tol)
        while j < len(window) and window[j].t <= a.t + tol:
            b = window[j]
            if not used[j] and (a.can_id, a.data, a.extended) == (b.can_id, b.data, b.extended):
                used[j] = True
                break
            j += 1
        else:
            raise AssertionError(f"frame {k}: can.log {a.can_id:03X}#{a.data.hex()} at {a.t:.6f} has no "
                                 f"twin in the candump capture within {tol * 1e6:.0f} us")
    assert all(used)


def test_e_bus_load_from_the_capture_is_below_the_limit(full_run):
    summary, run_dir = _summary(full_run)
    rows = read_cycles(run_dir)
    frames = read_candump_log(full_run["capture"])
    syncs = _cyclic_syncs(frames, len(rows))
    cyclic = frames[syncs[0]:syncs[-1]]  # whole cycles only: SYNC_0 .. just before the last SYNC
    n_cycles = len(syncs) - 1
    triples = [(f.can_id, f.data, f.extended) for f in cyclic]
    worst = busload.bits_of_frames(triples, exact=False)
    exact = busload.bits_of_frames(triples, exact=True)
    elapsed = frames[syncs[-1]].t - frames[syncs[0]].t
    result = {
        "bitrate_bit_s": BITRATE, "max_load": MAX_LOAD, "rate_hz": RATE_HZ, "cycles": n_cycles,
        "frames_per_cycle": len(cyclic) / n_cycles,
        "bits_per_cycle_worst": worst / n_cycles, "bits_per_cycle_exact": exact / n_cycles,
        # the load of these frames at the configured rate, and over the capture's own wall time
        "load_at_rate_worst": busload.bus_load(worst / n_cycles, RATE_HZ, BITRATE),
        "load_at_rate_exact": busload.bus_load(exact / n_cycles, RATE_HZ, BITRATE),
        "load_observed_worst": worst / elapsed / BITRATE,
        # the same frames per cycle at the controller's default rate (100 Hz) and its top rate
        "load_at_100hz_worst": busload.bus_load(worst / n_cycles, 100.0, BITRATE),
        "load_at_1khz_worst": busload.bus_load(worst / n_cycles, 1000.0, BITRATE),
    }
    print("bus load:", json.dumps(result))
    (full_run["out"] / "busload.json").write_text(json.dumps(result, indent=2))
    # Every cycle carries at least SYNC + one RPDO and one TPDO per drive.
    assert result["frames_per_cycle"] >= 1 + 2 * len(NODES)
    assert result["bits_per_cycle_exact"] <= result["bits_per_cycle_worst"]
    assert result["load_at_rate_worst"] < MAX_LOAD
    assert result["load_observed_worst"] < MAX_LOAD
    assert result["load_at_100hz_worst"] < MAX_LOAD


# ----------------------------------------------------------------------------------------------
# (b) the emulator killed mid-run
# ----------------------------------------------------------------------------------------------

def test_b_emulator_killed_controller_detects_and_stops(vcan0, tmp_path):
    emulator = _emulator(tmp_path / "emulator", plant="dynamic")  # the HIL scenario on the dynamic plant
    dump = Candump(tmp_path)
    # The preflight (cablebot check) runs in the full run; here it would only cost a process start.
    ctl = _controller(tmp_path, "emu_killed", 120.0, "--skip-preflight",
                      "--set", f"payload.load_cell_hold_s={DYNAMIC_HIL_LOAD_CELL_HOLD_S:g}",
                      "--set", f"safety.estimator_window_ms={DYNAMIC_HIL_ESTIMATOR_WINDOW_MS:g}")
    try:
        _wait_running_rows(tmp_path / "logs" / "emu_killed" / "cycles.csv", ctl, 20)
        emulator.stop(signal.SIGKILL)
        rc = ctl.wait(PROC_TIMEOUT_S)
    finally:
        if ctl.popen.poll() is None:
            ctl.stop(signal.SIGKILL)
        emulator.stop(signal.SIGKILL)
        _settle_capture()
        capture = dump.stop()
    _no_traceback(ctl)
    # a fault stop: 1 when the drives' heartbeat loss is seen first, 3 when their TPDOs' loss (a safety
    # kind) is; under TCG either timeout can expire first (both name every drive)
    assert rc in (1, 3), ctl.describe()
    summary, run_dir = run_dir_from_json(ctl.stdout())
    assert summary["stop_reason"] == "fault", summary
    assert summary["faults"], summary

    # Records complete: every executed cycle is in cycles.csv and run.json agrees.
    rows = read_cycles(run_dir)
    run = json.loads((run_dir / "run.json").read_text())
    assert len(rows) == summary["cycles"] == run["summary"]["cycles"]
    assert [int(r["cycle"]) for r in rows] == list(range(len(rows)))
    events = read_events(run_dir)
    faults = [e for e in events if e["kind"] == "fault"]
    assert faults, "events.jsonl has no fault"
    assert events[-1]["kind"] == "stop" and events[-1]["detail"]["reason"] == "fault", events[-1]

    # Detected within the timeout: the drives' last frame on the bus, then the fault cycle's SYNC.
    frames = read_candump_log(capture)
    drive_ids = {0x180 + n for n in NODES} | {pdo.heartbeat_cob_id(n) for n in NODES} | {0x80 + n for n in NODES}
    t_last_drive = max(f.t for f in frames if f.can_id in drive_ids)
    syncs = _cyclic_syncs(frames, len(rows))
    k_fault = min(int(e["cycle"]) for e in faults)
    t_fault = frames[syncs[k_fault]].t
    timeout_s = DRIVE_HB_TIMEOUT_MS / 1000.0
    latency = t_fault - t_last_drive
    print(f"emulator killed: fault '{faults[0]['detail']}' {latency * 1000:.0f} ms after the drives' last frame "
          f"(timeout {timeout_s * 1000:.0f} ms, period {PERIOD_S * 1000:.0f} ms)")
    reason = " ".join(str(e["detail"]) for e in faults)
    assert "heartbeat" in reason or "TPDO" in reason, reason
    # Not before the drives fell silent, and no later than the timeout plus one cycle of the
    # (possibly late) loop: supervision runs once per cycle.
    assert 0 < latency <= timeout_s + 2 * PERIOD_S + 0.5 * (SLOW > 1), latency


# ----------------------------------------------------------------------------------------------
# (c) the controller killed mid-run
# ----------------------------------------------------------------------------------------------

def _sdo_upload(bus: can.BusABC, nid: int, index: int, sub: int) -> int:
    """Expedited SDO upload (CiA 301) from the test, as a second master would read a drive."""
    req = bytes([0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0])
    bus.send(can.Message(arbitration_id=pdo.sdo_rx_cob_id(nid), data=req, is_extended_id=False))
    deadline = time.monotonic() + 2.0 * SLOW
    while time.monotonic() < deadline:
        m = bus.recv(timeout=0.5)
        if m is None or m.arbitration_id != pdo.sdo_tx_cob_id(nid):
            continue
        assert m.data[0] != 0x80, f"SDO abort 0x{int.from_bytes(m.data[4:8], 'little'):08X} reading {index:04X}:{sub}"
        if m.data[1:4] == req[1:4]:
            n_unused = (m.data[0] >> 2) & 3 if m.data[0] & 1 else 0
            return int.from_bytes(m.data[4:8 - n_unused], "little", signed=False)
    raise AssertionError(f"no SDO answer from node {nid} for {index:04X}:{sub}")


#: The CiA 402 state the 0x6007 abort-connection option leads to (with 0x605A = 6 for quick stop).
ABORT_REACTION_STATE = {1: {State.FAULT, State.FAULT_REACTION_ACTIVE}, 2: {State.SWITCH_ON_DISABLED},
                        3: {State.QUICK_STOP_ACTIVE}}


def test_c_controller_killed_drives_quick_stop(vcan0, tmp_path):
    # Free-running: the drives keep their own time when the master falls silent (in lockstep, time
    # only moves with SYNC, so no consumer timeout could ever expire).
    emulator = _emulator(tmp_path / "emulator", "--free-running")
    dump = Candump(tmp_path)
    ctl = _controller(tmp_path, "ctl_killed", 120.0, "--skip-preflight",
                      "--set", f"safety.encoder_debounce_ms={FREE_RUNNING_ENCODER_DEBOUNCE_MS:.0f}")
    try:
        _wait_running_rows(tmp_path / "logs" / "ctl_killed" / "cycles.csv", ctl, 20)
        ctl.stop(signal.SIGKILL)
        t_kill = time.time()
        consumer_s = MASTER_HB_TIMEOUT_MS / 1000.0
        time.sleep(consumer_s + 2.0 + 0.2 * SLOW)  # let the drives' consumer timeout expire and react
        with can.Bus(interface="socketcan", channel=vcan0,
                     can_filters=[{"can_id": 0x580, "can_mask": 0x780, "extended": False}]) as bus:
            after = {nid: {"statusword": _sdo_upload(bus, nid, obj.STATUSWORD, 0),
                           "abort_option": _sdo_upload(bus, nid, obj.ABORT_CONNECTION_OPTION, 0),
                           "error_code": _sdo_upload(bus, nid, obj.ERROR_CODE, 0)} for nid in NODES}
        assert emulator.popen.poll() is None, emulator.describe()
    finally:
        if ctl.popen.poll() is None:
            ctl.stop(signal.SIGKILL)
        _settle_capture()
        capture = dump.stop()
        emulator.stop(signal.SIGINT)
    _no_traceback(emulator)
    frames = read_candump_log(capture)
    master_ids = {obj.COB_SYNC, pdo.heartbeat_cob_id(MASTER)} | {0x200 + n for n in NODES}
    t_master_last = max(f.t for f in frames if f.can_id in master_ids)
    assert t_master_last <= t_kill + 0.5
    # A kill between a cycle's SYNC and its heartbeat leaves a SYNC (and RPDOs) after the last heartbeat.
    t_heartbeat_last = max(f.t for f in frames if f.can_id == pdo.heartbeat_cob_id(MASTER))
    report = {}
    for nid in NODES:
        emcy = [(f.t, pdo.decode_emcy(f.data).code) for f in frames
                if f.can_id == pdo.emcy_cob_id(nid) and f.t > t_master_last]
        codes = [c for _, c in emcy]
        loss = [(t, c) for t, c in emcy if c in (obj.EMCY_HEARTBEAT, obj.EMCY_RPDO_TIMEOUT)]
        assert loss, f"node {nid}: no EMCY 0x8130/0x8250 after the master fell silent; EMCY seen: {[hex(c) for c in codes]}"
        # The heartbeat consumer measures from the master's last heartbeat: never before its timeout.
        hb = [t for t, c in loss if c == obj.EMCY_HEARTBEAT]
        if hb:
            assert hb[0] - t_heartbeat_last >= consumer_s - 0.01, (nid, hb[0] - t_heartbeat_last)
        state = decode_statusword(after[nid]["statusword"])
        option = after[nid]["abort_option"]
        assert option in ABORT_REACTION_STATE, f"node {nid}: 0x6007 = {option} (no reaction configured)"
        assert state in ABORT_REACTION_STATE[option], f"node {nid}: {state.name} after the loss, 0x6007 = {option}"
        assert after[nid]["error_code"] in (obj.EMCY_HEARTBEAT, obj.EMCY_RPDO_TIMEOUT, obj.EMCY_SYNC_LOSS), \
            f"node {nid}: 0x603F = 0x{after[nid]['error_code']:04X}"
        report[nid] = {"emcy": [hex(c) for c in codes], "state": state.name, "0x6007": option,
                       "first_loss_emcy_after_ms": round(1000 * (loss[0][0] - t_master_last)),
                       "heartbeat_loss_after_last_heartbeat_ms": round(1000 * (hb[0] - t_heartbeat_last)) if hb else None}
    print("controller killed:", json.dumps(report))


# ----------------------------------------------------------------------------------------------
# (f) a scenario played by the emulator process (python -m winch_emulator --scenario)
# ----------------------------------------------------------------------------------------------

#: When the scenario's fault is raised, s after every drive is in OPERATION ENABLED (a few periods in).
SCENARIO_FAULT_AT_S = 6.0 * PERIOD_S
SCENARIO_NODE = NODES[2]


def test_f_a_scenario_fault_on_the_emulator_process_stops_the_run(vcan0, tmp_path):
    scenario = tmp_path / "fault.toml"
    scenario.write_text(f'[[event]]\nat_s = {SCENARIO_FAULT_AT_S!r}\nkind = "raise-fault"\n'
                        f'node = {SCENARIO_NODE}\ncode = 0x2310\n')
    emulator = _emulator(tmp_path / "emulator", "--scenario", str(scenario))
    ctl = _controller(tmp_path, "scenario", 120.0, "--skip-preflight")
    try:
        rc = ctl.wait(PROC_TIMEOUT_S)
    finally:
        if ctl.popen.poll() is None:
            ctl.stop(signal.SIGKILL)
        emulator.stop(signal.SIGINT)
    _no_traceback(ctl)
    _no_traceback(emulator)
    assert rc == 1, ctl.describe()
    summary, run_dir = run_dir_from_json(ctl.stdout())
    assert summary["stop_reason"] == "fault" and summary["faults"][0]["node"] == SCENARIO_NODE, summary
    rows = read_cycles(run_dir)
    k0 = next(int(r["cycle"]) for r in rows if r["phase"] == RUNNING)
    # Lockstep emulator: its time is the SYNC count, so the fault is seen a fixed number of cycles
    # after the enable (+- the enabling cycle and the TPDO's one-cycle delay).
    n = round(SCENARIO_FAULT_AT_S / PERIOD_S)
    assert n - 2 <= summary["faults"][0]["cycle"] - k0 <= n + 3, (summary["faults"][0], k0)
    events = read_events(run_dir)
    assert any(e["kind"] == "emcy" and e["node"] == SCENARIO_NODE for e in events)
