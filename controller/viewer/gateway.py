"""The gateway: the control socket's subscription in, Foxglove WebSocket out (asyncio, one thread).

:class:`Gateway` keeps one subscription to the control socket (reconnecting every
``retry_s`` while the service is away: a viewer may be started before ``cablebot serve``) and a
WebSocket server. Each state line is turned into the channels' messages once
(:class:`controller.viewer.messages.StateMessages`), encoded once, and queued to every client
subscribed to the channel. A client's queue is bounded (``client_queue``): a viewer that does not
read loses the oldest frames it has not taken (counted), and neither the subscription nor the other
viewers wait for it, so the gateway always reads the control socket as fast as it writes.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import sys
import time
import uuid
from typing import Any

from controller.loop import foxglove as fx

from . import subscription, wsproto
from .messages import LIVE_CHANNELS, StateMessages


class _Client:
    def __init__(self, ws: Any, size: int) -> None:
        self.ws = ws
        self.subs: dict[int, int] = {}      # subscription id -> channel id
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=size)
        self.dropped = 0

    def offer(self, item: Any) -> None:
        while True:
            try:
                self.queue.put_nowait(item)
                return
            except asyncio.QueueFull:
                try:
                    self.queue.get_nowait()    # the oldest goes: a viewer wants what is now
                    self.dropped += 1
                except asyncio.QueueEmpty:
                    pass


class Gateway:
    """Serve the control socket ``socket_path``'s state stream on ``ws://host:port``."""

    def __init__(self, socket_path: str, host: str, port: int, geometry: fx.SceneGeometry, rate_hz: float = 20.0,
                 retry_s: float = 1.0, client_queue: int = 256, log=None) -> None:
        self.socket_path = socket_path
        self.host, self.port = host, port
        self.rate_hz = rate_hz
        self.retry_s = retry_s
        self.client_queue = client_queue
        self.messages = StateMessages(geometry)
        self.channels = []
        self.topic_id: dict[str, int] = {}
        for cid, topic in enumerate(LIVE_CHANNELS, start=1):
            name = fx.CHANNELS[topic]
            self.channels.append({"id": cid, "topic": topic, "encoding": "json", "schemaName": name,
                                  "schema": fx.schema_bytes(name).decode(), "schemaEncoding": "jsonschema"})
            self.topic_id[topic] = cid
        self.clients: set[_Client] = set()
        self.session = uuid.uuid4().hex
        self.connected = False
        self.states = 0
        self._log = log or (lambda text: print(f"viewer gateway: {text}", file=sys.stderr, flush=True))
        self._stop = asyncio.Event()
        self.bound: tuple[str, int] | None = None

    # ---- out ----------------------------------------------------------------------------------
    def publish(self, topic: str, msg: dict[str, Any], t_ns: int) -> None:
        cid = self.topic_id[topic]
        payload = None
        for c in self.clients:
            for sub_id, ch in c.subs.items():
                if ch == cid:
                    if payload is None:
                        payload = fx.encode(msg, free_text=topic == "/events")
                    c.offer(wsproto.message_data(sub_id, t_ns, payload))

    def broadcast_status(self, level: int, text: str) -> None:
        for c in self.clients:
            c.offer(wsproto.status(level, text))

    async def _writer(self, c: _Client) -> None:
        while True:
            item = await c.queue.get()
            await c.ws.send(item)

    async def _client(self, ws: Any) -> None:
        if ws.subprotocol != wsproto.SUBPROTOCOL:
            await ws.close(1002, f"subprotocol {wsproto.SUBPROTOCOL} required")
            return
        c = _Client(ws, self.client_queue)
        await ws.send(wsproto.server_info("cablebot", self.session))
        await ws.send(wsproto.advertise(self.channels))
        if not self.connected:
            await ws.send(wsproto.status(wsproto.STATUS_WARNING,
                                         f"no controller at {self.socket_path} yet: retrying every {self.retry_s:g} s"))
        self.clients.add(c)
        writer = asyncio.create_task(self._writer(c))
        try:
            async for text in ws:
                try:
                    op, content = wsproto.parse_client(text)
                except wsproto.ClientError as exc:
                    c.offer(wsproto.status(wsproto.STATUS_WARNING, str(exc)))
                    continue
                if op == "subscribe":
                    known = set(self.topic_id.values())
                    for sub_id, ch in content:
                        if ch in known:
                            c.subs[sub_id] = ch
                        else:
                            c.offer(wsproto.status(wsproto.STATUS_WARNING, f"no channel {ch}"))
                else:
                    for sub_id in content:
                        c.subs.pop(sub_id, None)
        except Exception:  # noqa: BLE001 - a client's connection error ends that client only
            pass
        finally:
            self.clients.discard(c)
            writer.cancel()

    # ---- in -----------------------------------------------------------------------------------
    def handle_line(self, raw: bytes) -> None:
        line = subscription.parse_line(raw)
        t_ns = time.time_ns()
        if line.kind == "state":
            self.states += 1
            out = self.messages.state(line.body["state"], t_ns)
        elif line.kind == "reply":
            return
        else:
            out = self.messages.event(line.body, t_ns)
        for topic, msg in out:
            self.publish(topic, msg, t_ns)

    async def _subscribe_once(self) -> None:
        reader, writer = await asyncio.open_unix_connection(self.socket_path, limit=subscription.MAX_LINE + 2)
        try:
            ids = itertools.count(1)
            writer.write(subscription.subscribe_request(next(ids), self.rate_hz))
            await writer.drain()
            reply = subscription.parse_line(await reader.readline())
            if reply.kind != "reply" or not reply.body.get("ok"):
                err = reply.body.get("error", {})
                raise ConnectionError(f"subscribe refused: {err.get('message', reply.body)}")
            self.connected = True
            self._log(f"subscribed to {self.socket_path} at {self.rate_hz:g} Hz")
            self.broadcast_status(wsproto.STATUS_INFO, f"subscribed to {self.socket_path}")
            while True:
                raw = await reader.readline()
                if not raw:
                    raise ConnectionError("the control socket closed the subscription")
                try:
                    self.handle_line(raw)
                except subscription.ProtocolError as exc:
                    self._log(f"line skipped: {exc}")
        finally:
            self.connected = False
            writer.close()

    async def _subscription_loop(self) -> None:
        said = None
        while not self._stop.is_set():
            try:
                await self._subscribe_once()
            except (OSError, ConnectionError, ValueError, subscription.ProtocolError) as exc:
                text = f"control socket {self.socket_path}: {exc}"
                if text != said:
                    self._log(text + f" (retrying every {self.retry_s:g} s)")
                    self.broadcast_status(wsproto.STATUS_WARNING, text)
                    said = text
            try:
                await asyncio.wait_for(self._stop.wait(), self.retry_s)
            except asyncio.TimeoutError:
                pass

    async def run(self) -> None:
        from websockets.asyncio.server import serve

        async with serve(self._client, self.host, self.port, subprotocols=[wsproto.SUBPROTOCOL],
                         max_size=1 << 16, compression=None) as server:
            sock = next(iter(server.sockets))
            self.bound = sock.getsockname()[:2]
            self._log(f"listening on ws://{self.bound[0]}:{self.bound[1]} ({wsproto.SUBPROTOCOL}), "
                      f"control socket {self.socket_path}")
            sub = asyncio.create_task(self._subscription_loop())
            await self._stop.wait()
            sub.cancel()

    def stop(self) -> None:
        self._stop.set()


def default_socket() -> str:
    """cablebot serve's default: $RUNTIME_DIRECTORY/control.sock, else .cablebot/control.sock."""
    run = os.environ.get("RUNTIME_DIRECTORY")
    return os.path.join(run.split(":")[0], "control.sock") if run else os.path.join(".cablebot", "control.sock")
