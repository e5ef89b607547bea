"""The viewer gateway (`python -m controller.viewer`), against a fake control socket (issue 27).

The fake is a small UNIX socket server written from the contract (cli.md, "Added for the service"):
it answers `subscribe` with `{"id", "ok": true, "result"}` and then streams
`{"event": "state", "state": {...}}` lines (and one `fault` event). The client is written from the
published Foxglove WebSocket protocol, not from the gateway's code: subprotocol
`foxglove.websocket.v1`; the server's first text messages are `serverInfo` and `advertise`; the
client sends `subscribe` with its own subscription ids; Message Data arrives as binary frames:
opcode 0x01, uint32 subscription id, uint64 time stamp (little endian), then the payload.
"""

from __future__ import annotations

import json
import math
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from websockets.sync.client import connect

from protocol.robot import load_robot

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable

try:
    import jsonschema
except ImportError:  # pragma: no cover
    jsonschema = None


class FakeControlSocket:
    """Answers `subscribe` per the contract and streams state lines at ``rate`` Hz."""

    def __init__(self, path: Path, anchors, w: float, EA: float, rate: float = 50.0) -> None:
        self.path = str(path)
        self.anchors, self.w, self.EA = anchors, w, EA
        self.rate = rate
        self.requests: list[dict] = []
        self.sent: list[dict] = []
        self._stop = threading.Event()
        self.srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.srv.bind(self.path)
        self.srv.listen(4)
        self.srv.settimeout(0.2)
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def state(self, k: int) -> dict:
        t = k / self.rate
        pose = [-3.0 + 0.2 * t, -4.0 + 0.1 * t, 1.0]
        # tensions at the tower: the values a 250 kg platform near there has (the load cells)
        tensions = [12570.0 + 10 * math.sin(t), 10431.0, 10133.0, 11991.0]
        return {"state": "moving", "job": {"id": 1, "kind": "goto", "progress": min(t / 10, 1.0)}, "queue": 0,
                "pose_m": pose, "velocity_m_s": [0.2, 0.1, 0.0], "target_m": [pose[0] + 0.01, pose[1], 1.0],
                "tensions_N": tensions, "mass_kg": 258.6, "faults": [],
                "reference": {"source": "start-pose", "pose_m": [-3.0, -4.0, 1.0]}, "cycle": 25 * k,
                "cycle_time_us": {"p50": 800.0, "p99": 1500.0, "max": 2100.0}, "overruns": 0,
                "truth": {"pose_m": [pose[0] + 0.002, pose[1], pose[2]], "velocity_m_s": [0.2, 0.1, 0.0],
                          "mass_kg": 258.6}}

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.srv.accept()
            except socket.timeout:
                continue
            threading.Thread(target=self._conn, args=(conn,), daemon=True).start()

    def _conn(self, conn: socket.socket) -> None:
        f = conn.makefile("rwb")
        try:
            req = json.loads(f.readline())
            self.requests.append(req)
            if req.get("cmd") != "subscribe":
                f.write(json.dumps({"id": req.get("id"), "ok": False, "error": {
                    "code": "unknown-command", "message": "fake knows subscribe only"}}).encode() + b"\n")
                f.flush()
                return
            f.write(json.dumps({"id": req["id"], "ok": True, "result": {}}).encode() + b"\n")
            f.flush()
            k = 0
            while not self._stop.is_set():
                st = self.state(k)
                self.sent.append(st)
                f.write(json.dumps({"event": "state", "state": st}).encode() + b"\n")
                if k == 10:
                    f.write(json.dumps({"event": "fault", "fault": {"cycle": 250, "node": 2, "kind": "slack",
                                                                     "reason": "cable 2 slack"}}).encode() + b"\n")
                f.flush()
                k += 1
                time.sleep(1.0 / self.rate)
        except (OSError, ValueError):
            pass
        finally:
            conn.close()

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2)
        self.srv.close()


def start_gateway(sock: Path, tmp_path: Path, *extra: str) -> tuple[subprocess.Popen, int]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([PY, "-m", "controller.viewer", "--socket", str(sock), "--listen", "127.0.0.1:0", *extra],
                         cwd=tmp_path, env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = p.stderr.readline()
        if "listening on ws://" in line:
            port = int(line.split("ws://", 1)[1].split(" ", 1)[0].rsplit(":", 1)[1])
            threading.Thread(target=p.stderr.read, daemon=True).start()   # keep the pipe drained
            return p, port
        if not line and p.poll() is not None:
            break
    p.kill()
    raise AssertionError("the gateway did not start")


def recv_json(ws, timeout=10.0) -> dict:
    m = ws.recv(timeout=timeout)
    assert isinstance(m, str), "a text frame was expected"
    return json.loads(m)


def _xz(H, V, sig, w, EA):
    x = H * sig / EA + (H / w) * (math.asinh((V + w * sig) / H) - math.asinh(V / H))
    z = (V * sig + 0.5 * w * sig * sig) / EA + (math.hypot(H, V + w * sig) - math.hypot(H, V)) / w
    return x, z


@pytest.fixture
def robot():
    r = load_robot()
    return r.anchors, r.cable_weight, r.axial_stiffness


def test_gateway_serves_state_and_scene_over_foxglove_websocket(tmp_path, robot):
    from scipy.optimize import brentq, fsolve

    anchors, w, EA = robot
    sock = tmp_path / "control.sock"
    gw, port = start_gateway(sock, tmp_path, "--rate", "50")   # before the service: it must wait for it
    fake = None
    try:
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1"], open_timeout=10) as ws:
            assert ws.subprotocol == "foxglove.websocket.v1"
            info = recv_json(ws)
            assert info["op"] == "serverInfo" and isinstance(info["name"], str)
            adv = recv_json(ws)
            assert adv["op"] == "advertise"
            chans = {c["topic"]: c for c in adv["channels"]}
            assert {"/state", "/scene", "/scene/truth", "/timing", "/events"} <= set(chans)
            for c in chans.values():
                assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema"
                assert json.loads(c["schema"])["title"] == c["schemaName"]
            assert chans["/scene"]["schemaName"] == "foxglove.SceneUpdate"
            assert chans["/events"]["schemaName"] == "foxglove.Log"
            status = recv_json(ws)   # no controller yet
            assert status["op"] == "status" and status["level"] == 1
            subs = {101: "/state", 102: "/scene", 103: "/events", 104: "/scene/truth"}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": sid, "channelId": chans[t]["id"]} for sid, t in subs.items()]}))
            fake = FakeControlSocket(sock, anchors, w, EA)
            got: dict[str, list] = {t: [] for t in subs.values()}
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and (len(got["/state"]) < 20 or len(got["/scene"]) < 3
                                                   or not got["/events"] or not got["/scene/truth"]):
                m = ws.recv(timeout=10)
                if isinstance(m, str):
                    assert json.loads(m)["op"] == "status"
                    continue
                op, sid, t_ns = struct.unpack_from("<BIQ", m)
                assert op == 0x01 and sid in subs
                assert abs(t_ns * 1e-9 - time.time()) < 60
                got[subs[sid]].append(json.loads(m[13:]))
            assert len(got["/state"]) >= 20 and len(got["/scene"]) >= 3 and got["/events"] and got["/scene/truth"]
            assert fake.requests[0]["cmd"] == "subscribe" and fake.requests[0]["args"]["rate_hz"] == 50
            if jsonschema is not None:
                for topic, msgs in got.items():
                    v = jsonschema.Draft202012Validator(json.loads(chans[topic]["schema"]))
                    for body in msgs:
                        errs = list(v.iter_errors(body))
                        assert not errs, (topic, errs[0].message)
            sent = {s["cycle"]: s for s in fake.sent}
            for st in got["/state"]:
                assert st["pose_m"] == sent[st["cycle"]]["pose_m"]
                assert st["tensions_N"] == sent[st["cycle"]]["tensions_N"]
                assert st["state"] == "moving" and st["truth"]["pose_m"] == sent[st["cycle"]]["truth"]["pose_m"]
            cycles = [st["cycle"] for st in got["/state"]]
            assert cycles == sorted(cycles)
            ev = got["/events"][0]
            assert ev["level"] == 4 and "cable 2 slack" in ev["message"]
            # the scene: each cable the catenary from the platform to its tower top whose tension at
            # the tower is the load cell's, checked with equations written here (to 1 mm)
            sc = got["/scene"][-1]
            ents = {e["id"]: e for e in sc["entities"]}
            plat = ents["platform/estimate"]["cubes"][0]["pose"]["position"]
            pose = [plat["x"], plat["y"], plat["z"]]
            src = next(s for s in fake.sent if s["pose_m"] == pose)
            assert {f"tower/{i}" for i in range(1, 5)} <= set(ents) and "target" in ents
            for i in range(4):
                pts = [[p["x"], p["y"], p["z"]] for p in ents[f"cable/estimate/{i + 1}"]["lines"][0]["points"]]
                a = anchors[i]
                s = math.hypot(a[0] - pose[0], a[1] - pose[1])
                h = a[2] - pose[2]
                T = src["tensions_N"][i]

                def f(u):
                    H, V, L = u
                    x, z = _xz(H, V, L, w, EA)
                    return [x - s, z - h, (math.hypot(H, V + w * L) - T) / 1e3]

                H, V, L = fsolve(f, [T * s / math.hypot(s, h), 0.0, math.hypot(s, h)], xtol=1e-13)
                assert max(abs(r) for r in f((H, V, L))) < 1e-6
                assert math.dist(pts[0], pose) < 1e-3 and math.dist(pts[-1], a) < 1e-3
                ux, uy = (a[0] - pose[0]) / s, (a[1] - pose[1]) / s
                for p in pts[1:-1]:
                    r = (p[0] - pose[0]) * ux + (p[1] - pose[1]) * uy
                    sig = brentq(lambda q: _xz(H, V, q, w, EA)[0] - r, 0.0, L)
                    assert abs(pose[2] + _xz(H, V, sig, w, EA)[1] - p[2]) < 1e-3
            truth = got["/scene/truth"][-1]
            assert [e["id"] for e in truth["entities"]] == ["platform/truth"]   # no lengths: no truth cables
            # unsubscribe: the state stops, the scene goes on
            ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [101]}))
            end = time.monotonic() + 0.5
            while time.monotonic() < end:   # what was in flight
                try:
                    ws.recv(timeout=0.1)
                except TimeoutError:
                    pass
            after = {101: 0, 102: 0}
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                try:
                    m = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                if isinstance(m, bytes):
                    sid = struct.unpack_from("<BIQ", m)[1]
                    after[sid] = after.get(sid, 0) + 1
            assert after[101] == 0 and after[102] > 0
            # a client message the server does not take is answered with a status, not a closed socket
            ws.send(json.dumps({"op": "advertise", "channels": []}))
            deadline = time.monotonic() + 5
            while True:
                m = ws.recv(timeout=5)
                if isinstance(m, str):
                    assert json.loads(m)["op"] == "status"
                    break
                assert time.monotonic() < deadline
    finally:
        gw.terminate()
        assert gw.wait(10) == 0
        if fake is not None:
            fake.close()


def test_gateway_refuses_a_client_without_the_subprotocol(tmp_path, robot):
    from websockets.exceptions import InvalidStatus

    gw, port = start_gateway(tmp_path / "none.sock", tmp_path)
    try:
        with pytest.raises(InvalidStatus) as exc:
            connect(f"ws://127.0.0.1:{port}", open_timeout=10)
        assert exc.value.response.status_code == 400
    finally:
        gw.terminate()
        gw.wait(10)


@pytest.mark.parametrize("listen", ["nohost:", "1.2.3.4:99999", ":8765", "abc"])
def test_bad_listen_address_is_bad_input(tmp_path, listen):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([PY, "-m", "controller.viewer", "--listen", listen], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--listen" in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_listen_defaults_to_loopback():
    from controller.viewer.__main__ import parse_listen

    assert parse_listen("8765") == ("127.0.0.1", 8765)
    assert parse_listen("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_listen("[::1]:9000") == ("::1", 9000)


def test_subscription_lines_are_parsed_per_the_contract():
    from controller.viewer.subscription import MAX_LINE, ProtocolError, parse_line

    assert parse_line(b'{"id": 1, "ok": true, "result": {}}\n').kind == "reply"
    assert parse_line(b'{"event": "state", "state": {"cycle": 1}}').kind == "state"
    assert parse_line(b'{"event": "job", "job": 3, "outcome": "done"}').kind == "job"
    for bad in (b"[1]", b"not json", b'{"event": "state"}', b'{"event": 3}', b'{"x": 1}', b'{"ok": "yes"}',
                b"\xff\xfe", b"{" + b" " * MAX_LINE + b"}"):
        with pytest.raises(ProtocolError):
            parse_line(bad)


def test_the_gateway_s_lines_are_the_service_codec_s():
    """The subscribe line is a request the service accepts; what the service encodes, the gateway reads."""
    from controller.service import codec
    from controller.viewer.subscription import parse_line, subscribe_request

    req = codec.parse_request(subscribe_request(7, 50.0))
    assert isinstance(req, codec.Request) and (req.id, req.cmd, req.args) == (7, "subscribe", {"rate_hz": 50.0})
    assert parse_line(codec.encode(codec.ok_reply(7))).kind == "reply"
    assert parse_line(codec.encode(codec.error_reply(7, codec.BUSY, "full"))).body["ok"] is False
    st = parse_line(codec.encode(codec.state_event({"cycle": 3, "pose_m": [1.0, float("nan"), 2.0]})))
    assert st.kind == "state" and st.body["state"]["pose_m"] == [1.0, None, 2.0]   # the codec's null for NaN
    assert parse_line(codec.encode(codec.job_event(3, "done"))).kind == "job"
    assert parse_line(codec.encode(codec.fault_event({"kind": "slack"}))).kind == "fault"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=512) | st.builds(lambda o: __import__("json").dumps(o).encode(),
                                           st.recursive(st.none() | st.booleans() | st.integers() | st.text(max_size=8),
                                                        lambda c: st.lists(c, max_size=3)
                                                        | st.dictionaries(st.sampled_from(["event", "ok", "state", "id"]),
                                                                          c, max_size=4), max_leaves=10)))
def test_parse_line_takes_any_bytes(raw):
    """Fuzz: any line is a Line or a ProtocolError, never another exception."""
    from controller.viewer.subscription import Line, ProtocolError, parse_line

    try:
        assert isinstance(parse_line(raw), Line)
    except ProtocolError:
        pass


def test_the_viewer_imports_only_the_loop_s_foxglove_module():
    """The gateway's room takes the channels and builders from the loop, nothing else of it."""
    import ast

    for f in (ROOT / "controller" / "viewer").glob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("controller.loop"):
                assert node.module == "controller.loop" and [a.name for a in node.names] == ["foxglove"] \
                    or node.module == "controller.loop.foxglove", (f.name, node.module)
            # of the service, the codec only (the wire format; it imports nothing of the controller)
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("controller.service"):
                assert node.module == "controller.service" and [a.name for a in node.names] == ["codec"] \
                    or node.module == "controller.service.codec", (f.name, node.module)
