"""`cablebot serve --foxglove`: the gateway as serve's child (controller/service/viewer_process.py).

Fast tier: the flag's bad values, the child's scheduling and CPUs, its stop, its death reported as
an event (before and after the recorder exists), and its end with a SIGKILLed parent. The live
service with a Foxglove client is tests/test_serve_foxglove_live.py (slow tier).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from controller.service.viewer_process import ViewerProcess, helper_cpus
from test_viewer import FakeControlSocket

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


class FakeRecorder:
    def __init__(self) -> None:
        self.events: list[tuple] = []

    def event(self, t_s, cycle, kind, node=None, detail=None) -> None:
        self.events.append((t_s, cycle, kind, node, detail))


def wait_for(pred, timeout: float, what: str):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def fake_socket(tmp_path):
    from protocol.robot import load_robot

    r = load_robot()
    fake = FakeControlSocket(tmp_path / "c.sock", r.anchors, r.cable_weight, r.axial_stiffness)
    yield fake
    fake.close()


@pytest.mark.parametrize("value", ["abc", "1.2.3.4:99999"])   # (the parser's cases: test_viewer.py)
def test_bad_foxglove_value_exits_2_naming_the_flag(tmp_path, value):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([PY, "-m", "controller", "serve", "--no-realtime", "--foxglove", value,
                        "--socket", str(tmp_path / "s.sock"), "--state-dir", str(tmp_path / "st"),
                        "--log-dir", str(tmp_path / "logs")], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "--foxglove" in lines[0] and "Traceback" not in p.stderr
    assert not (tmp_path / "s.sock").exists() and not (tmp_path / "logs").exists()   # nothing started


def test_helper_cpus_leave_the_loop_and_the_isolated_cpus():
    assert helper_cpus([1], allowed={0, 1, 2, 3}, isolated={3}) == {0, 2}
    assert helper_cpus(None, allowed={0, 1}, isolated=set()) == {0, 1}
    assert helper_cpus([0, 1], allowed={0, 1}, isolated=set()) is None   # nothing left: keep what it has


def test_the_gateway_child_is_sched_other_off_the_loop_cpu_and_stops_on_sigterm(tmp_path, fake_socket):
    # serve may be pinned and real-time when it starts the child: stand in with SCHED_BATCH (no
    # privilege needed), which the child would inherit if nothing set it back
    before = os.sched_getscheduler(0)
    os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    try:
        loop_cpus = [0] if len(os.sched_getaffinity(0)) > 1 else None
        vp = ViewerProcess(fake_socket.path, ("127.0.0.1", 0), [], loop_cpus=loop_cpus)
        vp.start()
    finally:
        os.sched_setscheduler(0, before, os.sched_param(0))
    rec = FakeRecorder()
    vp.attach(SimpleNamespace(recorder=rec, hooks=SimpleNamespace(_t_rec=2.0, k=200)))
    try:
        pid = vp.proc.pid
        assert os.sched_getscheduler(pid) == os.SCHED_OTHER
        assert os.getpriority(os.PRIO_PROCESS, pid) >= 10   # below the loop's ordinary work
        if loop_cpus:
            assert 0 not in os.sched_getaffinity(pid)
        # it is the gateway, and it subscribed to the socket it was given
        wait_for(lambda: fake_socket.requests, 60, "the gateway's subscribe")
        assert fake_socket.requests[0]["cmd"] == "subscribe"
    finally:
        code = vp.stop()
    assert code == 0                      # SIGTERM: the gateway's controlled stop
    time.sleep(0.3)
    assert rec.events == []               # a stop asked for is no death to report


def test_a_gateway_that_dies_is_reported_once_the_recorder_exists(tmp_path, fake_socket):
    vp = ViewerProcess(fake_socket.path, ("127.0.0.1", 0), [])
    vp.start()
    ctl = SimpleNamespace(recorder=None, hooks=SimpleNamespace(_t_rec=3.5, k=350))
    vp.attach(ctl)                        # attached before the run: no recorder yet
    try:
        wait_for(lambda: fake_socket.requests, 60, "the gateway's subscribe")
        os.kill(vp.proc.pid, signal.SIGKILL)
        wait_for(lambda: vp.returncode is not None, 10, "the watcher to see the exit")
        time.sleep(0.4)
        rec = FakeRecorder()
        ctl.recorder = rec                # the run started
        ev = wait_for(lambda: rec.events, 5, "the viewer event")
    finally:
        vp.stop()
    assert len(ev) == 1
    t_s, cycle, kind, node, detail = ev[0]
    assert (kind, node, cycle, t_s) == ("viewer", None, 350, 3.5)
    assert detail["viewer"] == "exited" and detail["returncode"] == -signal.SIGKILL


def test_the_gateway_ends_with_a_killed_parent(tmp_path, fake_socket):
    # a stand-in for serve: starts the child as serve does, prints its pid, then waits to be killed
    script = (
        "import sys, time\n"
        "from controller.service.viewer_process import ViewerProcess\n"
        f"vp = ViewerProcess({fake_socket.path!r}, ('127.0.0.1', 0), [])\n"
        "vp.start()\n"
        "print(vp.proc.pid, flush=True)\n"
        "time.sleep(600)\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    parent = subprocess.Popen([PY, "-c", script], cwd=tmp_path, env=env, stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        wait_for(lambda: fake_socket.requests, 60, "the gateway's subscribe")
        parent.kill()
        parent.wait(10)

        def gone() -> bool:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                return True
            # a zombie of init's until reaped counts as gone
            try:
                return Path(f"/proc/{child}/stat").read_text().split(")")[1].split()[0] == "Z"
            except OSError:
                return True

        wait_for(gone, 15, "the orphaned gateway to end")
    finally:
        if parent.poll() is None:
            parent.kill()
