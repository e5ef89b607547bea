"""The Foxglove WebSocket protocol (``foxglove.websocket.v1``), the part a data source serves.

Server to client, text (JSON): ``serverInfo`` first, then ``advertise`` (the channels), ``status``
messages; binary: Message Data frames, opcode 0x01, then the subscription id (uint32, little
endian), the receive time stamp (uint64 ns, little endian) and the message payload (here JSON).
Client to server, text: ``subscribe`` (``subscriptions``: [{``id``, ``channelId``}]) and
``unsubscribe`` (``subscriptionIds``). Everything else a client may send (client publish, services,
parameters) needs a capability this server does not advertise and is answered with a status warning.
"""

from __future__ import annotations

import json
import struct
from typing import Any

SUBPROTOCOL = "foxglove.websocket.v1"
OP_MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")
STATUS_INFO, STATUS_WARNING, STATUS_ERROR = 0, 1, 2


def server_info(name: str, session_id: str) -> str:
    return json.dumps({"op": "serverInfo", "name": name, "capabilities": [], "supportedEncodings": [],
                       "metadata": {}, "sessionId": session_id})


def advertise(channels: list[dict[str, Any]]) -> str:
    """``channels``: [{id, topic, encoding, schemaName, schema, schemaEncoding}]."""
    return json.dumps({"op": "advertise", "channels": channels})


def status(level: int, message: str) -> str:
    return json.dumps({"op": "status", "level": level, "message": message})


def message_data(subscription_id: int, t_ns: int, payload: bytes) -> bytes:
    return _HEADER.pack(OP_MESSAGE_DATA, subscription_id & 0xFFFFFFFF, max(int(t_ns), 0)) + payload


class ClientError(ValueError):
    """A client message this server does not take (its text is the status message sent back)."""


def parse_client(text: str | bytes) -> tuple[str, Any]:
    """(op, content) of a client message: ("subscribe", [(sub_id, channel_id), ...]) or
    ("unsubscribe", [sub_id, ...]); raises :class:`ClientError`."""
    if isinstance(text, bytes):
        raise ClientError("binary client messages need a capability this server does not advertise")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ClientError(f"not JSON: {exc}") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("op"), str):
        raise ClientError("not an object with an 'op'")
    op = obj["op"]

    def uint(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 0xFFFFFFFF

    if op == "subscribe":
        subs = obj.get("subscriptions")
        if not isinstance(subs, list) or not all(isinstance(s, dict) and uint(s.get("id")) and uint(s.get("channelId"))
                                                 for s in subs):
            raise ClientError("subscribe: 'subscriptions' must be a list of {id, channelId}")
        return op, [(s["id"], s["channelId"]) for s in subs]
    if op == "unsubscribe":
        ids = obj.get("subscriptionIds")
        if not isinstance(ids, list) or not all(uint(i) for i in ids):
            raise ClientError("unsubscribe: 'subscriptionIds' must be a list of ids")
        return op, list(ids)
    raise ClientError(f"op {op!r} is not supported by this server (capabilities: none)")
