"""A live `cablebot serve --foxglove` on the embedded rig, watched by a Foxglove WebSocket client.

The client is written from the published protocol (github.com/foxglove/ws-protocol, docs/spec.md),
not from the gateway's code: subprotocol `foxglove.websocket.v1`; the server's first text messages
are `serverInfo` and `advertise` (channels with id, topic, encoding, schemaName, schema); the client
sends `{"op": "subscribe", "subscriptions": [{"id", "channelId"}]}`; each message arrives as a
binary frame: opcode 0x01 (Message Data), uint32 subscription id, uint64 receive time stamp in ns
(little endian), then the payload (here JSON). The job is a `goto` given over the control socket.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import struct
import time
from pathlib import Path

import pytest
from websockets.sync.client import connect

from service_harness import Serve, dist_mm, events

START = [-3.0, -4.0, 1.0]   # the description's start pose (the dock)

# paced at 100 Hz on the real clock: the slow tier, alone
pytestmark = [pytest.mark.slow, pytest.mark.paced]


def _gateway(srv: Serve, timeout: float = 120.0) -> tuple[int, int]:
    """(pid, port) of serve's gateway child, from serve's stderr (the child's lines go there too)."""
    t_end = time.monotonic() + timeout
    while True:
        err = srv.err()
        pid = re.search(r"Foxglove gateway started \(pid (\d+)", err)
        port = re.search(r"viewer gateway: listening on ws://127\.0\.0\.1:(\d+)", err)
        if pid and port:
            return int(pid.group(1)), int(port.group(1))
        assert srv.proc.poll() is None, f"serve exited {srv.proc.returncode}: {err}"
        assert time.monotonic() < t_end, f"no gateway on serve's stderr: {err}"
        time.sleep(0.2)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[1].split()[0] != "Z"
    except OSError:
        return False


class FoxgloveClient:
    """foxglove.websocket.v1, client side (the spec's serverInfo / advertise / subscribe / Message Data)."""

    def __init__(self, port: int) -> None:
        self._conn = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1"], open_timeout=20,
                             max_size=None)
        self.ws = self._conn.__enter__()
        assert self.ws.subprotocol == "foxglove.websocket.v1"
        self.info = self._text()
        assert self.info["op"] == "serverInfo"
        adv = self._text()
        assert adv["op"] == "advertise"
        self.channels = {c["topic"]: c for c in adv["channels"]}
        self.subs: dict[int, str] = {}

    def _text(self) -> dict:
        m = self.ws.recv(timeout=20)
        assert isinstance(m, str)
        return json.loads(m)

    def subscribe(self, *topics: str) -> None:
        subs = {200 + i: t for i, t in enumerate(topics)}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": self.channels[t]["id"]} for sid, t in subs.items()]}))
        self.subs.update(subs)

    def messages(self, seconds: float):
        """(topic, receive time s, payload) for ``seconds``; status messages skipped."""
        t_end = time.monotonic() + seconds
        while (left := t_end - time.monotonic()) > 0:
            try:
                m = self.ws.recv(timeout=left)
            except TimeoutError:
                return
            if isinstance(m, str):
                assert json.loads(m)["op"] in ("status", "advertise", "unadvertise")
                continue
            op, sid, t_ns = struct.unpack_from("<BIQ", m)
            assert op == 0x01 and sid in self.subs
            yield self.subs[sid], t_ns * 1e-9, json.loads(m[13:])

    def close(self) -> None:
        self._conn.__exit__(None, None, None)


def test_a_foxglove_client_sees_state_and_scene_of_a_goto_on_live_serve(tmp_path):
    srv = Serve(tmp_path, tmp_path / "state", "--foxglove", "127.0.0.1:0", "--start-pose-reference", "on", "--json")
    fx = None
    try:
        pid, port = _gateway(srv)
        c, s = srv.up()
        c.wait(lambda s: s["state"] == "idle", 60, what="idle (start-pose reference)")
        fx = FoxgloveClient(port)
        assert {"/state", "/scene", "/scene/truth"} <= set(fx.channels)
        assert fx.channels["/scene"]["schemaName"] == "foxglove.SceneUpdate"
        fx.subscribe("/state", "/scene")
        # the stream is live before the job: the platform at rest at the dock
        before = [m for m in fx.messages(2.0)]
        assert any(t == "/state" and m["state"] == "idle" for t, _, m in before)

        target = [-3.0, -3.6, 1.0]
        job = c.ok("goto", {"pose_m": target, "speed_m_s": 0.1})["job"]
        got: dict[str, list] = {"/state": [], "/scene": []}
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:
            for topic, _, msg in fx.messages(0.5):
                got[topic].append(msg)
            last = got["/state"][-1] if got["/state"] else None
            if last is not None and last["state"] == "idle" and any(m["state"] == "moving" for m in got["/state"]):
                break
        moving = [m for m in got["/state"] if m["state"] == "moving"]
        assert len(moving) >= 10, [m["state"] for m in got["/state"]][-20:]
        assert all(m["job"]["id"] == job and m["job"]["kind"] == "goto" for m in moving)
        # the states the client sees are the job's: progress and the platform on the way to the target
        progress = [m["job"]["progress"] for m in moving]
        assert progress == sorted(progress) and progress[-1] > progress[0]
        d = [dist_mm(m["pose_m"], target) for m in moving]
        assert d[-1] < d[0] - 100.0, (d[0], d[-1])
        assert dist_mm(got["/state"][-1]["pose_m"], target) < 10.0
        cycles = [m["cycle"] for m in got["/state"]]
        assert cycles == sorted(cycles)
        # the scene during the job: the platform entity moves, each of the four cables is drawn
        # from the platform to its tower top (the robot description's anchors)
        scenes = [m for m in got["/scene"]]
        plats = []
        for sc in scenes:
            ents = {e["id"]: e for e in sc["entities"]}
            p = ents["platform/estimate"]["cubes"][0]["pose"]["position"]
            plats.append([p["x"], p["y"], p["z"]])
            for i in range(1, 5):
                pts = ents[f"cable/estimate/{i}"]["lines"][0]["points"]
                assert len(pts) >= 2 and math.dist([pts[0]["x"], pts[0]["y"], pts[0]["z"]], plats[-1]) < 1e-3
        assert len(scenes) >= 5 and dist_mm(plats[0], plats[-1]) > 100.0
        assert c.status()["state"] == "idle"
        c.close()
        fx.close()
        fx = None
        code = srv.terminate()
        assert code == 0, srv.err()
        # serve's stop ended its gateway (SIGTERM: the gateway's controlled stop, exit 0)
        t_end = time.monotonic() + 10
        while _alive(pid):
            assert time.monotonic() < t_end, "the gateway outlived serve"
            time.sleep(0.1)
        summary = json.loads(Path(srv.stdout.name).read_text())
        assert summary["service"]["foxglove"] == {"listen": "127.0.0.1:0", "returncode": 0}
        run = next(p for p in srv.log_dir.iterdir() if p.is_dir())
        assert not [e for e in events(run) if e["kind"] == "viewer"]   # a stop asked for: no death
    finally:
        if fx is not None:
            fx.close()
        srv.kill()


def test_a_gateway_that_dies_is_an_event_and_the_service_goes_on(tmp_path):
    srv = Serve(tmp_path, tmp_path / "state", "--foxglove", "127.0.0.1:0", "--start-pose-reference", "on")
    try:
        pid, _ = _gateway(srv)
        c, _ = srv.up()
        c.wait(lambda s: s["state"] == "idle", 60, what="idle (start-pose reference)")
        os.kill(pid, signal.SIGKILL)
        t_end = time.monotonic() + 10
        while "the Foxglove gateway exited with -9" not in srv.err():
            assert time.monotonic() < t_end, srv.err()
            time.sleep(0.1)
        # the service is up and moves the robot without it
        c.ok("subscribe", {"rate_hz": 10})
        job = c.ok("goto", {"pose_m": [-3.0, -3.8, 1.0], "speed_m_s": 0.1})["job"]
        assert c.wait_job(job, 60)["outcome"] == "done"
        assert c.status()["state"] == "idle"
        c.close()
        assert srv.terminate() == 0, srv.err()
        run = next(p for p in srv.log_dir.iterdir() if p.is_dir())
        ev = [e for e in events(run) if e["kind"] == "viewer"]
        assert len(ev) == 1 and ev[0]["detail"]["returncode"] == -9 and ev[0]["detail"]["viewer"] == "exited"
    finally:
        srv.kill()
