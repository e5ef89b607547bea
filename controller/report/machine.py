"""What machine and software a run ran on, collected once at run start for run.json's ``machine``.

Everything here reads files of /proc and /sys or asks the interpreter; anything that cannot be read
is left out (or None) rather than raising, so the recorder can always call :func:`machine_info`.
"""

from __future__ import annotations

import os
import platform
import sys
from importlib import metadata
from typing import Any

#: Distributions whose versions a run records (the solvers, the bus stack, the figures).
PACKAGES = ("cablebot", "numpy", "scipy", "python-can", "canopen", "piqp", "qpsolvers", "filterpy", "matplotlib")

_POLICIES = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
             if hasattr(os, n)}


def _read(path: str) -> str | None:
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.read().strip()
    except OSError:
        return None


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what :mod:`platform` knows."""
    text = _read("/proc/cpuinfo") or ""
    for line in text.splitlines():
        if line.lower().startswith(("model name", "hardware", "cpu model")):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def preempt_rt() -> tuple[bool, str]:
    """(PREEMPT_RT kernel?, how that was decided): /sys/kernel/realtime, else ``uname -v``."""
    flag = _read("/sys/kernel/realtime")
    if flag is not None:
        return flag == "1", f"/sys/kernel/realtime = {flag}"
    version = os.uname().version
    return "PREEMPT_RT" in version, "uname -v" + (" names PREEMPT_RT" if "PREEMPT_RT" in version else " has no PREEMPT_RT")


def scheduling(pid: int = 0) -> dict[str, Any]:
    """Scheduling policy, priority and CPU affinity of a thread/process (0 = the caller) as granted."""
    out: dict[str, Any] = {}
    try:
        pol = os.sched_getscheduler(pid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)   # systemd sets the flag
        out["policy"] = _POLICIES.get(pol, str(pol))
        out["priority"] = os.sched_getparam(pid).sched_priority
    except (OSError, AttributeError):
        pass
    try:
        out["affinity"] = sorted(os.sched_getaffinity(pid))
    except (OSError, AttributeError):
        pass
    slack = _read("/proc/self/timerslack_ns") if pid == 0 else None
    if slack is not None and slack.isdigit():
        out["timer_slack_ns"] = int(slack)
    return out


def package_versions(names: tuple[str, ...] = PACKAGES) -> dict[str, str | None]:
    """Installed version of each distribution (None when it is not installed)."""
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def machine_info() -> dict[str, Any]:
    """The machine, kernel and interpreter, JSON-ready (for run.json's ``machine``).

    Keys: ``cpu``, ``cores``, ``cores_usable``, ``hostname``, ``kernel`` (release), ``kernel_version``
    (``uname -v``), ``preempt_rt`` (bool), ``preempt_rt_source``, ``preempt_mode`` (e.g.
    ``PREEMPT_DYNAMIC``), ``clocksource``, ``cmdline_isolcpus``, ``python``, ``python_implementation``,
    ``packages`` (name -> version), ``scheduling`` (of the calling thread: policy, priority, affinity).
    The loop's own policy and priority, as granted, belong in run.json's ``realtime``
    (call :func:`scheduling` from the loop thread after the real-time settings were applied).
    """
    uname = os.uname()
    rt, rt_source = preempt_rt()
    mode = next((w for w in ("PREEMPT_RT", "PREEMPT_DYNAMIC", "PREEMPT") if w in uname.version.split()), None)
    cmdline = _read("/proc/cmdline") or ""
    isol = [w.split("=", 1)[1] for w in cmdline.split() if w.startswith("isolcpus=")]
    try:
        usable = len(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        usable = os.cpu_count()
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "hostname": uname.nodename,
        "kernel": uname.release,
        "kernel_version": uname.version,
        "machine": uname.machine,
        "preempt_rt": rt,
        "preempt_rt_source": rt_source,
        "preempt_mode": mode,
        "clocksource": _read("/sys/devices/system/clocksource/clocksource0/current_clocksource"),
        "cmdline_isolcpus": isol[0] if isol else None,
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "python_executable": sys.executable,
        "packages": package_versions(),
        "scheduling": scheduling(0),
    }
