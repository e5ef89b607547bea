"""``cablebot serve --foxglove``: the Foxglove gateway as a child process of the service.

The gateway (``python -m controller.viewer``, controller/viewer/) reads the control socket's
subscription like any client and serves it over WebSocket, so the real-time process opens no IP
socket and spends no CPU on JSON for viewers. :class:`ViewerProcess` starts it once the control
socket listens, moves it to SCHED_OTHER and off the loop's CPUs (it inherits both from serve, which
may already be pinned and real-time) at nice 10, watches it from a thread of its own, and stops it (SIGTERM,
then wait, then SIGKILL) when serve ends. A gateway that dies is reported on stderr (the journal)
and in events.jsonl (kind ``viewer``) and the service goes on: a viewer is not needed to move the
robot. Should serve itself be killed, the gateway's ``--parent`` ends it (PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

#: How long a stop waits for the gateway after SIGTERM before SIGKILL, s.
STOP_TIMEOUT_S = 5.0
#: The gateway's nice value: below the machine's ordinary work, as the run.mcap writer's (and the
#: viewer unit's Nice=). Where the loop shares a CPU with it (no isolated CPU, no SCHED_FIFO), the
#: scheduler then gives the gateway about a tenth of the loop's share when both want it.
NICE = 10


def isolated_cpus() -> set[int]:
    """The kernel's isolated CPUs (``isolcpus=``), empty when none or unknown."""
    try:
        text = Path("/sys/devices/system/cpu/isolated").read_text().strip()
    except OSError:
        return set()
    out: set[int] = set()
    for part in filter(None, text.split(",")):
        lo, _, hi = part.partition("-")
        try:
            out.update(range(int(lo), int(hi or lo) + 1))
        except ValueError:
            return set()
    return out


def helper_cpus(loop_cpus: list[int] | None, allowed: set[int] | None = None,
                isolated: set[int] | None = None) -> set[int] | None:
    """The CPUs for a helper process: those allowed, minus the loop's and the isolated ones.

    None when that leaves nothing (a 1-CPU machine, a loop pinned to every CPU): then the helper
    keeps the affinity it has, and SCHED_OTHER under the loop's SCHED_FIFO is what keeps it out
    of the loop's way."""
    allowed = set(os.sched_getaffinity(0)) if allowed is None else set(allowed)
    isolated = isolated_cpus() if isolated is None else isolated
    rest = allowed - set(loop_cpus or ()) - isolated
    return rest or None


class ViewerProcess:
    """The gateway child of one ``cablebot serve`` (see the module docstring).

    ``listen`` is ``(host, port)``; ``robot_args`` the ``--robot`` / ``--set`` arguments, as serve's.
    """

    def __init__(self, socket_path: str, listen: tuple[str, int], robot_args: list[str],
                 loop_cpus: list[int] | None = None, log: Any = None) -> None:
        self.socket_path = str(socket_path)
        self.listen = listen
        self.robot_args = list(robot_args)
        self.loop_cpus = loop_cpus
        self.proc: subprocess.Popen | None = None
        self.returncode: int | None = None
        self.stopping = False
        self.ctl: Any = None                  # the runner's controller, once attached (its recorder)
        self._pending: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._watcher: threading.Thread | None = None
        self._done = threading.Event()
        self._log = log or (lambda text: (sys.stderr.write(f"cablebot serve: {text}\n"), sys.stderr.flush()))

    def argv(self) -> list[str]:
        host, port = self.listen
        where = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        return [sys.executable, "-m", "controller.viewer", "--socket", self.socket_path, "--listen", where,
                *self.robot_args, "--parent", str(os.getpid())]

    def start(self) -> None:
        root = str(Path(__file__).resolve().parents[2])   # the tree this package was imported from
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
        for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):   # systemd talks to serve only
            env.pop(k, None)
        # stdout/stderr inherited: the gateway's lines go where serve's go (the journal)
        self.proc = subprocess.Popen(self.argv(), stdin=subprocess.DEVNULL, env=env, close_fds=True)
        self._ordinary(self.proc.pid)
        self._log(f"Foxglove gateway started (pid {self.proc.pid}, ws://{self.listen[0]}:{self.listen[1]})")
        self._watcher = threading.Thread(target=self._watch, name="cablebot-viewer-watch", daemon=True)
        self._watcher.start()

    def _ordinary(self, pid: int) -> None:
        """SCHED_OTHER at nice 10, off the loop's CPUs: lowering one's own child needs no privilege."""
        try:
            os.sched_setscheduler(pid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
        try:
            os.setpriority(os.PRIO_PROCESS, pid, max(NICE, os.getpriority(os.PRIO_PROCESS, pid)))
        except OSError:
            pass
        cpus = helper_cpus(self.loop_cpus)
        if cpus is not None:
            try:
                os.sched_setaffinity(pid, cpus)
            except OSError:
                pass

    def attach(self, ctl: Any) -> None:
        """The runner's controller (before its run): events go to its recorder once it has one."""
        self.ctl = ctl

    def _watch(self) -> None:
        assert self.proc is not None
        code = self.proc.wait()
        self.returncode = code
        if not self.stopping:
            self._log(f"the Foxglove gateway exited with {code}; the service goes on without it")
            with self._lock:
                self._pending.append({"viewer": "exited", "returncode": code,
                                      "listen": f"{self.listen[0]}:{self.listen[1]}"})
        # the recorder exists once the run started (configuration may still be under way)
        while not self._done.wait(0.25):
            if self._flush() or not self._pending:
                break
        self._flush()

    def _flush(self) -> bool:
        rec = getattr(self.ctl, "recorder", None)
        if rec is None:
            return False
        with self._lock:
            items, self._pending = self._pending, []
        svc = getattr(self.ctl, "hooks", None)
        t_s, k = float(getattr(svc, "_t_rec", 0.0)), int(getattr(svc, "k", -1))
        for d in items:
            rec.event(t_s, k, "viewer", None, d)
        return True

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """SIGTERM, wait up to ``timeout_s``, then SIGKILL. Idempotent; the exit code."""
        if self.proc is None:
            return None
        self.stopping = True
        if self.proc.poll() is None:
            try:
                self.proc.terminate()
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._log(f"the Foxglove gateway did not stop within {timeout_s:g} s: killed")
                self.proc.kill()
                self.proc.wait()
        self._done.set()
        if self._watcher is not None:
            self._watcher.join(1.0)
        return self.proc.returncode
