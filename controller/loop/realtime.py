"""Real-time settings of the controller's loop thread: try each one, report what was granted, carry on.

SCHED_FIFO (``os.sched_setscheduler``) needs CAP_SYS_NICE or an RLIMIT_RTPRIO at least the priority;
``mlockall`` (through ctypes on libc) needs CAP_IPC_LOCK or an RLIMIT_MEMLOCK larger than the process'
mappings; CPU affinity of the process' own threads (``os.sched_setaffinity``) needs nothing. The
systemd unit grants the two rlimits and no capability (controller/deploy/cablebot.service). Without
them the loop still runs: ``run.json``'s ``realtime`` says what was refused and why (``refused``,
``notes``, and ``privileges``: the capabilities and limits the process had), and one line on stderr
says it once, before the first cycle. The garbage collector is frozen after the warm-up cycles
(``gc.collect(); gc.freeze(); gc.disable()``) so that no collection pause lands inside a cycle.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import resource
import sys
from dataclasses import asdict, dataclass, field
from typing import Any

# mlockall flags (linux/mman.h)
MCL_CURRENT = 1
MCL_FUTURE = 2
# SCHED_FIFO priority of the loop thread (ros2_control's default); the CAN notifier runs one below it.
# The systemd unit's LimitRTPRIO= must allow it (controller/commands/service.py).
LOOP_PRIORITY = 50
# Capability bit numbers (linux/capability.h) of the two that grant what the loop asks for.
CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23
# sched_setscheduler(2) policy flag: children (and threads) created later start SCHED_OTHER. Once set,
# only CAP_SYS_NICE may clear it, so it is kept on every call (systemd sets it: CPUSchedulingResetOnFork=).
SCHED_RESET_ON_FORK = getattr(os, "SCHED_RESET_ON_FORK", 0x40000000)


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
    refused: list[str] = field(default_factory=list)     # "SCHED_FIFO", "mlockall", "affinity": asked, not granted
    granted_by: dict[str, str] = field(default_factory=dict)   # setting -> "CAP_SYS_NICE", "RLIMIT_RTPRIO 50", ...
    privileges: dict[str, Any] = field(default_factory=dict)   # see :func:`privileges`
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


def _limit(value: int) -> int | str:
    return "unlimited" if value == resource.RLIM_INFINITY else int(value)


def privileges() -> dict[str, Any]:
    """What this process may do for real time: uid, capability sets, RLIMIT_RTPRIO and RLIMIT_MEMLOCK.

    ``cap_sys_nice`` / ``cap_ipc_lock``: in the effective set. The sets are the hex masks of
    /proc/self/status (CapEff, CapPrm, CapBnd, CapAmb); limits are (soft, hard), bytes for memlock,
    "unlimited" for RLIM_INFINITY.
    """
    out: dict[str, Any] = {"uid": os.getuid(), "euid": os.geteuid()}
    try:
        with open("/proc/self/status") as f:
            status = dict(line.split(":", 1) for line in f if ":" in line)
        for key in ("CapEff", "CapPrm", "CapBnd", "CapAmb"):
            if key in status:
                out[key.lower()] = "0x" + status[key].strip()
    except OSError:
        pass
    eff = int(out.get("capeff", "0x0"), 16) if "capeff" in out else None
    out["cap_sys_nice"] = None if eff is None else bool(eff >> CAP_SYS_NICE & 1)
    out["cap_ipc_lock"] = None if eff is None else bool(eff >> CAP_IPC_LOCK & 1)
    for name, res in (("rlimit_rtprio", "RLIMIT_RTPRIO"), ("rlimit_memlock", "RLIMIT_MEMLOCK")):
        if hasattr(resource, res):
            soft, hard = resource.getrlimit(getattr(resource, res))
            out[name] = [_limit(soft), _limit(hard)]
    return out


def _mapped_bytes() -> int | None:
    """The process' mapped memory (VmSize), which mlockall(MCL_CURRENT) must lock; None if unknown."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _mlockall() -> tuple[bool, str]:
    name = ctypes.util.find_library("c")
    if not name:
        return False, "libc not found"
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError) as exc:
        return False, str(exc)
    if rc != 0:
        err = ctypes.get_errno()
        return False, os.strerror(err)
    return True, ""


def munlockall() -> None:
    """Undo :func:`_mlockall` (tests and the end of a run)."""
    name = ctypes.util.find_library("c")
    if name:
        try:
            ctypes.CDLL(name).munlockall()
        except (OSError, AttributeError):
            pass


def apply_realtime(sched_fifo: bool = True, priority: int = LOOP_PRIORITY, cpus: list[int] | None = None,
                   lock_memory: bool = True, switch_interval_s: float | None = 0.0005,
                   announce: bool = True) -> RealtimeGrant:
    """Apply the real-time settings to the calling thread (and process, for mlockall).

    ``priority`` is the SCHED_FIFO priority (ros2_control's default 50). ``cpus``: the CPUs to pin
    the calling thread to (None: leave the affinity alone). ``switch_interval_s`` lowers the GIL
    switch interval (5 ms by default) so that another Python thread of the process (the recorder's
    drainer, the notifier, an in-process emulator) cannot hold the loop off for that long.
    Nothing here raises on a refusal; the returned grant says what happened, and with ``announce``
    one line on stderr names every refused setting and the privilege that was missing (called once,
    before the cyclic phase: never on the cycle path).
    """
    g = RealtimeGrant(sched_fifo_requested=sched_fifo, mlockall_requested=lock_memory,
                      affinity_requested=list(cpus) if cpus is not None else None)
    g.preempt_rt = kernel_is_preempt_rt()
    g.kernel = f"{os.uname().sysname} {os.uname().release} {os.uname().version}"
    g.privileges = priv = privileges()
    rtprio_soft = priv.get("rlimit_rtprio", [0, 0])[0]
    if sched_fifo:
        if not hasattr(os, "sched_setscheduler"):
            g.refused.append("SCHED_FIFO")
            g.notes.append("SCHED_FIFO: not available on this platform")
        else:
            prio = max(os.sched_get_priority_min(os.SCHED_FIFO),
                       min(priority, os.sched_get_priority_max(os.SCHED_FIFO)))
            try:
                # pid 0 = the calling thread on Linux: only the loop thread runs real-time. With
                # SCHED_RESET_ON_FORK: a child the loop starts runs SCHED_OTHER, and without
                # CAP_SYS_NICE the flag (set by systemd's CPUSchedulingResetOnFork=) may not be cleared.
                os.sched_setscheduler(0, os.SCHED_FIFO | SCHED_RESET_ON_FORK, os.sched_param(prio))
                g.sched_fifo, g.priority = True, prio
                g.granted_by["SCHED_FIFO"] = ("CAP_SYS_NICE" if priv.get("cap_sys_nice") else
                                              f"RLIMIT_RTPRIO {rtprio_soft}")
            except (PermissionError, OSError) as exc:
                g.refused.append("SCHED_FIFO")
                g.notes.append(f"SCHED_FIFO {prio}: refused, {exc.strerror or exc}: "
                               + ("CAP_SYS_NICE is in the effective set; a cgroup or security module may forbid it"
                                  if priv.get("cap_sys_nice") else
                                  f"no CAP_SYS_NICE and RLIMIT_RTPRIO is {rtprio_soft} (< {prio}); "
                                  f"grant LimitRTPRIO={prio} (systemd) or CAP_SYS_NICE"))
    if cpus is not None:
        try:
            os.sched_setaffinity(0, set(cpus))
            g.affinity = sorted(os.sched_getaffinity(0))
        except (OSError, ValueError, AttributeError) as exc:
            g.refused.append("affinity")
            g.notes.append(f"affinity {cpus}: refused, {exc} (CPUs outside the cgroup's cpuset or offline?)")
    elif hasattr(os, "sched_getaffinity"):
        g.affinity = sorted(os.sched_getaffinity(0))
    if lock_memory:
        mapped = _mapped_bytes()   # before the call: what MCL_CURRENT had to lock
        ok, note = _mlockall()
        g.mlockall = ok
        memlock = priv.get("rlimit_memlock", ["unknown", "unknown"])[0]
        if ok:
            g.granted_by["mlockall"] = "CAP_IPC_LOCK" if priv.get("cap_ipc_lock") else f"RLIMIT_MEMLOCK {memlock}"
        else:
            g.refused.append("mlockall")
            size = f"{mapped / 2**20:.0f} MiB" if mapped is not None else "the process' mappings"
            g.notes.append(f"mlockall: refused, {note}: " + (
                "CAP_IPC_LOCK is in the effective set" if priv.get("cap_ipc_lock") else
                f"no CAP_IPC_LOCK and RLIMIT_MEMLOCK {memlock} B is below the {size} mapped; "
                "grant LimitMEMLOCK=infinity (systemd) or CAP_IPC_LOCK") + "; page faults can stall the loop")
    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    g.switch_interval_s = sys.getswitchinterval()
    if announce and g.refused:
        # Every note so far is a refusal (the runner appends its helper-thread notes later).
        sys.stderr.write(f"cablebot: real time: not granted: {'; '.join(g.notes)}. "
                         "The loop runs without it (run.json: realtime).\n")
        sys.stderr.flush()
    return g


def release_realtime(grant: RealtimeGrant) -> None:
    """Return the calling thread to SCHED_OTHER and unlock memory (end of a run, tests)."""
    if grant.sched_fifo:
        try:
            # Keeping SCHED_RESET_ON_FORK: clearing it would need CAP_SYS_NICE, and the call would fail.
            os.sched_setscheduler(0, os.SCHED_OTHER | SCHED_RESET_ON_FORK, os.sched_param(0))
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
