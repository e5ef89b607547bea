"""`cablebot serve` across a restart on a real SocketCAN ``vcan0``: the emulator one process that keeps
running (its drives keep their absolute counts, its plant stays where the robot stopped) while two
``serve`` processes come and go (issue 24, "the same sequence on vcan").

1. ``serve`` A with an empty state directory of its own: ``needs-reference``, a ``goto`` refused, and
   not one RPDO1 target changes on the bus (``candump -l``) until ``reference X Y Z`` at the pose the
   plant has; then a ``goto`` through the control socket; SIGTERM mid-way: a controlled stop (exit 0)
   that persists the reference (``reason`` "controlled stop").
2. ``serve`` B with the same state directory (``--skip-preflight``, as the unit starts it after its
   ``ExecStartPre=``): ``idle`` with ``reference.source`` ``persisted``, its pose within 10 mm of the
   plant's, and it finishes a ``goto``.

Each ``serve`` start costs about 3 minutes under the guest's software emulation: the empty state
directory's wait is the first serve's, not a third process.

The plant's truth: the emulator does not publish its plant state; the drives' TPDO1 carry every
encoder count at each SYNC, and the rig's length convention (protocol/units.py) makes the paid-out
unstretched length ``counts * metres_per_count``. The plant's own solver
(:class:`winch_emulator.plant.Plant`, the emulator's static plant, written independently of the
controller's estimator) gives the pose the emulated robot has with those lengths (as scenario (a) of
test_scenarios.py does). The poses given to ``reference`` are that truth too: the surveyed pose.

Lean for the guest's software emulation: one emulator, the static plant, a few Hz
(``CABLEBOT_HIL_RATE``, 4 Hz), short moves at 0.1 m/s, the rope identification off (the restart is
under test, not the rope).
"""

from __future__ import annotations

import json
import shutil
import tempfile
import os
import signal
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from hil_support import CHANNEL, SLOW, Candump, Proc, read_candump_log, receivers, start_emulator
from protocol import pdo
from protocol.robot import load_robot
from protocol.units import scaling_from_robot

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the service tests' socket client
from service_harness import Client, dist_mm  # noqa: E402

pytestmark = pytest.mark.vcan

ROBOT = load_robot()
NODES = list(ROBOT.node_ids)
RATE_HZ = float(os.environ.get("CABLEBOT_HIL_RATE", "4"))
PERIOD_S = 1.0 / RATE_HZ
#: The heartbeat consumer timeouts span several periods at the guest's slow rate (test_scenarios.py
#: says why: one heartbeat a cycle; a starved process now and then).
MASTER_HB_TIMEOUT_MS = max(float(ROBOT.section("bus")["master_heartbeat_timeout_ms"]), 4000.0 * PERIOD_S)
DRIVE_HB_TIMEOUT_MS = max(float(ROBOT.section("bus")["drive_heartbeat_timeout_ms"]), 4000.0 * PERIOD_S)
#: Generous limits under software emulation (behaviour, not speed).
START_TIMEOUT_S = 600.0 if SLOW > 1 else 120.0
JOB_TIMEOUT_S = 60.0 * max(1.0, SLOW / 3.0)
SPEED_M_S = 0.1
GOAL = [-3.0, -3.5, 1.2]   # 0.54 m from the dock: the first serve is stopped on the way


def _emulator(out: Path) -> Proc:
    before = receivers()
    assert before == 0, f"{before} CAN sockets already bound to {CHANNEL}: a process of an earlier test is still there"
    proc = start_emulator(out, ["--period-ms", f"{1000 * PERIOD_S:g}"], plant="static")
    deadline = time.monotonic() + 60 * SLOW
    while receivers() <= before:
        assert proc.popen.poll() is None, f"the emulator ended at start:\n{proc.describe()}"
        assert time.monotonic() < deadline, f"the emulator never bound to {CHANNEL}:\n{proc.describe()}"
        time.sleep(0.1)
    return proc


class _Serve:
    """``python -m controller serve`` on vcan0 (this worktree's code: PYTHONPATH), its socket in ``out``."""

    def __init__(self, out: Path, state_dir: Path, name: str, sock_dir: Path, extra: tuple[str, ...] = ()) -> None:
        self.sock = sock_dir / f"{name}.sock"
        self.log_dir = out / f"{name}-logs"
        argv = [sys.executable, "-m", "controller", "serve", "--interface", "socketcan", "--channel", CHANNEL,
                "--rate", f"{RATE_HZ:g}", "--no-realtime", "--state-dir", str(state_dir), "--socket", str(self.sock),
                "--log-dir", str(self.log_dir), "--run-id", name, "--rope-identification", "off",
                "--set", f"bus.master_heartbeat_timeout_ms={MASTER_HB_TIMEOUT_MS:.0f}",
                "--set", f"bus.drive_heartbeat_timeout_ms={DRIVE_HB_TIMEOUT_MS:.0f}", *extra]
        self.proc = Proc(name, argv, out)

    def up(self) -> tuple[Client, dict]:
        """A client once the service has left ``starting``."""
        t_end = time.monotonic() + START_TIMEOUT_S
        c = None
        while c is None:
            assert self.proc.popen.poll() is None, f"serve ended at start:\n{self.proc.describe()}"
            try:
                c = Client(self.sock, timeout=30.0 * SLOW)
            except OSError:
                assert time.monotonic() < t_end, f"no control socket:\n{self.proc.describe()}"
                time.sleep(0.5)
        s = c.wait(lambda s: s["state"] != "starting", max(1.0, t_end - time.monotonic()), poll=0.5,
                   what="the end of starting")
        return c, s

    def terminate(self) -> int:
        return self.proc.stop(signal.SIGTERM, timeout=60.0 * max(1.0, SLOW / 3.0))


def _truth(warm=None):
    """The emulated plant's pose now (see the module docstring): the next TPDO1 of every drive (the
    lockstep emulator sends them at each SYNC: only while a serve runs)."""
    from winch_emulator.plant import Plant

    mpc = scaling_from_robot(ROBOT).metres_per_count
    cobs = {0x180 + n: n for n in NODES}
    bus = can.Bus(interface="socketcan", channel=CHANNEL,
                  can_filters=[{"can_id": c, "can_mask": 0x7FF, "extended": False} for c in cobs])
    counts: dict[int, int] = {}
    try:
        t_end = time.monotonic() + 30.0 * SLOW
        while len(counts) < len(NODES):
            assert time.monotonic() < t_end, f"no TPDO1 of nodes {sorted(set(NODES) - set(counts))}"
            m = bus.recv(timeout=1.0)
            if m is not None and m.arbitration_id in cobs and len(m.data) >= 8:
                counts[cobs[m.arbitration_id]] = pdo.decode_tpdo1(bytes(m.data)).position_actual
    finally:
        bus.shutdown()
    state = Plant(ROBOT).settle(np.array([counts[n] * mpc for n in NODES]), warm=warm)
    return [float(v) for v in state.pose_m]


def _at_rest(c: Client) -> dict:
    return c.wait(lambda s: s["state"] == "idle" and s["job"] is None, JOB_TIMEOUT_S, poll=0.5, what="idle")


def test_serve_restarts_on_vcan_from_the_persisted_reference_and_waits_without_one(vcan0, tmp_path, monkeypatch):
    # the processes run this tree's code (the environment's editable install may be another checkout)
    repo = str(Path(__file__).resolve().parents[2])
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (repo, os.environ.get("PYTHONPATH")) if p))
    emulator = _emulator(tmp_path / "emulator")
    try:
        _sequence(tmp_path)
    finally:
        assert emulator.popen.poll() is None, f"the emulator ended during the sequence:\n{emulator.describe()}"
        emulator.stop(signal.SIGINT)


def _sequence(tmp: Path) -> None:
    # the control sockets on a local file system: the guest's results folder (tmp's) is a 9p share,
    # where bind() on a UNIX socket fails (ENXIO)
    socks = Path(tempfile.mkdtemp(prefix="cablebot-hil-"))
    try:
        _steps(tmp, socks)
    finally:
        shutil.rmtree(socks, ignore_errors=True)


def _steps(tmp: Path, socks: Path) -> None:
    state = tmp / "state"
    # 1. the first serve, an empty state directory: it waits in needs-reference and not one RPDO1 target
    #    changes until the surveyed pose is given; then a goto, and SIGTERM mid-way
    dump = Candump(tmp)
    a = _Serve(tmp, state, "a", socks)
    try:
        try:
            c, s = a.up()
            assert s["state"] == "needs-reference" and s["reference"] is None, s
            k0 = s["cycle"]
            c.wait(lambda s: s["cycle"] >= k0 + 8, 20.0 * PERIOD_S * SLOW, poll=0.5, what="8 cycles in needs-reference")
            r = c.call("goto", {"pose_m": GOAL})
            assert not r["ok"] and r["error"]["code"] == "refused", r
            dock = _truth()
            t_ref = time.time()  # candump's timestamps are the wall clock's
            c.ok("reference", {"pose_m": dock})
            s = _at_rest(c)
            assert s["reference"]["source"] == "set" and dist_mm(s["pose_m"], dock) <= 10.0, s
        finally:
            capture = dump.stop()  # (what the kernel queued before the reference is long drained)
        c.ok("goto", {"pose_m": GOAL, "speed_m_s": SPEED_M_S})
        c.wait(lambda s: s["job"] is not None and s["job"]["progress"] >= 0.3, JOB_TIMEOUT_S, poll=0.25,
               what="30 % of the goto")
        c.close()
    finally:
        rc = a.terminate()
    assert rc == 0, a.proc.describe()
    assert "Traceback" not in a.proc.stderr(), a.proc.stderr()[-3000:]
    targets: dict[int, list[int]] = {}
    for f in read_candump_log(capture):
        if 0x201 <= f.can_id <= 0x27F and len(f.data) == 6 and f.t < t_ref:
            targets.setdefault(f.can_id - 0x200, []).append(pdo.decode_rpdo1(f.data).target_position)
    assert sorted(targets) == sorted(NODES) and all(len(v) >= 8 for v in targets.values()), \
        {n: len(v) for n, v in targets.items()}
    assert all(len(set(v)) == 1 for v in targets.values()), {n: sorted(set(v))[:5] for n, v in targets.items()}
    ref = json.loads((state / "reference.json").read_text())
    assert ref["reason"] == "controlled stop" and ref["source"] == "set", ref

    # 2. the same state directory, the robot where it stopped (the emulator never restarted); started as
    #    the unit starts it after its ExecStartPre= preflight (the first serve ran the preflight itself)
    b = _Serve(tmp, state, "b", socks, ("--skip-preflight",))
    try:
        c, s = b.up()
        assert s["state"] == "idle", s
        assert s["reference"]["source"] == "persisted", s["reference"]
        # (the lockstep emulator answers SYNCs only: its truth is read while a serve runs)
        truth = _truth()
        assert dist_mm(truth, dock) > 100.0 and dist_mm(truth, GOAL) > 100.0, (dock, truth)  # stopped mid-way
        assert dist_mm(ref["pose_m"], truth) <= 10.0, (ref["pose_m"], truth)  # persisted where it stopped
        assert dist_mm(s["pose_m"], truth) <= 10.0, (s["pose_m"], truth)
        c.ok("subscribe", {"rate_hz": 1})
        job = c.ok("goto", {"pose_m": GOAL, "speed_m_s": SPEED_M_S})["job"]
        assert c.wait_job(job, JOB_TIMEOUT_S)["outcome"] == "done"
        s = _at_rest(c)
        end = _truth()
        # at the goal: the static twin at rest (the embedded rig's bound is 3 mm; 5 here for the slow rate)
        assert dist_mm(end, GOAL) <= 5.0, (end, GOAL)
        c.close()
    finally:
        rc = b.terminate()
    assert rc == 0, b.proc.describe()
