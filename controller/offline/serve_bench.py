"""The cycle's time with and without the control socket's clients (issue 24's figure).

Runs ``cablebot serve`` on the embedded rig (static plant, paced) in a subprocess and, in the same
session, alternates windows of ``--window`` s: *quiet* (one client polling nothing: the socket
idle) and *loaded* (50 idle connections plus one subscriber at 100 Hz that reads every line).
From the session's cycles.csv it takes each window's cycles (by the state's cycle counter) and
reports, per condition, the median over its windows of the p99 of ``t_cycle_us`` (the compute,
read -> targets) and of ``lateness_us`` (the wake-up), and the ratios loaded / quiet. Quiet and
loaded windows interleave so that a shared machine's load drifts into both alike.

With ``--viewer`` the second condition is *viewer* instead (issue 27's figure): the Foxglove
gateway (``python -m controller.viewer``, as ``serve --foxglove`` starts it: SCHED_OTHER at nice
10, its subscription at 20 Hz) running and one Foxglove client (foxglove.websocket.v1) subscribed to every
channel it advertises and reading every message (the gateway's CPU share is reported); the gateway is started before each such window
(once it has subscribed and the client receives) and stopped after it, so the quiet windows have
no gateway at all.

    python -m controller.offline.serve_bench [--windows 3] [--window 10] [--viewer] [--realtime] [--json]

A raw JSON-lines client (the codec's format): this room imports nothing of the service.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def _call(sock: socket.socket, buf: list[bytes], cmd: str, args: dict | None = None) -> dict:
    req = {"id": cmd, "cmd": cmd, **({"args": args} if args else {})}
    sock.sendall((json.dumps(req) + "\n").encode())
    while True:
        while b"\n" not in buf[0]:
            data = sock.recv(65536)
            if not data:
                raise ConnectionError("closed")
            buf[0] += data
        line, buf[0] = buf[0].split(b"\n", 1)
        msg = json.loads(line)
        if msg.get("id") == cmd and "ok" in msg:
            return msg


def _connect(path: Path, timeout: float = 300.0) -> socket.socket:
    t_end = time.monotonic() + timeout
    while True:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.connect(str(path))
            s.settimeout(10)
            return s
        except OSError:
            s.close()
            if time.monotonic() > t_end:
                raise
            time.sleep(0.2)


class _Viewer:
    """The gateway on a free loopback port and one Foxglove client reading all its channels."""

    def __init__(self, sock_path: Path, timeout: float = 120.0) -> None:
        from websockets.sync.client import connect

        # as serve --foxglove starts it (controller/service/viewer_process.py, a room this one may not
        # import): SCHED_OTHER (inherited here), nice 10
        self.proc = subprocess.Popen([sys.executable, "-m", "controller.viewer", "--socket", str(sock_path),
                                      "--listen", "127.0.0.1:0", "--parent", str(os.getpid())],
                                     stderr=subprocess.PIPE, text=True)
        os.setpriority(os.PRIO_PROCESS, self.proc.pid, max(10, os.getpriority(os.PRIO_PROCESS, self.proc.pid)))
        port = None
        subscribed = False
        t_end = time.monotonic() + timeout
        while not (port and subscribed):
            line = self.proc.stderr.readline()
            if not line or time.monotonic() > t_end:
                self.proc.kill()
                raise RuntimeError("the gateway did not start")
            if "listening on ws://" in line:
                port = int(line.split("ws://", 1)[1].split(" ", 1)[0].rsplit(":", 1)[1])
            subscribed = subscribed or "subscribed to" in line
        threading.Thread(target=self.proc.stderr.read, daemon=True).start()
        self._cm = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1"], max_size=None)
        self.ws = self._cm.__enter__()
        json.loads(self.ws.recv(timeout=20))              # serverInfo
        adv = json.loads(self.ws.recv(timeout=20))        # advertise
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": c["id"]} for i, c in enumerate(adv["channels"])]}))
        self.frames = 0
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        while self.frames < 20:                           # the stream flows
            if time.monotonic() > t_end:
                raise RuntimeError("no messages from the gateway")
            time.sleep(0.1)
        self._cpu0, self._t0 = self.cpu_s(), time.monotonic()

    def cpu_s(self) -> float:
        """The gateway's CPU time so far (user + system), s."""
        f = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")

    def cpu_share(self) -> float:
        """The gateway's CPU time over the wall time since the stream flowed (1.0 = one core)."""
        return (self.cpu_s() - self._cpu0) / (time.monotonic() - self._t0)

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return
            if isinstance(m, bytes):
                self.frames += 1

    def close(self) -> int:
        self._stop.set()
        self._reader.join(2)
        try:
            self._cm.__exit__(None, None, None)
        except Exception:  # noqa: BLE001
            pass
        self.proc.terminate()
        return self.proc.wait(20)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--windows", type=int, default=3, help="windows per condition (default 3)")
    ap.add_argument("--window", type=float, default=10.0, metavar="S", help="length of a window, s (default 10)")
    ap.add_argument("--rate", type=float, default=100.0, metavar="HZ")
    ap.add_argument("--viewer", action="store_true",
                    help="second condition: the Foxglove gateway and one client on all channels (issue 27)")
    ap.add_argument("--realtime", action="store_true",
                    help="let serve take SCHED_FIFO and mlockall as on the robot (default: --no-realtime)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="cablebot-serve-bench-"))
    sock_path = tmp / "c.sock"
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "controller", "serve", "--plant", "static", "--rate", f"{args.rate:g}",
           "--start-pose-reference", "on", "--state-dir", str(tmp / "state"), "--socket", str(sock_path),
           "--log-dir", str(tmp / "logs"), *([] if args.realtime else ["--no-realtime"])]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    windows: list[tuple[str, int, int]] = []
    other = "viewer" if args.viewer else "loaded"
    frames: list[int] = []
    cpu: list[float] = []
    try:
        ctl = _connect(sock_path)
        buf = [b""]
        while _call(ctl, buf, "status")["result"]["state"] == "starting":
            time.sleep(0.5)
        time.sleep(2.0)
        for w in range(2 * args.windows):
            kind = "quiet" if w % 2 == 0 else other
            idle: list[socket.socket] = []
            stop = threading.Event()
            reader = None
            viewer = None
            if kind == "viewer":
                viewer = _Viewer(sock_path)
                time.sleep(0.5)
            if kind == "loaded":
                idle = [_connect(sock_path) for _ in range(50)]
                sub = _connect(sock_path)
                sub.sendall(b'{"id": 1, "cmd": "subscribe", "args": {"rate_hz": 100}}\n')

                def read(s=sub):
                    while not stop.is_set():
                        try:
                            if not s.recv(65536):
                                return
                        except OSError:
                            return
                reader = threading.Thread(target=read, daemon=True)
                reader.start()
                idle.append(sub)
                time.sleep(0.5)
            k0 = _call(ctl, buf, "status")["result"]["cycle"]
            time.sleep(args.window)
            k1 = _call(ctl, buf, "status")["result"]["cycle"]
            windows.append((kind, k0, k1))
            if viewer is not None:
                n0 = viewer.frames
                cpu.append(viewer.cpu_share())
                viewer.close()
                frames.append(n0)
            stop.set()
            for s in idle:
                s.close()
        ctl.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(120)
    run_dir = sorted((tmp / "logs").iterdir())[-1]
    with open(run_dir / "cycles.csv") as f:
        rows = list(csv.DictReader(f))
    cyc = np.array([int(r["cycle"]) for r in rows])
    tc = np.array([float(r["t_cycle_us"] or "nan") for r in rows])
    late = np.array([float(r["lateness_us"] or "nan") for r in rows])
    per: dict[str, dict[str, list[float]]] = {"quiet": {"t_cycle": [], "lateness": []},
                                               other: {"t_cycle": [], "lateness": []}}
    for kind, k0, k1 in windows:
        m = (cyc >= k0) & (cyc < k1)
        per[kind]["t_cycle"].append(float(np.nanpercentile(tc[m], 99)))
        per[kind]["lateness"].append(float(np.nanpercentile(late[m], 99)))
    out = {k: {"p99_t_cycle_us_median": float(np.median(v["t_cycle"])), "p99_t_cycle_us": v["t_cycle"],
               "p99_lateness_us_median": float(np.median(v["lateness"])), "p99_lateness_us": v["lateness"]}
           for k, v in per.items()}
    out["ratio_t_cycle_p99"] = out[other]["p99_t_cycle_us_median"] / out["quiet"]["p99_t_cycle_us_median"]
    out["ratio_lateness_p99"] = out[other]["p99_lateness_us_median"] / out["quiet"]["p99_lateness_us_median"]
    out["windows"] = windows
    out["realtime"] = json.loads((run_dir / "run.json").read_text()).get("realtime")
    if args.viewer:
        out["viewer_frames_per_window"] = frames
        out["gateway_cpu_share"] = cpu
    out["run_dir"] = str(run_dir)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for k in ("quiet", other):
            o = out[k]
            print(f"{k:>6}: cycle compute p99 {o['p99_t_cycle_us_median']:.0f} us (windows {[round(v) for v in o['p99_t_cycle_us']]}), "
                  f"lateness p99 {o['p99_lateness_us_median']:.0f} us")
        if frames:
            print(f"viewer: {frames} Foxglove messages received per viewer window; the gateway's CPU "
                  f"{[round(100 * c) for c in cpu]} % of a core")
        print(f"{other} / quiet: compute p99 x{out['ratio_t_cycle_p99']:.2f}, lateness p99 x{out['ratio_lateness_p99']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
