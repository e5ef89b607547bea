"""The control socket's thread (controller/service/server.py) against bad clients, without a rig:
the service's loop side stands still (state ``starting``), the server must answer or drop each bad
client and keep serving the others. (On the rig, with the drive targets watched: test_service_rig.py.)"""

from __future__ import annotations

import json
import os
import signal
import socket
import stat
import subprocess
import sys
import time

import pytest

from controller.service import server as srv_mod
from controller.service.control import Control
from controller.service.jobs import ServiceLoop
from controller.service.motion import OnlineMotion
from controller.service.notify import Notifier
from controller.service.server import ControlServer
from protocol.robot import load_robot

from service_harness import Client


@pytest.fixture(scope="module")
def robot():
    return load_robot(None)


@pytest.fixture
def server(tmp_path, robot):
    from controller.mechanics.model import RobotModel

    svc = ServiceLoop(robot, OnlineMotion(robot.start_pose, 0.5, 0.5, 0.1), str(tmp_path), 100.0)
    s = ControlServer(tmp_path / "c.sock", Control(svc, RobotModel.from_description(robot)))
    s.start()
    yield s
    s.stop()


def _alive(server) -> None:
    c = Client(server.path, timeout=5)
    try:
        assert c.status()["state"] == "starting"
    finally:
        c.close()


def _closed(sock: socket.socket, timeout: float = 5.0) -> bytes:
    """Everything until the server closes the connection."""
    sock.settimeout(timeout)
    data = b""
    while True:
        try:
            chunk = sock.recv(65536)
        except ConnectionResetError:
            return data
        if not chunk:
            return data
        data += chunk


def test_the_socket_is_0660_and_a_stale_one_is_replaced(tmp_path, robot, server):
    assert stat.S_IMODE(os.stat(server.path).st_mode) == 0o660
    other = ControlServer(server.path, server.control)
    with pytest.raises(OSError, match="another service"):
        other.listen()
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()  # a file nobody listens at
    third = ControlServer(stale, server.control)
    third.listen()
    third.stop()


def test_malformed_lines_get_bad_request_and_the_connection_stays(server):
    c = Client(server.path, timeout=5)
    for line in (b"hello\n", b"[1,2,3]\n", b'{"cmd": "goto", "args": {"pose_m": [1]}}\n', b"\xff\xfe\n",
                 b'{"id": 1, "cmd": "status", "oops": 2}\n'):
        c.send_raw(line)
        r = c.line()
        assert r["ok"] is False and r["error"]["code"] == "bad-request", (line, r)
    assert c.status()["state"] == "starting"
    c.close()


def test_unknown_commands_and_refusals(server):
    c = Client(server.path, timeout=5)
    r = c.call("selfdestruct")
    assert r["error"]["code"] == "unknown-command" and r["id"] == c.n
    r = c.call("goto", {"pose_m": [0, 0, 1]})
    assert r["error"]["code"] == "refused" and "starting" in r["error"]["message"]
    r = c.call("reset")
    assert r["error"]["code"] == "refused"
    assert not server.control.svc.inbox  # nothing refused reaches the loop
    c.close()


def test_a_1_mb_line_is_answered_and_closed_without_buffering_it(server):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(server.path))
    s.settimeout(10)
    try:
        s.sendall(b'{"id": 1, "cmd": "status", "args": {"x": "' + b"a" * (1 << 20) + b'"}}\n')
    except (BrokenPipeError, ConnectionResetError):
        pass  # closed while we were still sending: that is the point
    data = _closed(s)
    r = json.loads(data.splitlines()[0])
    assert r["error"]["code"] == "bad-request" and "65536" in r["error"]["message"]
    assert server.dropped["overflow"] == 1
    _alive(server)


def test_fifty_idle_connections_and_one_too_many(server):
    idle = []
    for _ in range(srv_mod.MAX_CONNECTIONS):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(server.path))
        idle.append(s)
    deadline = time.monotonic() + 5
    while len(server.conns) < srv_mod.MAX_CONNECTIONS and time.monotonic() < deadline:
        time.sleep(0.01)
    extra = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    extra.connect(str(server.path))
    r = json.loads(_closed(extra).splitlines()[0])
    assert r["error"]["code"] == "busy"
    for s in idle[50:]:
        s.close()
    deadline = time.monotonic() + 5
    while len(server.conns) > 50 and time.monotonic() < deadline:
        time.sleep(0.01)
    _alive(server)   # with 50 idle clients still connected
    for s in idle[:50]:
        s.close()


def test_a_subscriber_that_never_reads_is_dropped_and_others_keep_their_stream(server):
    lazy = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    lazy.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    lazy.connect(str(server.path))
    lazy.sendall(b'{"id": 1, "cmd": "subscribe", "args": {"rate_hz": 100}}\n')
    good = Client(server.path, timeout=5)
    good.ok("subscribe", {"rate_hz": 100})
    t_end = time.monotonic() + 30
    seen = 0
    while server.dropped["slow"] == 0 and time.monotonic() < t_end:
        msg = good.line()
        seen += msg.get("event") == "state"
    assert server.dropped["slow"] == 1, server.dropped
    assert seen > 50
    for _ in range(5):  # the reader's stream goes on
        assert good.line()["event"] == "state"
    good.close()
    lazy.close()


def test_a_client_killed_mid_line_loses_its_partial_line(server, tmp_path):
    code = ("import socket,sys,time,os\n"
            "s=socket.socket(socket.AF_UNIX,socket.SOCK_STREAM); s.connect(sys.argv[1])\n"
            "s.sendall(b'{\"id\": 1, \"cmd\": \"goto\", \"args\": {\"pose_m\": [0, 0,')\n"
            "print('sent', flush=True); time.sleep(60)\n")
    p = subprocess.Popen([sys.executable, "-c", code, str(server.path)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "sent"
        deadline = time.monotonic() + 5
        while not any(c.buf.pending for c in server.conns.values()) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert any(c.buf.pending for c in server.conns.values())
        p.send_signal(signal.SIGKILL)
        p.wait(5)
    finally:
        if p.poll() is None:
            p.kill()
    deadline = time.monotonic() + 5
    while server.conns and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not server.conns and not server.control.svc.inbox
    _alive(server)


def test_the_notifier_sends_ready_and_watchdog_to_a_fake_notify_socket(tmp_path):
    sock_path = tmp_path / "notify"
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(sock_path))
    rx.settimeout(2)
    n = Notifier({"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "2000000"})
    assert n.watchdog_s == 2.0
    assert n.ready() and n.watchdog()
    assert rx.recv(100).startswith(b"READY=1")
    assert rx.recv(100) == b"WATCHDOG=1"
    rx.close()
    assert not Notifier({}).ready()  # not under systemd: nothing, no error
    assert Notifier({"NOTIFY_SOCKET": "x", "WATCHDOG_USEC": "5", "WATCHDOG_PID": "1"}).watchdog_s == 0.0


def test_a_notify_socket_that_is_not_read_never_blocks(tmp_path):
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(str(tmp_path / "n"))
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "n")})
    import threading

    results: list[bool] = []
    t = threading.Thread(target=lambda: results.extend(n.watchdog() for _ in range(2000)), daemon=True)
    t.start()  # far more datagrams than the queue holds: a blocking send would wait here for ever
    t.join(60)
    assert not t.is_alive(), "the notifier blocked on a full notify socket"
    assert results[0] and not all(results)
    rx.close()
