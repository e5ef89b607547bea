"""`cablebot check` on vcan0 with the service's privileges: no capability, the unit's two rlimits.

As systemd starts controller/deploy/cablebot.service (as its user): SCHED_FIFO 40 with reset-on-fork,
LimitRTPRIO=50, LimitMEMLOCK=infinity, empty capability sets. The uid stays 0 (the interpreter of our
machines lives under /root, which no other uid can enter); ``--securebits=+noroot,+noroot_locked`` takes
away what uid 0 alone would get at execve, so that the sets are empty as for a non-root ``User=``.
What the in-process tests cannot show: the preflight's netlink query of a real SocketCAN link, its
NMT reset communication and SDO reads on raw CAN sockets, and its real-time probe granted by the
rlimits (the development machine's container may not raise them), all without a capability.
"""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import time

import pytest

from hil_support import CHANNEL, SLOW, cablebot_exe, receivers, start_emulator


def _unit_like() -> list[str]:
    tools = {t: shutil.which(t) for t in ("chrt", "prlimit", "setpriv")}
    missing = [t for t, p in tools.items() if p is None]
    if missing:
        pytest.fail(f"{', '.join(missing)} missing (Debian: util-linux)")
    return [tools["chrt"], "--fifo", "--reset-on-fork", "40",
            tools["prlimit"], "--rtprio=50", "--memlock=unlimited", "--",
            tools["setpriv"], "--securebits=+noroot,+noroot_locked", "--bounding-set=-all", "--inh-caps=-all",
            "--ambient-caps=-all", "--"]


def _wait_until_the_drives_answer(nodes=(1, 2, 3, 4)) -> None:
    """One SDO read of 0x1018:01 per drive, retried until it answers: a just-started emulator in a cold
    guest (software emulation) can miss the preflight's 0.3 s SDO time-outs, which says nothing about
    privileges (seen in 2 of 3 first checks after boot, with and without SCHED_FIFO)."""
    import canopen

    network = canopen.Network()
    network.connect(interface="socketcan", channel=CHANNEL)
    try:
        deadline = time.monotonic() + 60 * SLOW
        for nid in nodes:
            node = network.add_node(nid, canopen.ObjectDictionary())
            node.sdo.RESPONSE_TIMEOUT = 1.0 * SLOW
            while True:
                try:
                    node.sdo.upload(0x1018, 1)
                    break
                except (canopen.SdoCommunicationError, canopen.SdoAbortedError):
                    assert time.monotonic() < deadline, f"node {nid} never answered SDO"
    finally:
        network.disconnect()


def test_check_passes_on_vcan0_without_capabilities(vcan0, tmp_path):
    if resource.getrlimit(resource.RLIMIT_RTPRIO)[1] < 50:
        # prlimit must be able to raise the hard limits: root with CAP_SYS_RESOURCE (the guest's root).
        probe = subprocess.run([shutil.which("prlimit") or "prlimit", "--rtprio=50", "--", "true"],
                               capture_output=True, text=True)
        if probe.returncode != 0:
            pytest.skip(f"cannot raise RLIMIT_RTPRIO here: {probe.stderr.strip()}")
    before = receivers()
    emulator = start_emulator(tmp_path / "emulator")
    try:
        deadline = time.monotonic() + 30 * SLOW
        while receivers() <= before:
            assert emulator.popen.poll() is None and time.monotonic() < deadline, emulator.describe()
            time.sleep(0.05)
        _wait_until_the_drives_answer()
        proc = subprocess.run([*_unit_like(), cablebot_exe(), "check", "--interface", "socketcan", "--channel", CHANNEL,
                               "--timeout", f"{1.0 * SLOW:g}", "--cpus", "0", "--json"],
                              capture_output=True, text=True, timeout=120 * SLOW)
    finally:
        emulator.stop()
    out = json.loads(proc.stdout)
    rows = {r["name"]: r for r in out["rows"]}
    failed = {name: r["detail"] for name, r in rows.items() if r["status"] == "FAIL"}
    assert proc.returncode == 0 and out["ok"], (failed, proc.stderr[-2000:])
    assert rows["interface up"]["status"] == "PASS"                      # netlink, unprivileged
    for i in (1, 2, 3, 4):                                               # NMT + SDO on raw CAN, unprivileged
        assert rows[f"drive {i} (node {i})"]["status"] == "PASS"
        # (the master writes the PDOs itself: the preflight reports what it will write and what the drive has)
        row = rows[f"drive {i} (node {i}) PDO mapping"]
        assert row["status"] == "INFO" and row["detail"].endswith("the drive has it already"), row
    # The probe (a child: SCHED_OTHER after reset-on-fork) gets real time from the rlimits alone.
    assert rows["SCHED_FIFO"]["detail"] == "granted, priority 50 (by RLIMIT_RTPRIO 50)"
    assert rows["mlockall"]["detail"] == "granted (MCL_CURRENT | MCL_FUTURE) (by RLIMIT_MEMLOCK unlimited)"
    assert rows["CPU affinity"]["status"] == "PASS"
