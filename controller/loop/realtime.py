"""Real-time settings of the controller's loop thread: try each one, report what was granted, carry on.

SCHED_FIFO (``os.sched_setscheduler``), CPU affinity (``os.sched_setaffinity``) and ``mlockall``
(through ctypes on libc) need privileges (CAP_SYS_NICE, CAP_IPC_LOCK or an rtprio/memlock limit);
without them the loop still runs, and the run folder's ``run.json`` says what it got. The garbage
collector is frozen after the warm-up cycles (``gc.collect(); gc.freeze(); gc.disable()``) so that no
collection pause lands inside a cycle.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
from dataclasses import asdict, dataclass, field
from typing import Any

# mlockall flags (linux/mman.h)
MCL_CURRENT = 1
MCL_FUTURE = 2


@dataclass
class RealtimeGrant:
    """What was asked for and what the kernel granted. ``notes`` explain every refusal."""

    sched_fifo_requested: bool = False
    sched_fifo: bool = False
    priority: int = 0
    affinity_requested: list[int] | None = None
    affinity: list[int] | None = None
    mlockall_requested: bool = False
    mlockall: bool = False
    gc_frozen: bool = False
    switch_interval_s: float = 0.0
    preempt_rt: bool = False
    kernel: str = ""
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def kernel_is_preempt_rt() -> bool:
    """True on a PREEMPT_RT kernel (``/sys/kernel/realtime`` reads 1, or the version says PREEMPT_RT)."""
    try:
        with open("/sys/kernel/realtime") as f:
            if f.read().strip() == "1":
                return True
    except OSError:
        pass
    return "PREEMPT_RT" in os.uname().version


def _mlockall() -> tuple[bool, str]:
    name = ctypes.util.find_library("c")
    if not name:
        return False, "mlockall: libc not found"
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError) as exc:
        return False, f"mlockall: {exc}"
    if rc != 0:
        err = ctypes.get_errno()
        return False, f"mlockall: {os.strerror(err)} (needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK)"
    return True, ""


def munlockall() -> None:
    """Undo :func:`_mlockall` (tests and the end of a run)."""
    name = ctypes.util.find_library("c")
    if name:
        try:
            ctypes.CDLL(name).munlockall()
        except (OSError, AttributeError):
            pass


def apply_realtime(sched_fifo: bool = True, priority: int = 50, cpus: list[int] | None = None,
                   lock_memory: bool = True, switch_interval_s: float | None = 0.0005) -> RealtimeGrant:
    """Apply the real-time settings to the calling thread (and process, for mlockall).

    ``priority`` is the SCHED_FIFO priority (ros2_control's default 50). ``cpus``: the CPUs to pin
    the calling thread to (None: leave the affinity alone). ``switch_interval_s`` lowers the GIL
    switch interval (5 ms by default) so that another Python thread of the process (the recorder's
    drainer, the notifier, an in-process emulator) cannot hold the loop off for that long.
    Nothing here raises on a refusal; the returned grant says what happened.
    """
    g = RealtimeGrant(sched_fifo_requested=sched_fifo, mlockall_requested=lock_memory,
                      affinity_requested=list(cpus) if cpus is not None else None)
    g.preempt_rt = kernel_is_preempt_rt()
    g.kernel = f"{os.uname().sysname} {os.uname().release} {os.uname().version}"
    if sched_fifo:
        if not hasattr(os, "sched_setscheduler"):
            g.notes.append("SCHED_FIFO: not available on this platform")
        else:
            try:
                prio = max(os.sched_get_priority_min(os.SCHED_FIFO),
                           min(priority, os.sched_get_priority_max(os.SCHED_FIFO)))
                # pid 0 = the calling thread on Linux: only the loop thread runs real-time.
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
                g.sched_fifo, g.priority = True, prio
            except (PermissionError, OSError) as exc:
                g.notes.append(f"SCHED_FIFO: {exc.strerror or exc} (needs CAP_SYS_NICE or an rtprio limit)")
    if cpus is not None:
        try:
            os.sched_setaffinity(0, set(cpus))
            g.affinity = sorted(os.sched_getaffinity(0))
        except (OSError, ValueError, AttributeError) as exc:
            g.notes.append(f"affinity {cpus}: {exc}")
    elif hasattr(os, "sched_getaffinity"):
        g.affinity = sorted(os.sched_getaffinity(0))
    if lock_memory:
        ok, note = _mlockall()
        g.mlockall = ok
        if note:
            g.notes.append(note)
    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    g.switch_interval_s = sys.getswitchinterval()
    return g


def release_realtime(grant: RealtimeGrant) -> None:
    """Return the calling thread to SCHED_OTHER and unlock memory (end of a run, tests)."""
    if grant.sched_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    if grant.mlockall:
        munlockall()
    # The grant keeps saying what the cyclic phase ran with; only the collector comes back.
    gc.unfreeze()
    gc.enable()


def freeze_gc(grant: RealtimeGrant | None = None) -> None:
    """Collect once, move every live object to the permanent generation, and disable the collector."""
    gc.collect()
    gc.freeze()
    gc.disable()
    if grant is not None:
        grant.gc_frozen = True


def thaw_gc(grant: RealtimeGrant | None = None) -> None:
    """Re-enable the collector after the cyclic phase."""
    gc.unfreeze()
    gc.enable()
    if grant is not None:
        grant.gc_frozen = False
