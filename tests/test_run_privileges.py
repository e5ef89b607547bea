"""`cablebot run` and `cablebot check` with the privileges of the service, not root's.

The service (controller/deploy/cablebot.service) runs as a system user with no capability and gets
SCHED_FIFO and mlockall from LimitRTPRIO= / LimitMEMLOCK=. These tests run the real commands in a
child whose privileges are cut with util-linux's ``setpriv`` and ``prlimit``:

* the uid stays 0, because the interpreter of our machines lives under /root (mode 0700), which no
  other uid can enter; ``--securebits=+noroot,+noroot_locked`` takes away what uid 0 alone would
  otherwise get at execve (the full permitted set), so that the capability sets hold exactly what the
  bounding and ambient sets say, as for a non-root ``User=`` with ``AmbientCapabilities=``;
* RLIMIT_RTPRIO is 0 and RLIMIT_MEMLOCK 64 KiB unless a test grants them: with root's usual unlimited
  memlock limit mlockall would succeed without CAP_IPC_LOCK, and the no-capability case would prove
  nothing.

Paced runs (not --lockstep) on the embedded rig: SCHED_FIFO is asked for where it matters. Each test
checks run.json's ``realtime``: what was granted, what was refused, and by which privilege.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from controller.loop.realtime import CAP_IPC_LOCK, CAP_SYS_NICE, LOOP_PRIORITY

SETPRIV, PRLIMIT, CHRT = shutil.which("setpriv"), shutil.which("prlimit"), shutil.which("chrt")
LOW_MEMLOCK = 65536   # bytes: far below the controller's mappings, so only CAP_IPC_LOCK can lock them
CAP_SYS_RESOURCE = 24   # linux/capability.h: raises hard rlimits (prlimit above the hard limit)


def _cap_eff() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("CapEff:"):
            return int(line.split()[1], 16)
    return 0


def _why_not() -> str | None:
    if SETPRIV is None or PRLIMIT is None:
        return "setpriv/prlimit not installed (Debian: apt-get install util-linux)"
    if os.geteuid() != 0:
        return "needs root: only root holds the capabilities to hand on and may drop its bounding set"
    eff = _cap_eff()
    if not (eff >> CAP_SYS_NICE & 1 and eff >> CAP_IPC_LOCK & 1):
        return "this process lacks CAP_SYS_NICE or CAP_IPC_LOCK itself (a restricted container)"
    return None


pytestmark = pytest.mark.skipif(_why_not() is not None, reason=_why_not() or "")


def _drop(caps: list[str], rtprio: str = "0", memlock: str = str(LOW_MEMLOCK)) -> list[str]:
    """prlimit + setpriv prefix: capability sets of exactly ``caps`` (names like "sys_nice"), the two limits."""
    capset = ",".join(["-all", *(f"+{c}" for c in caps)])
    return [PRLIMIT, f"--rtprio={rtprio}", f"--memlock={memlock}", "--",
            SETPRIV, "--securebits=+noroot,+noroot_locked", f"--bounding-set={capset}", f"--inh-caps={capset}",
            f"--ambient-caps={capset}", "--"]


def _run(prefix: list[str], tmp_path: Path) -> tuple[subprocess.CompletedProcess, dict]:
    """`cablebot run --duration 2` (paced) under ``prefix``; its completed process and run.json.

    A paced run on a shared VM can end in a supervision fault when the whole process is stalled for
    longer than the drives' time-outs (docs/figures.md: the paced runs' overruns). Such a run (exit 1 or 3 with a
    run folder) is tried once more; anything else, or a second fault, fails with both outputs.
    """
    tries = []
    for attempt in ("r", "r2"):
        # --plant static: these runs are about the real-time privileges; the dynamic plant's MoorDyn steps
        # (the CLI's default) on the same pinned CPU add load that a shared VM turns into TPDO timeouts.
        cmd = [*prefix, sys.executable, "-m", "controller", "run", "--duration", "2", "--no-report", "--cpu", "0",
               "--plant", "static", "--log-dir", str(tmp_path), "--run-id", attempt]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=dict(os.environ))
        run_json = tmp_path / attempt / "run.json"
        run = json.loads(run_json.read_text()) if run_json.is_file() else None
        if proc.returncode == 0 and run is not None:
            return proc, run
        tries.append(f"exit {proc.returncode}, stop {((run or {}).get('summary') or {}).get('stop_reason')}:\n"
                     f"{proc.stdout[-1500:]}{proc.stderr[-1500:]}")
        if proc.returncode not in (1, 3) or run is None:  # (1: a drive fault; 3: a safety one, e.g. a TPDO time-out)
            break
    pytest.fail("\n---\n".join(tries))


@pytest.mark.slow
@pytest.mark.paced
def test_run_with_only_cap_sys_nice_and_cap_ipc_lock_gets_sched_fifo_and_mlockall(tmp_path):
    proc, run = _run(_drop(["sys_nice", "ipc_lock"]), tmp_path)
    assert "stop: finished" in proc.stdout and run["summary"]["stop_reason"] == "finished"
    rt = run["realtime"]
    priv = rt["privileges"]
    # The child really held those two and nothing else, with limits that grant nothing by themselves.
    assert int(priv["capeff"], 16) == int(priv["capbnd"], 16) == (1 << CAP_SYS_NICE) | (1 << CAP_IPC_LOCK)
    assert priv["rlimit_rtprio"][0] == 0 and priv["rlimit_memlock"][0] == LOW_MEMLOCK
    assert rt["sched_fifo"] and rt["priority"] == LOOP_PRIORITY and rt["mlockall"] and rt["affinity"] == [0]
    assert rt["refused"] == [] and rt["granted_by"] == {"SCHED_FIFO": "CAP_SYS_NICE", "mlockall": "CAP_IPC_LOCK"}
    assert "not granted" not in proc.stderr


@pytest.mark.slow
@pytest.mark.paced
def test_run_with_no_capability_finishes_and_says_what_was_refused(tmp_path):
    proc, run = _run(_drop([]), tmp_path)
    assert "stop: finished" in proc.stdout and run["summary"]["stop_reason"] == "finished"
    rt = run["realtime"]
    assert int(rt["privileges"]["capeff"], 16) == 0 and int(rt["privileges"]["capbnd"], 16) == 0
    assert not rt["sched_fifo"] and not rt["mlockall"]
    assert rt["refused"] == ["SCHED_FIFO", "mlockall"] and rt["granted_by"] == {}
    # Affinity of its own threads needs no privilege.
    assert rt["affinity"] == [0]
    fifo, lock = rt["notes"][:2]
    assert "no CAP_SYS_NICE and RLIMIT_RTPRIO is 0" in fifo and "LimitRTPRIO=50" in fifo
    assert f"no CAP_IPC_LOCK and RLIMIT_MEMLOCK {LOW_MEMLOCK} B" in lock and "LimitMEMLOCK=infinity" in lock
    # Said once on stderr, before the cycles (not per cycle).
    assert proc.stderr.count("real time: not granted") == 1


def _can_raise(limit: int, value: int) -> bool:
    soft, hard = resource.getrlimit(limit)
    return hard == resource.RLIM_INFINITY or (value != resource.RLIM_INFINITY and hard >= value)


@pytest.mark.skipif(CHRT is None, reason="chrt not installed (Debian: apt-get install util-linux)")
@pytest.mark.skipif(not (_can_raise(resource.RLIMIT_RTPRIO, LOOP_PRIORITY)
                         and _can_raise(resource.RLIMIT_MEMLOCK, resource.RLIM_INFINITY))
                    and not (_cap_eff() >> CAP_SYS_RESOURCE & 1),
                    reason="the hard RLIMIT_RTPRIO/RLIMIT_MEMLOCK are low here and CAP_SYS_RESOURCE is missing "
                           "(a container): the unit's LimitRTPRIO=/LimitMEMLOCK= cannot be reproduced")
@pytest.mark.slow
@pytest.mark.paced
def test_run_as_the_unit_starts_it_no_capability_and_the_two_rlimits(tmp_path):
    """As systemd starts the service: SCHED_FIFO 40 with reset-on-fork, LimitRTPRIO=50,
    LimitMEMLOCK=infinity, no capability. The loop raises itself to 50 and locks its memory."""
    prefix = [CHRT, "--fifo", "--reset-on-fork", "40", *_drop([], rtprio=str(LOOP_PRIORITY), memlock="unlimited")]
    proc, run = _run(prefix, tmp_path)
    assert "stop: finished" in proc.stdout
    rt = run["realtime"]
    assert int(rt["privileges"]["capeff"], 16) == 0
    assert rt["sched_fifo"] and rt["priority"] == LOOP_PRIORITY and rt["mlockall"] and rt["refused"] == []
    assert rt["granted_by"] == {"SCHED_FIFO": f"RLIMIT_RTPRIO {LOOP_PRIORITY}", "mlockall": "RLIMIT_MEMLOCK unlimited"}


def test_preflight_queries_the_interface_over_netlink_without_privileges(tmp_path):
    """`cablebot check` with no capability: iproute2's netlink dump of a link works (here the loopback,
    which it then refuses as not CAN), and the real-time rows name the privilege that was missing."""
    if shutil.which("ip") is None:
        pytest.skip("ip (iproute2) not installed")
    cmd = [*_drop([]), sys.executable, "-m", "controller", "check", "--interface", "socketcan", "--channel", "lo",
           "--cpus", "0", "--json"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=dict(os.environ))
    assert proc.returncode == 3, proc.stderr      # lo is not a CAN interface: a failed check, not a crash
    rows = {r["name"]: r for r in json.loads(proc.stdout)["rows"]}
    assert rows["interface"]["status"] == "PASS" and "lo exists" in rows["interface"]["detail"]
    assert rows["interface up"]["status"] == "PASS"
    assert "no CAP_SYS_NICE and RLIMIT_RTPRIO is 0" in rows["SCHED_FIFO"]["detail"]
    assert "no CAP_IPC_LOCK" in rows["mlockall"]["detail"]
    assert rows["CPU affinity"]["status"] == "PASS"


def test_ip_link_show_works_for_an_unprivileged_uid():
    """The same netlink query as another uid (`ip` is a system binary any user can run)."""
    ip = shutil.which("ip")
    if ip is None:
        pytest.skip("ip (iproute2) not installed")
    proc = subprocess.run([SETPRIV, "--reuid=65534", "--regid=65534", "--clear-groups", "--bounding-set=-all",
                           "--inh-caps=-all", ip, "-details", "-statistics", "-json", "link", "show", "dev", "lo"],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)[0]["ifname"] == "lo"
