"""Process and capture helpers of the vcan hardware-in-loop suite.

The emulator and the controller are started as separate operating-system processes by the
absolute paths of this environment (``sys.executable`` and its ``cablebot`` script), because the
guest's PATH may not have the environment's interpreter first. ``candump -l`` (can-utils) records
the bus from a third process, the way one would on the winch controller PC.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import can

CHANNEL = "vcan0"
BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[2]
# Software emulation (the VM path) is about 18 times slower than the host: every wait below is
# scaled so the suite checks behaviour, never speed.
IN_VM = os.environ.get("CABLEBOT_HIL_MODE") == "vm"
SLOW = 18.0 if IN_VM else 1.0


def vcan_up(channel: str = CHANNEL) -> tuple[bool, str]:
    """(True, "") when a raw CAN socket can bind to ``channel`` on this kernel."""
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError) as exc:
        return False, f"no CAN in this kernel: {exc}"
    try:
        s.bind((channel,))
    except OSError as exc:
        return False, f"cannot bind to {channel}: {exc}"
    finally:
        s.close()
    return True, ""


def cablebot_exe() -> str:
    """The environment's ``cablebot`` entry point, by absolute path."""
    exe = BIN / "cablebot"
    if not exe.exists():
        raise FileNotFoundError(f"{exe} missing: install the project into this environment (pip install -e .)")
    return str(exe)


# ----------------------------------------------------------------------------------------------
# processes
# ----------------------------------------------------------------------------------------------

@dataclass
class Proc:
    """A child process whose stdout and stderr go to files (never to a pipe that could fill)."""

    name: str
    argv: list[str]
    out_dir: Path
    popen: subprocess.Popen = field(init=False)

    def __post_init__(self) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._out = open(self.stdout_path, "wb")
        self._err = open(self.stderr_path, "wb")
        self.started = time.monotonic()
        self.popen = subprocess.Popen(self.argv, stdout=self._out, stderr=self._err, stdin=subprocess.DEVNULL,
                                      cwd=self.out_dir, env=dict(os.environ, PYTHONUNBUFFERED="1"))

    @property
    def stdout_path(self) -> Path:
        return self.out_dir / f"{self.name}.stdout"

    @property
    def stderr_path(self) -> Path:
        return self.out_dir / f"{self.name}.stderr"

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors="replace")  # the child writes the file itself

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout=timeout)
        finally:
            self._close_if_done()

    def send_signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 30.0) -> int:
        """Ask the process to end with ``sig``; kill it if it does not within ``timeout`` s."""
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=30)
        self._close_if_done()
        return self.popen.returncode

    def _close_if_done(self) -> None:
        if self.popen.poll() is not None:
            self._out.close()
            self._err.close()

    def describe(self) -> str:
        return (f"{self.name}: {' '.join(self.argv)}\n  exit {self.popen.poll()}\n"
                f"  stdout:\n{self.stdout()[-3000:]}\n  stderr:\n{self.stderr()[-3000:]}")


#: The emulator's plant in the HIL scenarios unless a test asks for another: the static plant. In the
#: software-emulated guest Python runs ~18x slower and a 20-segment MoorDyn plant costs more than a
#: 4 Hz period (issue 12); scenario (a) also computes its truth with the static plant's own solver.
#: ``CABLEBOT_HIL_PLANT=dynamic`` runs every scenario on the dynamic plant (a fast host).
HIL_PLANT = os.environ.get("CABLEBOT_HIL_PLANT", "static")


def start_emulator(out_dir: Path, extra: list[str] | None = None, plant: str | None = None) -> Proc:
    """``python -m winch_emulator`` on vcan0 with ``--plant`` (default :data:`HIL_PLANT`) and ``extra``."""
    argv = [sys.executable, "-m", "winch_emulator", "--interface", "socketcan", "--channel", CHANNEL,
            "--plant", plant or HIL_PLANT]
    return Proc("emulator", argv + list(extra or []), out_dir)


def start_controller(out_dir: Path, rate_hz: float, duration_s: float, log_dir: Path,
                     extra: list[str] | None = None) -> Proc:
    argv = [cablebot_exe(), "run", "--interface", "socketcan", "--channel", CHANNEL,
            "--rate", f"{rate_hz:g}", "--duration", f"{duration_s:g}", "--log-dir", str(log_dir), "--json"]
    return Proc("controller", argv + list(extra or []), out_dir)


# ----------------------------------------------------------------------------------------------
# bus capture
# ----------------------------------------------------------------------------------------------

def receivers(channel: str = CHANNEL) -> int:
    """Number of CAN_RAW receivers the kernel has registered on ``channel``."""
    try:
        text = Path("/proc/net/can/rcvlist_all").read_text()
    except OSError:
        return 0
    return sum(1 for line in text.splitlines() if line.split()[:1] == [channel])


class Candump:
    """``candump -l vcan0`` in its own process; the log file is complete after :meth:`stop`."""

    def __init__(self, out_dir: Path, channel: str = CHANNEL) -> None:
        exe = shutil.which("candump")
        if exe is None:
            raise FileNotFoundError("candump (can-utils) is not installed")
        self.dir = out_dir / "candump"
        self.dir.mkdir(parents=True, exist_ok=True)
        before = receivers(channel)
        self.proc = Proc("candump", [exe, "-l", channel], self.dir)
        # candump prints nothing when it is ready; its socket's receiver shows up in the kernel's
        # /proc/net/can/rcvlist_all once it has bound, which is the moment frames start to count.
        deadline = time.monotonic() + 10.0 * SLOW
        while receivers(channel) <= before and self.proc.popen.poll() is None:
            if time.monotonic() > deadline:
                raise AssertionError(f"candump did not bind to {channel}:\n{self.proc.describe()}")
            time.sleep(0.05)
        if self.proc.popen.poll() is not None:
            raise AssertionError(f"candump ended at start:\n{self.proc.describe()}")

    def stop(self) -> Path:
        # candump closes its log on SIGINT/SIGTERM; its stdio buffer is flushed then.
        self.proc.stop(signal.SIGINT, timeout=30)
        logs = sorted(self.dir.glob("candump-*.log"))
        if not logs:
            raise AssertionError(f"candump wrote no log:\n{self.proc.describe()}")
        return logs[-1]


@dataclass(frozen=True)
class Frame:
    t: float
    can_id: int
    data: bytes
    extended: bool
    is_rx: bool = True

    @property
    def key(self) -> tuple[int, bytes]:
        return self.can_id, self.data


def read_candump_log(path: Path) -> list[Frame]:
    """Frames of a candump ``-l`` format file (as written by candump or python-can's can.Logger)."""
    return [Frame(m.timestamp, m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_rx)
            for m in can.CanutilsLogReader(str(path)) if not m.is_error_frame and not m.is_remote_frame]


# ----------------------------------------------------------------------------------------------
# run folder
# ----------------------------------------------------------------------------------------------

def run_dir_from_json(stdout: str) -> tuple[dict, Path]:
    """The controller's ``--json`` summary and its run folder."""
    text = stdout.strip()
    try:
        summary = json.loads(text)
    except json.JSONDecodeError as exc:
        raise AssertionError(f"controller stdout is not one JSON object ({exc}):\n{text[-2000:]}") from None
    return summary, Path(summary["run_dir"])


def read_cycles(run_dir: Path) -> list[dict]:
    with open(run_dir / "cycles.csv", newline="") as f:
        return list(csv.DictReader(f))


def read_events(run_dir: Path) -> list[dict]:
    with open(run_dir / "events.jsonl") as f:
        return [json.loads(line) for line in f if line.strip()]
