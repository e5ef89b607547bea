"""`cablebot serve` on the embedded rig (static plant, paced at 100 Hz), driven through its socket by
the tests' own client (tests/service_harness.py): the Done-when list of issue 24.

Times are the rig's: the embedded rig's plant advances one period per SYNC, so its time is the state's
``cycle`` (SYNCs sent) times the period, whatever the test's wall clock or the periods a loaded
machine skipped.
"""

from __future__ import annotations

import json
import math
import time

import pytest

from service_harness import Client, Serve, dist_mm, events, rpdo_targets

START = [-3.0, -4.0, 1.0]   # the description's start pose (the dock)
PERIOD = 0.01               # 100 Hz

# paced at 100 Hz on the real clock: the slow tier, alone (never beside another test on xdist's workers)
pytestmark = [pytest.mark.slow, pytest.mark.paced]


def _speed(s) -> float:
    return math.sqrt(sum(v * v for v in s["truth"]["velocity_m_s"]))


def _settled(c: Client, timeout: float = 10.0):
    return c.wait(lambda s: _speed(s) < 0.002, timeout, what="the plant at rest")


def test_serve_goto_pause_resume_path_stop_jog_estop_reset(tmp_path):
    srv = Serve(tmp_path, tmp_path / "state")
    try:
        c, s = srv.up()
        # the first day: an empty state directory, nothing moves until the surveyed pose is given
        assert s["state"] == "needs-reference" and s["reference"] is None
        r = c.call("goto", {"pose_m": [-3.0, -3.6, 1.0]})
        assert not r["ok"] and r["error"]["code"] == "refused" and "needs-reference" in r["error"]["message"]
        c.ok("reference", {"pose_m": START})
        s = c.wait(lambda s: s["state"] == "idle", 20, what="idle after the reference")
        assert s["reference"]["source"] == "set"
        c.ok("subscribe", {"rate_hz": 20})

        # goto, pause mid-way: at rest within 2 s, holds within 2 mm; resume: arrives within 3 mm
        target = [-3.0, -3.6, 1.0]
        job = c.ok("goto", {"pose_m": target, "speed_m_s": 0.05})["job"]
        c.wait(lambda s: s["job"] is not None and s["job"]["progress"] >= 0.4, 40, what="40 % of the goto")
        c.ok("pause")
        k_pause = c.status()["cycle"]  # (the pause was queued before this status: it acts by this cycle)
        s = c.wait(lambda s: s["state"] == "paused" and _speed(s) < 0.002, 10, what="paused at rest")
        assert (s["cycle"] - k_pause) * PERIOD <= 2.0, (s["cycle"] - k_pause) * PERIOD
        held = [c.status()["truth"]["pose_m"] for _ in range(3)]
        k_end = s["cycle"] + 2.0 / PERIOD
        while c.status()["cycle"] < k_end:
            held.append(c.status()["truth"]["pose_m"])
            time.sleep(0.05)
        spread = max(dist_mm(a, b) for a in held for b in held)
        assert spread <= 2.0, spread
        assert 50.0 < dist_mm(held[0], START) < 350.0  # on the way, not at either end
        c.ok("resume")
        ev = c.wait_job(job, 60)
        assert ev["outcome"] == "done"
        s = _settled(c)
        assert dist_mm(s["truth"]["pose_m"], target) <= 3.0, s["truth"]["pose_m"]

        # a path with a stop: the job ends where it comes to rest, the queue is cleared
        wps = [[-3.0, -3.6, 2.0], [-2.7, -3.6, 2.0]]
        job = c.ok("path", {"waypoints_m": wps})["job"]
        queued = c.ok("goto", {"pose_m": START})["job"]
        c.wait(lambda s: s["state"] == "moving" and dist_mm(s["truth"]["pose_m"], target) > 30.0, 30,
               what="the path under way")
        c.ok("stop")
        assert c.wait_job(job, 20)["outcome"] == "stopped"
        assert c.wait_job(queued, 5)["outcome"] == "stopped"
        s = c.wait(lambda s: s["state"] == "idle", 10, what="idle after the stop")
        assert s["queue"] == 0 and s["job"] is None
        s = _settled(c)
        stop_pose = s["truth"]["pose_m"]
        assert dist_mm(stop_pose, wps[0]) > 20.0  # it did not finish the leg

        # a jog that is not renewed comes to rest by itself; a renewed one goes further
        job = c.ok("jog", {"velocity_m_s": [0.05, 0.0, 0.0]})["job"]
        assert c.wait_job(job, 15)["outcome"] == "done"
        s = _settled(c)
        short = dist_mm(s["truth"]["pose_m"], stop_pose)
        assert short < 20.0
        p0 = s["truth"]["pose_m"]
        job = c.ok("jog", {"velocity_m_s": [0.05, 0.0, 0.0]})["job"]
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            r = c.ok("jog", {"velocity_m_s": [0.05, 0.0, 0.0]})
            assert r["job"] == job   # a renewal is the same job
            time.sleep(0.1)
        assert c.wait_job(job, 20)["outcome"] == "done"
        s = _settled(c)
        assert dist_mm(s["truth"]["pose_m"], p0) > 3.0 * max(short, 5.0)

        # estop: faulted, every command but status and reset refused; reset once the drives stopped
        c.ok("estop")
        s = c.wait(lambda s: s["state"] == "faulted", 5, what="faulted")
        assert s["faults"][0]["kind"] == "estop"
        r = c.call("goto", {"pose_m": START})
        assert not r["ok"] and r["error"]["code"] == "refused"
        c.wait(lambda s: not s["causes"], 10, what="the drives stopped")
        c.ok("reset")
        s = c.wait(lambda s: s["state"] == "idle", 10, what="idle after the reset")
        job = c.ok("goto", {"pose_m": START, "speed_m_s": 0.1})["job"]
        assert c.wait_job(job, 60)["outcome"] == "done"
        s = _settled(c)
        assert dist_mm(s["truth"]["pose_m"], START) <= 3.0
        c.close()
    finally:
        rc = srv.terminate()
    assert rc == 0, srv.err()
    trans = [(e["detail"]["from"], e["detail"]["to"]) for e in events(srv.run_dir()) if e["kind"] == "service"]
    for t in [("starting", "needs-reference"), ("needs-reference", "idle"), ("idle", "moving"), ("moving", "paused"),
              ("paused", "moving"), ("moving", "stopping"), ("stopping", "idle"), ("idle", "faulted"),
              ("faulted", "idle")]:
        assert t in trans, (t, trans)


def _last_truth(run_dir):
    """The plant's pose in the last cycle with truth (cycles.csv)."""
    import csv

    with open(run_dir / "cycles.csv") as f:
        rows = list(csv.DictReader(f))
    for r in reversed(rows):
        if r["true_x"] not in ("", "nan"):
            return [float(r["true_x"]), float(r["true_y"]), float(r["true_z"])]
    raise AssertionError("no truth in cycles.csv")


def test_restart_after_sigterm_mid_goto_starts_where_the_robot_is(tmp_path):
    state = tmp_path / "state"
    a = Serve(tmp_path, state, name="a")
    try:
        c, s = a.up()
        c.ok("reference", {"pose_m": START})
        c.wait(lambda s: s["state"] == "idle", 20, what="idle")
        goal = [-3.0, -2.5, 1.5]
        c.ok("goto", {"pose_m": goal, "speed_m_s": 0.2})
        c.wait(lambda s: s["job"] is not None and s["job"]["progress"] >= 0.3, 60, what="30 % of the goto")
        c.close()
    finally:
        rc = a.terminate()
    assert rc == 0, a.err()
    ref = json.loads((state / "reference.json").read_text())
    assert ref["reason"] == "controlled stop" and ref["source"] == "set"
    stopped = _last_truth(a.run_dir())
    assert 300.0 < dist_mm(stopped, START) and dist_mm(stopped, goal) > 300.0  # mid-way

    plant_at = "effector.start_pose_m=[{:.6f},{:.6f},{:.6f}]".format(*stopped)
    b = Serve(tmp_path, state, "--plant-set", plant_at, name="b")
    try:
        c, s = b.up()
        assert s["state"] == "idle", s
        assert s["reference"]["source"] == "persisted"
        assert dist_mm(s["pose_m"], s["truth"]["pose_m"]) <= 10.0
        assert dist_mm(s["truth"]["pose_m"], stopped) <= 10.0
        c.ok("subscribe", {"rate_hz": 5})
        job = c.ok("goto", {"pose_m": goal, "speed_m_s": 0.2})["job"]
        assert c.wait_job(job, 90)["outcome"] == "done"
        s = _settled(c)
        assert dist_mm(s["truth"]["pose_m"], goal) <= 3.0
        c.close()
    finally:
        rc = b.terminate()
    assert rc == 0, b.err()

    # the same robot with an empty state directory: nothing moves until the surveyed pose is given
    e = Serve(tmp_path, tmp_path / "empty", "--plant-set", plant_at, name="e")
    try:
        c, s = e.up()
        assert s["state"] == "needs-reference" and s["reference"] is None
        k0 = s["cycle"]
        c.wait(lambda s: s["cycle"] >= k0 + 200, 30, what="2 s in needs-reference")
        targets = rpdo_targets(e.run_dir())  # (what the drainer has written so far)
        assert len(targets) == 4 and all(len(v) > 100 for v in targets.values())
        assert all(len(set(v)) == 1 for v in targets.values()), {n: sorted(set(v))[:5] for n, v in targets.items()}
        r = c.call("path", {"name": "thesis"})
        assert not r["ok"] and r["error"]["code"] == "refused"
        c.ok("reference", {"pose_m": stopped})
        s = c.wait(lambda s: s["state"] == "idle", 20, what="idle after the reference")
        assert s["reference"]["source"] == "set" and dist_mm(s["pose_m"], s["truth"]["pose_m"]) <= 10.0
        c.close()
    finally:
        rc = e.terminate()
    assert rc == 0, e.err()
    assert json.loads((tmp_path / "empty" / "reference.json").read_text())["source"] == "set"


def test_bad_clients_move_nothing_and_systemd_sees_ready_and_the_watchdog(tmp_path):
    """The bad-client list on the rig (needs-reference: every drive target held), with a fake
    NOTIFY_SOCKET that must see READY=1 once the service is up and WATCHDOG=1 from the loop's health."""
    import signal
    import socket
    import subprocess
    import sys

    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(0.5)
    srv = Serve(tmp_path, tmp_path / "state",
                env={"NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "1000000"})
    got: list[bytes] = []

    def drain():
        while True:
            try:
                got.append(notify.recv(256))
            except socket.timeout:
                return

    try:
        c, s = srv.up()
        assert s["state"] == "needs-reference"
        drain()
        assert got and got[0].startswith(b"READY=1"), got
        c.ok("subscribe", {"rate_hz": 100})
        k0 = c.status()["cycle"]
        # malformed lines, unknown commands
        for line in (b"garbage\n", b"{}\n", b'{"cmd": "goto", "args": {"pose_m": "here"}}\n', b"\x00\x01\n"):
            c.send_raw(line)
            r = c.line()
            while "event" in r:
                r = c.line()
            assert r["error"]["code"] == "bad-request"
        assert c.call("fly", {})["error"]["code"] == "unknown-command"
        # a 1 MB line
        big = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        big.connect(str(srv.sock))
        try:
            big.sendall(b"[" + b"1," * (1 << 19) + b"1]\n")
        except (BrokenPipeError, ConnectionResetError):
            pass
        big.settimeout(5)
        first = big.recv(65536).split(b"\n")[0]
        assert json.loads(first)["error"]["code"] == "bad-request"
        # 50 idle connections, a subscriber that never reads, a client killed mid-line
        idle = [socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(50)]
        for s_ in idle:
            s_.connect(str(srv.sock))
        lazy = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        lazy.connect(str(srv.sock))
        lazy.sendall(b'{"id": 1, "cmd": "subscribe", "args": {"rate_hz": 100}}\n')
        code = ("import socket,sys,time\ns=socket.socket(socket.AF_UNIX,socket.SOCK_STREAM); s.connect(sys.argv[1])\n"
                "s.sendall(b'{\"id\": 1, \"cmd\": \"reference\", \"args\": {\"pose_m\": [-3, -4,')\n"
                "print('sent', flush=True); time.sleep(60)\n")
        p = subprocess.Popen([sys.executable, "-c", code, str(srv.sock)], stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "sent"
        p.send_signal(signal.SIGKILL)
        p.wait(5)
        # 8 s of that: the lazy subscriber is dropped, the reader's stream goes on
        k_end = c.status()["cycle"] + 800
        states = 0
        while True:
            msg = c.line()
            if msg.get("event") == "state":
                states += 1
                if msg["state"]["cycle"] >= k_end:
                    break
        assert states > 300  # (100 Hz asked; a loaded machine may send fewer, never none)
        lazy.settimeout(10)
        dropped = False
        try:
            while lazy.recv(65536):
                pass
            dropped = True
        except ConnectionResetError:
            dropped = True
        assert dropped
        s = c.status()
        assert s["state"] == "needs-reference" and s["reference"] is None and not s["faults"]
        drain()
        assert b"WATCHDOG=1" in got and len([g for g in got if g == b"WATCHDOG=1"]) >= 8, got
        for s_ in idle:
            s_.close()
        c.close()
    finally:
        rc = srv.terminate()
    assert rc == 0, srv.err()
    drain()
    assert b"STOPPING=1" in got
    targets = rpdo_targets(srv.run_dir())
    assert all(len(v) > 800 for v in targets.values())
    assert all(len(set(v)) == 1 for v in targets.values()), {n: sorted(set(v))[:5] for n, v in targets.items()}


MISMATCH = ("--plant-set", "cable.axial_stiffness_N=16000000", "--plant-set", "cable.density_kg_m3=8646")  # EA -20 %, +10 %


def test_calibrate_keeps_the_rope_and_a_later_start_applies_it(tmp_path):
    """On a plant whose rope differs from the model's (EA -20 %, density +10 %): `calibrate` at rest
    identifies it and writes rope.json; a later serve with the same state directory applies it from
    its start (and its reference from rope.json's rope), and tracks a goto within 3 mm."""
    state = tmp_path / "state"
    a = Serve(tmp_path, state, *MISMATCH, name="a")
    try:
        c, s = a.up()
        c.ok("reference", {"pose_m": START})
        c.wait(lambda s: s["state"] == "idle", 20, what="idle")
        c.ok("subscribe", {"rate_hz": 5})
        job = c.ok("calibrate")["job"]
        assert c.wait_job(job, 120)["outcome"] == "done"
        c.close()
    finally:
        rc = a.terminate()
    assert rc == 0, a.err()
    rope = json.loads((state / "rope.json").read_text())
    assert abs(rope["ea_scale"] - 0.8) < 0.06 and abs(rope["rope_weight_scale"] - 1.1) < 0.02, rope
    b = Serve(tmp_path, state, *MISMATCH, name="b")
    try:
        c, s = b.up()
        assert s["state"] == "idle" and s["reference"]["source"] == "persisted"
        c.ok("subscribe", {"rate_hz": 5})
        goal = [-3.0, -2.5, 1.5]
        job = c.ok("goto", {"pose_m": goal, "speed_m_s": 0.2})["job"]
        assert c.wait_job(job, 120)["outcome"] == "done"
        s = _settled(c)
        assert dist_mm(s["truth"]["pose_m"], goal) <= 3.0
        c.close()
    finally:
        rc = b.terminate()
    assert rc == 0, b.err()
    applied = [e for e in events(b.run_dir()) if e["kind"] == "config" and e["detail"].get("step") == "rope calibration applied"]
    assert applied and abs(applied[0]["detail"]["ea_scale"] - rope["ea_scale"]) < 1e-12
    # the tracking error of every cycle (cycles.csv: the plant's truth at that very SYNC against the desired pose)
    import csv

    with open(b.run_dir() / "cycles.csv") as f:
        errs = [float(r["tracking_error_mm"]) for r in csv.DictReader(f) if r["tracking_error_mm"] not in ("", "nan")]
    assert len(errs) > 1000 and max(errs) <= 5.0, max(errs)
