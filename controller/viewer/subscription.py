"""The control socket's subscription, as this process reads it (cli.md, "Added for the service").

One JSON object per line in each direction. The gateway sends ``subscribe`` and reads: first the
reply ``{"id", "ok", "result" | "error"}``, then ``{"event": "state", "state": {...}}``, ``{"event":
"job", ...}`` and ``{"event": "fault", ...}`` lines. The wire format is the service's codec's
(:mod:`controller.service.codec`, which imports nothing of the controller, as ``cablebot ctl`` uses
it): its request line, its decoder and its line limit; here only what a subscriber expects of a line.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from controller.service import codec

MAX_LINE = codec.MAX_LINE  # the contract's line limit, bytes (the newline included)


class ProtocolError(ValueError):
    """A line that is not the contract's (not JSON, not an object, too long)."""


@dataclass(frozen=True)
class Line:
    """One line from the control socket: a ``reply`` (to our request) or an ``event``.

    ``kind`` is ``"reply"`` or the event's name (``state``, ``job``, ``fault``, or another the
    service adds); ``body`` the whole object."""

    kind: str
    body: dict[str, Any]


def subscribe_request(request_id: int, rate_hz: float) -> bytes:
    """The ``subscribe`` request line."""
    return codec.request("subscribe", {"rate_hz": rate_hz}, request_id)


def parse_line(raw: bytes) -> Line:
    """Parse one line (without or with its ``\\n``); raises :class:`ProtocolError`."""
    if len(raw) > MAX_LINE:
        raise ProtocolError(f"line of {len(raw)} bytes over the {MAX_LINE}-byte limit")
    try:
        obj = codec.decode(raw)
    except ValueError as exc:   # (UnicodeDecodeError and JSONDecodeError are ValueErrors)
        raise ProtocolError(f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ProtocolError("not a JSON object")
    if "event" in obj:
        ev = obj["event"]
        if not isinstance(ev, str):
            raise ProtocolError("'event' is not a string")
        if ev == "state" and not isinstance(obj.get("state"), dict):
            raise ProtocolError("a state event without a state object")
        return Line(ev, obj)
    if "ok" in obj:
        if not isinstance(obj["ok"], bool):
            raise ProtocolError("'ok' is not a boolean")
        return Line("reply", obj)
    raise ProtocolError("neither an event nor a reply")
