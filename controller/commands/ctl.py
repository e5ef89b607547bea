"""`cablebot ctl`: the client of `cablebot serve`'s control socket (cli.md), on the codec alone.

Human output by default (rounded, one line per fact), ``--json`` for scripts (the reply's
``result``, or with ``--wait`` the job event, as one JSON object; ``watch``: one state object per
line). Exit codes: 0 accepted (``--wait``: done); 3 refused or faulted; 2 bad input; 1 no
controller at the socket, or an internal error.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

from protocol.errors import InputError

from controller.service import codec

VERBS = ("status", "goto", "path", "jog", "pause", "resume", "stop", "estop", "reset", "park", "reference",
         "calibrate", "watch")
JOB_VERBS = ("goto", "path", "jog", "park", "calibrate")


def register(subparsers: Any, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("ctl", parents=[common], help="drive a running `cablebot serve` over its socket",
                              description="The client of cablebot serve's control socket.")
    p.add_argument("--socket", default=None, metavar="PATH",
                   help="the control socket (default $CABLEBOT_SOCKET, else /run/cablebot/control.sock when it "
                        "exists, else .cablebot/control.sock)")
    p.add_argument("--wait", action="store_true", help="on a job verb: wait for its outcome")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="reply time-out, s (default 5)")
    p.add_argument("verb", choices=VERBS)
    p.add_argument("rest", nargs=argparse.REMAINDER, help="the verb's arguments")
    p.set_defaults(func=main)


def default_socket() -> str:
    env = os.environ.get("CABLEBOT_SOCKET")
    if env:
        return env
    if Path("/run/cablebot/control.sock").exists():
        return "/run/cablebot/control.sock"
    return str(Path(".cablebot") / "control.sock")


def _floats(words: list[str], n: int, what: str) -> list[float]:
    if len(words) < n:
        raise InputError(f"{what}: needs {n} numbers")
    try:
        vals = [float(w) for w in words[:n]]
    except ValueError:
        raise InputError(f"{what}: not a number in {' '.join(words[:n])!r}") from None
    if not all(v == v and abs(v) != float("inf") for v in vals):
        raise InputError(f"{what}: numbers must be finite")
    return vals


def _option(words: list[str], name: str) -> tuple[list[str], float | None]:
    if name not in words:
        return words, None
    i = words.index(name)
    if i + 1 >= len(words):
        raise InputError(f"{name} needs a value")
    try:
        v = float(words[i + 1])
    except ValueError:
        raise InputError(f"{name} {words[i + 1]!r}: not a number") from None
    if not v > 0:
        raise InputError(f"{name} must be positive")
    return words[:i] + words[i + 2:], v


def _cable_pairs(words: list[str]) -> list[tuple[int, float]]:
    """``--cable N RATE`` (repeatable) -> [(N, RATE m/s)]; N counts from 1 in the description's cable order."""
    pairs: list[tuple[int, float]] = []
    i = 0
    while i < len(words):
        if words[i] != "--cable" or len(words) - i < 3:
            raise InputError(f"jog: expected --cable N RATE, got {' '.join(words[i:])!r}")
        n_word, rate = words[i + 1], _floats(words[i + 2:i + 3], 1, "jog --cable N RATE")[0]
        if not n_word.isdigit() or int(n_word) < 1:
            raise InputError(f"jog --cable {n_word!r}: the cable's number, 1, 2, ...")
        if any(n == int(n_word) for n, _r in pairs):
            raise InputError(f"jog: cable {n_word} given twice")
        pairs.append((int(n_word), rate))
        i += 3
    return pairs


def cable_rates(pairs: list[tuple[int, float]], n: int) -> list[float]:
    """The ``cable_m_s`` of a ``jog`` (one rate per cable, m/s) for a robot of ``n`` cables."""
    rates = [0.0] * n
    for k, r in pairs:
        if k > n:
            raise InputError(f"jog --cable {k}: the robot has {n} cables")
        rates[k - 1] = r
    return rates


def request_of(verb: str, words: list[str]) -> tuple[str, dict[str, Any], float | None]:
    """(cmd, args, jog duration) of a verb and its words; InputError for bad ones."""
    if verb == "goto":
        words, speed = _option(words, "--speed")
        args: dict[str, Any] = {"pose_m": _floats(words, 3, "goto X Y Z")}
        if speed is not None:
            args["speed_m_s"] = speed
        extra = words[3:]
    elif verb == "reference":
        args, extra = {"pose_m": _floats(words, 3, "reference X Y Z")}, words[3:]
    elif verb == "jog":
        words, dur = _option(words, "--for")
        if "--cable" in words:
            return "jog", {"cables": _cable_pairs(words)}, dur
        args, extra = {"velocity_m_s": _floats(words, 3, "jog VX VY VZ")}, words[3:]
        if extra:
            raise InputError(f"jog: unexpected {' '.join(extra)!r}")
        return "jog", args, dur
    elif verb == "path":
        if len(words) != 1:
            raise InputError("path NAME|FILE")
        if words[0] in codec.PATH_NAMES:
            args = {"name": words[0]}
        else:
            from controller.loop.trajectory import load_trajectory  # (a waypoint file: the loop's own parser)

            traj = load_trajectory(words[0])
            args = {"waypoints_m": [[float(v) for v in p] for p in traj.waypoints]}
        extra = []
    else:
        args, extra = {}, words
    if extra:
        raise InputError(f"{verb}: unexpected {' '.join(extra)!r}")
    return verb, args, None


class Client:
    """A line-oriented connection to the socket (blocking, with a time-out)."""

    def __init__(self, path: str, timeout: float) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        try:
            self.sock.connect(path)
        except OSError as exc:
            self.sock.close()
            raise ConnectionError(f"no controller at {path}: {exc.strerror or exc}") from None
        self.buf = codec.LineBuffer(limit=16 * codec.MAX_LINE)
        self.lines: list[bytes] = []
        self._n = 0

    def send(self, cmd: str, args: dict[str, Any] | None = None) -> int:
        self._n += 1
        self.sock.sendall(codec.request(cmd, args, self._n))
        return self._n

    def line(self) -> dict[str, Any]:
        while not self.lines:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("the controller closed the connection")
            self.lines += self.buf.feed(data)
        return codec.decode(self.lines.pop(0))

    def reply(self, rid: int, events: list | None = None) -> dict[str, Any]:
        while True:
            msg = self.line()
            if msg.get("id") == rid and "ok" in msg:
                return msg
            if events is not None and "event" in msg:
                events.append(msg)

    def close(self) -> None:
        self.sock.close()


def _r(v: Any, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, (list, tuple)):
        return " ".join(_r(x, nd) for x in v)
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def human_state(s: dict[str, Any]) -> str:
    """The state object as lines for people (rounded)."""
    lines = [f"state {s['state']}"]
    job = s.get("job")
    if job:
        lines.append(f"job {job['id']} {job['kind']} {100 * (job.get('progress') or 0):.0f} %")
    if s.get("queue"):
        lines.append(f"queue {s['queue']}")
    lines.append(f"pose {_r(s.get('pose_m'))} m")
    lines.append(f"velocity {_r(s.get('velocity_m_s'))} m/s")
    if s.get("target_m") is not None:
        lines.append(f"target {_r(s['target_m'])} m")
    lines.append(f"tensions {_r(s.get('tensions_N'), 0)} N")
    lines.append(f"mass {_r(s.get('mass_kg'), 1)} kg")
    ref = s.get("reference")
    lines.append("reference none: set it with `cablebot ctl reference X Y Z`" if ref is None
                 else f"reference {ref['source']} at {_r(ref.get('pose_m'))} m")
    for f in s.get("faults") or []:
        lines.append(f"fault {f.get('kind')}: {f.get('reason')}")
    for c in s.get("causes") or []:
        lines.append(f"cause {c}")
    ct = s.get("cycle_time_us") or {}
    lines.append(f"cycle {s.get('cycle')}, compute p50 {_r(ct.get('p50'), 0)} us p99 {_r(ct.get('p99'), 0)} us, "
                 f"overruns {s.get('overruns')}")
    tr = s.get("truth")
    if tr:
        lines.append(f"truth {_r(tr.get('pose_m'))} m")
    return "\n".join(lines) + "\n"


def main(args: argparse.Namespace) -> int:
    path = args.socket or default_socket()
    cmd, cargs, jog_for = request_of(args.verb, list(args.rest))
    try:
        cl = Client(path, args.timeout)
    except ConnectionError as exc:
        sys.stderr.write(f"cablebot ctl: {exc}\n")
        return 1
    try:
        return _run(cl, args, cmd, cargs, jog_for)
    except (ConnectionError, OSError, ValueError) as exc:
        sys.stderr.write(f"cablebot ctl: {exc}\n")
        return 1
    except KeyboardInterrupt:
        return 0
    finally:
        cl.close()


def _fail(msg: dict[str, Any], as_json: bool) -> int:
    err = msg.get("error") or {}
    if as_json:
        print(json.dumps(msg))
    else:
        sys.stderr.write(f"cablebot ctl: {err.get('code')}: {err.get('message')}\n")
    return 3 if err.get("code") in (codec.REFUSED, codec.BUSY) else (2 if err.get("code") in (
        codec.BAD_REQUEST, codec.UNKNOWN_COMMAND) else 1)


def _run(cl: Client, args: argparse.Namespace, cmd: str, cargs: dict[str, Any], jog_for: float | None) -> int:
    if cmd == "watch":
        cl.sock.settimeout(None)
        rid = cl.send("subscribe", {"rate_hz": 10})
        rep = cl.reply(rid)
        if not rep["ok"]:
            return _fail(rep, args.json)
        while True:
            msg = cl.line()
            if msg.get("event") == "state":
                s = msg["state"]
                if args.json:
                    print(json.dumps(s), flush=True)
                else:
                    tr = ""
                    if s.get("truth"):
                        tr = f"  truth {_r(s['truth']['pose_m'])}"
                    job = s.get("job")
                    sys.stdout.write(f"{s['state']:<16} pose {_r(s['pose_m'])} m  v {_r(s['velocity_m_s'])} m/s  "
                                     f"mass {_r(s['mass_kg'], 1)} kg"
                                     + (f"  job {job['id']} {job['kind']} {100 * job['progress']:.0f}%" if job else "")
                                     + tr + "\n")
                    sys.stdout.flush()
            elif "event" in msg:
                print(json.dumps(msg) if args.json else f"{msg['event']}: {json.dumps({k: v for k, v in msg.items() if k != 'event'})}",
                      flush=True)
    events: list[dict[str, Any]] = []
    if cmd == "jog" and "cables" in cargs:
        # one rate per cable: the service's cable count from its state
        st = cl.reply(cl.send("status"), events)
        if not st["ok"]:
            return _fail(st, args.json)
        try:
            # (no load cell read yet, while starting: as many rates as named; the service refuses it anyway)
            n = len(st["result"].get("tensions_N") or ()) or max(k for k, _r in cargs["cables"])
            cargs = {"cable_m_s": cable_rates(cargs["cables"], n)}
        except InputError as exc:
            sys.stderr.write(f"cablebot ctl: {exc}\n")
            return 2
    if args.wait and cmd in JOB_VERBS:
        rid = cl.send("subscribe", {"rate_hz": 1})
        rep = cl.reply(rid, events)
        if not rep["ok"]:
            return _fail(rep, args.json)
    rid = cl.send(cmd, cargs)
    rep = cl.reply(rid, events)
    if not rep["ok"]:
        return _fail(rep, args.json)
    result = rep["result"]
    if cmd == "jog" and jog_for:
        t_end = time.monotonic() + jog_for
        while time.monotonic() < t_end - 0.1:
            time.sleep(0.1)
            r = cl.reply(cl.send("jog", cargs), events)
            if not r["ok"]:
                return _fail(r, args.json)
    if args.wait and cmd in JOB_VERBS:
        cl.sock.settimeout(None)
        job = result.get("job")
        while True:
            for ev in events:
                if ev.get("event") == "job" and ev.get("job") == job:
                    if args.json:
                        print(json.dumps(ev))
                    else:
                        sys.stdout.write(f"job {job} {ev['outcome']}" + (f": {ev['reason']}" if ev.get("reason") else "") + "\n")
                    return 0 if ev["outcome"] == "done" else 3
                if ev.get("event") == "fault" and not args.json:
                    sys.stderr.write(f"fault {ev['fault'].get('kind')}: {ev['fault'].get('reason')}\n")
            events.clear()
            events.append(cl.line())
    if args.json:
        print(json.dumps(result))
    elif cmd == "status":
        sys.stdout.write(human_state(result))
    elif "job" in result:
        sys.stdout.write(f"job {result['job']} accepted" + (f", {result['queue']} queued before it" if result.get('queue') else "") + "\n")
    else:
        sys.stdout.write(f"{cmd}: ok\n")
    return 0
