"""Helpers of the service tests: `cablebot serve` in a subprocess on the embedded rig, a socket client."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


class Client:
    """A blocking line client of the control socket (the tests' own, on raw JSON lines)."""

    def __init__(self, path: str | os.PathLike, timeout: float = 10.0) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        self.sock.connect(str(path))
        self.buf = b""
        self.events: list[dict[str, Any]] = []
        self.n = 0

    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def line(self) -> dict[str, Any]:
        while b"\n" not in self.buf:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("closed")
            self.buf += data
        line, self.buf = self.buf.split(b"\n", 1)
        return json.loads(line)

    def call(self, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        self.n += 1
        rid = self.n
        req: dict[str, Any] = {"id": rid, "cmd": cmd}
        if args is not None:
            req["args"] = args
        self.sock.sendall((json.dumps(req) + "\n").encode())
        while True:
            msg = self.line()
            if "event" in msg:
                self.events.append(msg)
                continue
            if msg.get("id") == rid:
                return msg

    def ok(self, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        r = self.call(cmd, args)
        assert r["ok"], (cmd, args, r)
        return r["result"]

    def status(self) -> dict[str, Any]:
        return self.ok("status")

    def wait(self, pred, timeout: float, poll: float = 0.05, what: str = "") -> dict[str, Any]:
        t_end = time.monotonic() + timeout
        while True:
            s = self.status()
            if pred(s):
                return s
            if time.monotonic() > t_end:
                raise AssertionError(f"timed out waiting for {what}: last state {json.dumps(s)[:800]}")
            time.sleep(poll)

    def wait_job(self, job: int, timeout: float) -> dict[str, Any]:
        """The job's event (needs a subscription on this connection)."""
        t_end = time.monotonic() + timeout
        while True:
            for ev in self.events:
                if ev.get("event") == "job" and ev.get("job") == job:
                    return ev
            if time.monotonic() > t_end:
                raise AssertionError(f"job {job}: no outcome within {timeout} s; events {self.events[-5:]}")
            self.sock.settimeout(max(0.05, t_end - time.monotonic()))
            try:
                msg = self.line()
            except socket.timeout:
                continue
            if "event" in msg:
                self.events.append(msg)

    def close(self) -> None:
        self.sock.close()


class Serve:
    """`python -m controller serve` on the embedded rig (static plant, paced) in a subprocess."""

    def __init__(self, tmp: Path, state_dir: Path, *extra: str, rate: float = 100.0, name: str = "serve",
                 env: dict[str, str] | None = None) -> None:
        self.tmp = Path(tmp)
        self.sock = self.tmp / f"{name}.sock"
        self.log_dir = self.tmp / f"{name}-logs"
        env_extra_in = env
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
            env.pop(k, None)
        env.update(env_extra := (env_extra_in or {}))
        self.args = [sys.executable, "-m", "controller", "serve", "--plant", "static", "--no-realtime",
                     "--rate", f"{rate:g}", "--state-dir", str(state_dir), "--socket", str(self.sock),
                     "--log-dir", str(self.log_dir), *extra]
        self.stderr = open(self.tmp / f"{name}.stderr", "w+")
        self.stdout = open(self.tmp / f"{name}.stdout", "w+")
        self.proc = subprocess.Popen(self.args, cwd=str(self.tmp), env=env, stdout=self.stdout, stderr=self.stderr)

    def client(self, timeout: float = 180.0) -> Client:
        t_end = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise AssertionError(f"serve exited {self.proc.returncode}: {self.err()}")
            try:
                return Client(self.sock)
            except OSError:
                if time.monotonic() > t_end:
                    raise
                time.sleep(0.2)

    def up(self, timeout: float = 240.0) -> tuple[Client, dict[str, Any]]:
        """A client once the service left `starting` (and its state)."""
        c = self.client()
        s = c.wait(lambda s: s["state"] != "starting", timeout, poll=0.25, what="the end of starting")
        return c, s

    def err(self) -> str:
        self.stderr.flush()
        return Path(self.stderr.name).read_text()[-3000:]

    def terminate(self, timeout: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        finally:
            self.stdout.close()
            self.stderr.close()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def run_dir(self) -> Path:
        dirs = sorted(p for p in self.log_dir.iterdir() if p.is_dir())
        return dirs[-1]


def rpdo_targets(run_dir: Path) -> dict[int, list[int]]:
    """Every RPDO1 target position sent, per node, in the order sent (from can.log)."""
    import struct

    out: dict[int, list[int]] = {}
    for line in (run_dir / "can.log").read_text().splitlines():
        parts = line.split()
        if len(parts) < 4 or parts[-1] != "T" or "#" not in parts[2]:
            continue
        cob, data = parts[2].split("#", 1)
        cob_id = int(cob, 16)
        if 0x201 <= cob_id <= 0x27F and len(data) == 12:
            _cw, target = struct.unpack("<Hi", bytes.fromhex(data))
            out.setdefault(cob_id - 0x200, []).append(target)
    return out


def events(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines() if x.strip()]


def dist_mm(a, b) -> float:
    return 1000.0 * math.sqrt(sum((float(x) - float(y)) ** 2 for x, y in zip(a, b)))
