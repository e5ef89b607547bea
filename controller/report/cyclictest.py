"""The machine's own timer latency, measured by cyclictest (Debian's rt-tests) beside the loop.

cyclictest's latency is the wake-up time minus the absolute deadline of a periodic
``clock_nanosleep`` thread: the same definition as the loop's cycle-start lateness, so its figures
are the floor a Python loop on this machine and kernel can reach in the same run.

Use from the recorder::

    ct = start_cyclictest(run_dir, duration_s=30, interval_us=4000, priority=50)   # at run start
    ...                                                                            # the run
    run_json["realtime"]["cyclictest"] = finish_cyclictest(ct)                     # at run end

``finish_cyclictest`` writes cyclictest's output to ``run_dir/cyclictest.txt`` (the report reads it
from there) and returns a summary dict that is JSON-ready. When cyclictest is not on PATH,
``start_cyclictest`` returns a handle that says so, and the summary is
``{"available": False, "reason": ...}``. Nothing here raises for a missing or failing cyclictest.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

OUTPUT_FILE = "cyclictest.txt"
DEFAULT_HISTOGRAM_US = 1000

_SUMMARY = re.compile(r"^#\s*(Min|Avg|Max) Latencies:\s*(.*)$")
_OVERFLOW = re.compile(r"^#\s*Histogram Overflows:\s*(.*)$")
_TOTAL = re.compile(r"^#\s*Total:\s*(.*)$")


@dataclass
class CyclictestResult:
    """cyclictest's ``-h`` output for one run (first thread when several were run).

    Latencies in microseconds. ``histogram[k]`` counts the wake-ups with latency in [k, k+1) us;
    ``overflows`` those beyond the histogram's range.
    """

    min_us: float
    avg_us: float
    max_us: float
    overflows: int
    total: int
    histogram: np.ndarray
    threads: int = 1

    def percentile_us(self, q: float) -> float:
        """Percentile ``q`` (0..100) from the histogram; inf when it falls among the overflows."""
        counts = self.histogram
        n = int(counts.sum()) + self.overflows
        if n == 0:
            return math.nan
        rank = q / 100.0 * n
        csum = np.cumsum(counts)
        idx = int(np.searchsorted(csum, rank, side="left"))
        return float(idx) if idx < len(counts) else math.inf

    def to_dict(self) -> dict[str, Any]:
        return {
            "available": True, "min_us": self.min_us, "avg_us": self.avg_us, "max_us": self.max_us,
            # null when the percentile lies beyond the histogram (among the overflows)
            "p50_us": _finite_or_none(self.percentile_us(50)), "p99_us": _finite_or_none(self.percentile_us(99)),
            "overflows": self.overflows, "total": self.total, "threads": self.threads,
        }


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def parse_cyclictest(text: str) -> CyclictestResult | None:
    """Parse the output of ``cyclictest -q -h N``; None when it holds no summary lines."""
    rows: list[list[int]] = []
    stats: dict[str, list[float]] = {}
    overflows: list[int] = []
    total: list[int] = []
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        if line.startswith("#"):
            m = _SUMMARY.match(line)
            if m:
                stats[m.group(1)] = [float(v) for v in m.group(2).split()]
                continue
            m = _OVERFLOW.match(line)
            if m:
                overflows = [int(v) for v in m.group(1).split()]
                continue
            m = _TOTAL.match(line)
            if m:
                total = [int(v) for v in m.group(1).split()]
            continue
        parts = line.split()
        if parts and all(p.isdigit() for p in parts):
            rows.append([int(p) for p in parts])
    if not all(k in stats and stats[k] for k in ("Min", "Avg", "Max")):
        return None
    hist = np.zeros(0, dtype=np.int64)
    if rows:
        width = max(r[0] for r in rows) + 1
        hist = np.zeros(width, dtype=np.int64)
        for r in rows:
            if len(r) > 1:
                hist[r[0]] += r[1]  # thread 0's column
    ovf = overflows[0] if overflows else 0
    tot = total[0] if total else int(hist.sum()) + ovf
    return CyclictestResult(
        min_us=stats["Min"][0], avg_us=stats["Avg"][0], max_us=stats["Max"][0], overflows=ovf,
        total=tot, histogram=hist, threads=len(stats["Max"]),
    )


def cyclictest_path() -> str | None:
    """Where cyclictest is on PATH, or None."""
    return shutil.which("cyclictest")


@dataclass
class CyclictestRun:
    """A cyclictest started beside the loop (see :func:`start_cyclictest`)."""

    run_dir: Path
    command: list[str] = field(default_factory=list)
    process: subprocess.Popen | None = None
    reason: str = ""          # why it is not running, when process is None
    started_monotonic: float = 0.0
    duration_s: float = 0.0


def start_cyclictest(run_dir: str | Path, duration_s: float, interval_us: int, priority: int = 0,
                     cpu: int | None = None, histogram_us: int = DEFAULT_HISTOGRAM_US) -> CyclictestRun:
    """Start ``cyclictest -q -m -t1 -i INTERVAL -h N -D DURATION [-p PRIO] [-a CPU]`` in the background.

    Run it at the loop's priority and period so that the two measure the same thing. Its stdout goes
    to a pipe collected by :func:`finish_cyclictest`; it never writes to the terminal.
    """
    path = cyclictest_path()
    run = CyclictestRun(run_dir=Path(run_dir), duration_s=float(duration_s))
    if path is None:
        run.reason = "cyclictest (Debian package rt-tests) is not on PATH"
        return run
    seconds = max(1, int(math.ceil(duration_s)))
    cmd = [path, "-q", "-m", "-t", "1", "-i", str(int(interval_us)), "-h", str(int(histogram_us)),
           "-D", f"{seconds}s"]
    if priority > 0:
        cmd += ["-p", str(int(priority))]
    if cpu is not None:
        cmd += ["-a", str(int(cpu))]
    run.command = cmd
    try:
        run.process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                       stdin=subprocess.DEVNULL)
    except OSError as exc:
        run.reason = f"cyclictest could not be started: {exc}"
        return run
    run.started_monotonic = time.monotonic()
    return run


def finish_cyclictest(run: CyclictestRun, timeout_s: float = 5.0) -> dict[str, Any]:
    """Wait for cyclictest (stopping it if it outlives ``timeout_s``), save its output, summarise it."""
    if run.process is None:
        return {"available": False, "reason": run.reason}
    remaining = run.duration_s + 1.0 - (time.monotonic() - run.started_monotonic)
    try:
        out, err = run.process.communicate(timeout=max(timeout_s, remaining))
    except subprocess.TimeoutExpired:
        run.process.send_signal(2)  # SIGINT: cyclictest prints its histogram on the way out
        try:
            out, err = run.process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            run.process.kill()
            out, err = run.process.communicate()
    text = (out or "") + "".join(f"# stderr: {line}\n" for line in (err or "").splitlines())
    try:
        (run.run_dir / OUTPUT_FILE).write_text(f"# command: {' '.join(run.command)}\n" + text, encoding="utf-8")
    except OSError:
        pass  # the summary below still goes into run.json
    result = parse_cyclictest(out or "")
    if result is None:
        first_err = (err or "").strip().splitlines()
        why = first_err[0] if first_err else f"exit code {run.process.returncode}"
        return {"available": False, "reason": f"cyclictest gave no histogram ({why})",
                "command": " ".join(run.command)}
    summary = result.to_dict()
    summary["command"] = " ".join(run.command)
    return summary


def load_cyclictest(run_dir: str | Path) -> CyclictestResult | None:
    """The cyclictest measurement saved in a run folder, or None."""
    file = Path(run_dir) / OUTPUT_FILE
    try:
        return parse_cyclictest(file.read_text(encoding="utf-8", errors="replace"))
    except OSError:
        return None
