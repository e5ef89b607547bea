"""The cycle's time with and without the control socket's clients (issue 24's figure).

Runs ``cablebot serve`` on the embedded rig (static plant, paced) in a subprocess and, in the same
session, alternates windows of ``--window`` s: *quiet* (one client polling nothing: the socket
idle) and *loaded* (50 idle connections plus one subscriber at 100 Hz that reads every line).
From the session's cycles.csv it takes each window's cycles (by the state's cycle counter) and
reports, per condition, the median over its windows of the p99 of ``t_cycle_us`` (the compute,
read -> targets) and of ``lateness_us`` (the wake-up), and the ratios loaded / quiet. Quiet and
loaded windows interleave so that a shared machine's load drifts into both alike.

    python -m controller.offline.serve_bench [--windows 3] [--window 10] [--json]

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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--windows", type=int, default=3, help="windows per condition (default 3)")
    ap.add_argument("--window", type=float, default=10.0, metavar="S", help="length of a window, s (default 10)")
    ap.add_argument("--rate", type=float, default=100.0, metavar="HZ")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="cablebot-serve-bench-"))
    sock_path = tmp / "c.sock"
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "controller", "serve", "--plant", "static", "--no-realtime", "--rate", f"{args.rate:g}",
           "--start-pose-reference", "on", "--state-dir", str(tmp / "state"), "--socket", str(sock_path),
           "--log-dir", str(tmp / "logs")]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    windows: list[tuple[str, int, int]] = []
    try:
        ctl = _connect(sock_path)
        buf = [b""]
        while _call(ctl, buf, "status")["result"]["state"] == "starting":
            time.sleep(0.5)
        time.sleep(2.0)
        for w in range(2 * args.windows):
            kind = "quiet" if w % 2 == 0 else "loaded"
            idle: list[socket.socket] = []
            stop = threading.Event()
            reader = None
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
                                               "loaded": {"t_cycle": [], "lateness": []}}
    for kind, k0, k1 in windows:
        m = (cyc >= k0) & (cyc < k1)
        per[kind]["t_cycle"].append(float(np.nanpercentile(tc[m], 99)))
        per[kind]["lateness"].append(float(np.nanpercentile(late[m], 99)))
    out = {k: {"p99_t_cycle_us_median": float(np.median(v["t_cycle"])), "p99_t_cycle_us": v["t_cycle"],
               "p99_lateness_us_median": float(np.median(v["lateness"])), "p99_lateness_us": v["lateness"]}
           for k, v in per.items()}
    out["ratio_t_cycle_p99"] = out["loaded"]["p99_t_cycle_us_median"] / out["quiet"]["p99_t_cycle_us_median"]
    out["ratio_lateness_p99"] = out["loaded"]["p99_lateness_us_median"] / out["quiet"]["p99_lateness_us_median"]
    out["windows"] = windows
    out["run_dir"] = str(run_dir)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for k in ("quiet", "loaded"):
            o = out[k]
            print(f"{k:>6}: cycle compute p99 {o['p99_t_cycle_us_median']:.0f} us (windows {[round(v) for v in o['p99_t_cycle_us']]}), "
                  f"lateness p99 {o['p99_lateness_us_median']:.0f} us")
        print(f"loaded / quiet: compute p99 x{out['ratio_t_cycle_p99']:.2f}, lateness p99 x{out['ratio_lateness_p99']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
