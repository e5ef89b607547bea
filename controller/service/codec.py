"""The control socket's messages (../shared/spec/cli.md, "Added for the service"), without I/O.

One JSON object per line (UTF-8, ``\\n``-terminated, at most :data:`MAX_LINE` bytes) each way.
A request is ``{"id": ANY, "cmd": NAME, "args": {...}}``; every request gets exactly one reply,
``{"id", "ok": true, "result"}`` or ``{"id", "ok": false, "error": {"code", "message"}}``.

:class:`LineBuffer` cuts a byte stream into lines and says when a line is over the limit;
:func:`parse_request` turns one line into a :class:`Request` or an :class:`Error` (never raises);
:func:`encode` writes any reply or event as one line (non-finite floats as null).
This module imports nothing of the controller: a client (``cablebot ctl``, a viewer gateway)
needs only it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

#: The longest line either side may send, bytes, the ``\n`` included (cli.md: 64 KiB).
MAX_LINE = 64 * 1024

BAD_REQUEST, UNKNOWN_COMMAND, REFUSED, BUSY, INTERNAL = "bad-request", "unknown-command", "refused", "busy", "internal"
ERROR_CODES = (BAD_REQUEST, UNKNOWN_COMMAND, REFUSED, BUSY, INTERNAL)

#: The states of the service (cli.md).
STATES = ("starting", "needs-reference", "idle", "moving", "paused", "stopping", "faulted")

#: Job outcomes of the ``job`` event.
OUTCOMES = ("done", "stopped", "refused", "faulted")

#: The most waypoints a ``path`` may carry (a 64 KiB line holds fewer anyway).
MAX_WAYPOINTS = 4096

#: The most cables a ``jog``'s ``cable_m_s`` may name (the service checks it has one per cable).
MAX_CABLES = 64

#: The highest subscription rate, Hz, and the default.
MAX_RATE_HZ = 100.0
DEFAULT_RATE_HZ = 10.0

# ---- argument schemas: name -> (kind, required) ---------------------------------------------------------
_VEC3, _POS, _RATE, _NAME, _WAYPOINTS, _RATES = "vec3", "positive", "rate", "name", "waypoints", "rates"
COMMANDS: dict[str, dict[str, tuple[str, bool]]] = {
    "status": {},
    "goto": {"pose_m": (_VEC3, True), "speed_m_s": (_POS, False)},
    "path": {"name": (_NAME, False), "waypoints_m": (_WAYPOINTS, False)},
    # either a Cartesian velocity (frame {A}) or each cable's length rate (positive: paid out)
    "jog": {"velocity_m_s": (_VEC3, False), "cable_m_s": (_RATES, False)},
    "pause": {},
    "resume": {},
    "stop": {},
    "estop": {},
    "reset": {},
    "park": {},
    "reference": {"pose_m": (_VEC3, True)},
    "calibrate": {},
    "subscribe": {"rate_hz": (_RATE, False)},
}
PATH_NAMES = ("thesis", "sweep")
#: Commands that start a job (their result is ``{"job": ID}``).
JOB_COMMANDS = ("goto", "path", "jog", "park", "calibrate")


@dataclass
class Request:
    """A request that passed validation: ``args`` hold floats / lists of floats / strings."""

    id: Any
    cmd: str
    args: dict[str, Any] = field(default_factory=dict)


@dataclass
class Error:
    """A reply of failure; ``close``: the connection is closed after it (a line over the limit)."""

    id: Any
    code: str
    message: str
    close: bool = False

    def reply(self) -> dict[str, Any]:
        return error_reply(self.id, self.code, self.message)


def ok_reply(rid: Any, result: dict[str, Any] | None = None) -> dict[str, Any]:
    return {"id": rid, "ok": True, "result": {} if result is None else result}


def error_reply(rid: Any, code: str, message: str) -> dict[str, Any]:
    if code not in ERROR_CODES:
        code, message = INTERNAL, f"unknown error code {code!r}: {message}"
    # one line, bounded
    msg = " ".join(str(message).split())[:500]
    return {"id": rid, "ok": False, "error": {"code": code, "message": msg}}


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return _finite(obj.tolist())
    return obj


def encode(obj: dict[str, Any]) -> bytes:
    """One line of JSON (UTF-8, ``\\n``-terminated; NaN and inf as null)."""
    return (json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False, ensure_ascii=False) + "\n").encode()


def decode(line: bytes | str) -> Any:
    """A line sent by the service, parsed (for clients). Raises ValueError on anything but JSON."""
    if isinstance(line, bytes):
        line = line.decode("utf-8")
    return json.loads(line)


class LineBuffer:
    """Cuts a byte stream into ``\\n``-terminated lines of at most ``limit`` bytes.

    :meth:`feed` returns the complete lines (without ``\\n``); once a line grows past the limit
    ``overflow`` is set and nothing more is returned (the connection is to be answered and closed).
    A partial line held when the peer goes away is simply dropped with the buffer.
    """

    def __init__(self, limit: int = MAX_LINE) -> None:
        self.limit = int(limit)
        self._buf = bytearray()
        self.overflow = False

    def feed(self, data: bytes) -> list[bytes]:
        if self.overflow:
            return []
        self._buf += data
        lines: list[bytes] = []
        start = 0
        while True:
            nl = self._buf.find(b"\n", start)
            if nl < 0:
                break
            if nl + 1 - start > self.limit:
                self.overflow = True
                self._buf.clear()
                return lines
            lines.append(bytes(self._buf[start:nl]))
            start = nl + 1
        if start:
            del self._buf[:start]
        if len(self._buf) >= self.limit:  # no newline within the limit: it cannot end in time
            self.overflow = True
            self._buf.clear()
        return lines

    @property
    def pending(self) -> int:
        return len(self._buf)


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v))


def _check_arg(name: str, kind: str, v: Any) -> tuple[Any, str | None]:
    """(converted value, None) or (None, why it is wrong)."""
    if kind == _VEC3:
        if not (isinstance(v, list) and len(v) == 3 and all(_number(x) for x in v)):
            return None, f"{name} must be [x, y, z], 3 finite numbers"
        return [float(x) for x in v], None
    if kind == _POS:
        if not (_number(v) and float(v) > 0):
            return None, f"{name} must be a positive number"
        return float(v), None
    if kind == _RATE:
        if not (_number(v) and 0 < float(v) <= MAX_RATE_HZ):
            return None, f"{name} must be a number in (0, {MAX_RATE_HZ:g}] Hz"
        return float(v), None
    if kind == _NAME:
        if not isinstance(v, str) or v not in PATH_NAMES:
            return None, f"{name} must be one of {', '.join(PATH_NAMES)}"
        return v, None
    if kind == _RATES:
        if not (isinstance(v, list) and 1 <= len(v) <= MAX_CABLES and all(_number(x) for x in v)):
            return None, f"{name} must be a list of 1 to {MAX_CABLES} finite numbers (m/s, one per cable)"
        return [float(x) for x in v], None
    if kind == _WAYPOINTS:
        if not (isinstance(v, list) and 1 <= len(v) <= MAX_WAYPOINTS):
            return None, f"{name} must be a list of 1 to {MAX_WAYPOINTS} poses [x, y, z]"
        out = []
        for i, p in enumerate(v):
            if not (isinstance(p, list) and len(p) == 3 and all(_number(x) for x in p)):
                return None, f"{name}[{i}] must be [x, y, z], 3 finite numbers"
            out.append([float(x) for x in p])
        return out, None
    return None, f"{name}: no such kind {kind}"  # (not reachable from COMMANDS)


def parse_request(line: bytes | str) -> Request | Error:
    """One request line -> a validated :class:`Request`, or the :class:`Error` to answer. Never raises."""
    try:
        text = line.decode("utf-8") if isinstance(line, (bytes, bytearray)) else str(line)
    except UnicodeDecodeError as exc:
        return Error(None, BAD_REQUEST, f"not UTF-8 (byte {exc.start})")
    text = text.rstrip("\r")
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError) as exc:
        return Error(None, BAD_REQUEST, f"not JSON: {exc}")
    if not isinstance(obj, dict):
        return Error(None, BAD_REQUEST, f"a request is a JSON object, not {type(obj).__name__}")
    rid = obj.get("id")
    if not _plain(rid):
        return Error(None, BAD_REQUEST, "id must be plain JSON (not nested deeper than 8 levels, no non-finite number)")
    unknown = set(obj) - {"id", "cmd", "args"}
    if unknown:
        return Error(rid, BAD_REQUEST, f"unknown key {sorted(unknown)[0]!r} (a request has id, cmd, args)")
    cmd = obj.get("cmd")
    if not isinstance(cmd, str):
        return Error(rid, BAD_REQUEST, "cmd must be a string")
    schema = COMMANDS.get(cmd)
    if schema is None:
        return Error(rid, UNKNOWN_COMMAND, f"unknown command {cmd[:40]!r} (commands: {', '.join(COMMANDS)})")
    args = obj.get("args", {})
    if args is None:
        args = {}
    if not isinstance(args, dict):
        return Error(rid, BAD_REQUEST, "args must be an object")
    out: dict[str, Any] = {}
    for k, v in args.items():
        spec = schema.get(k)
        if spec is None:
            known = ", ".join(schema) or "none"
            return Error(rid, BAD_REQUEST, f"{cmd}: unknown argument {str(k)[:40]!r} (arguments: {known})")
        val, why = _check_arg(k, spec[0], v)
        if why:
            return Error(rid, BAD_REQUEST, f"{cmd}: {why}")
        out[k] = val
    for k, (_kind, required) in schema.items():
        if required and k not in out:
            return Error(rid, BAD_REQUEST, f"{cmd}: missing argument {k}")
    if cmd == "path" and ("name" in out) == ("waypoints_m" in out):
        return Error(rid, BAD_REQUEST, "path: give either name or waypoints_m")
    if cmd == "jog" and ("velocity_m_s" in out) == ("cable_m_s" in out):
        return Error(rid, BAD_REQUEST, "jog: give either velocity_m_s or cable_m_s")
    if cmd == "subscribe":
        out.setdefault("rate_hz", DEFAULT_RATE_HZ)
    return Request(rid, cmd, out)


def _plain(v: Any, depth: int = 0) -> bool:
    """JSON that encodes back: no non-finite float, bounded depth (an id is echoed as sent)."""
    if depth > 8:
        return False
    if isinstance(v, float):
        return math.isfinite(v)
    if isinstance(v, dict):
        return all(_plain(x, depth + 1) for x in v.values())
    if isinstance(v, list):
        return all(_plain(x, depth + 1) for x in v)
    return True


def request(cmd: str, args: dict[str, Any] | None = None, rid: Any = None) -> bytes:
    """A request line (for clients)."""
    obj: dict[str, Any] = {"id": rid, "cmd": cmd}
    if args:
        obj["args"] = args
    return encode(obj)


def state_event(state: dict[str, Any]) -> dict[str, Any]:
    return {"event": "state", "state": state}


def job_event(job: int, outcome: str, **extra: Any) -> dict[str, Any]:
    return {"event": "job", "job": job, "outcome": outcome, **extra}


def fault_event(fault: dict[str, Any]) -> dict[str, Any]:
    return {"event": "fault", "fault": fault}
