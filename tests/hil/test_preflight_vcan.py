"""`cablebot check` on a real SocketCAN vcan0 against the emulator in another process.

What the in-process tests cannot show: iproute2's JSON for a real vcan link, and SDO, NMT and
heartbeats through the kernel between two processes. (A missing drive and a wrong mapping are
tested in-process, tests/test_preflight.py; under the VM's software emulation one check with the
emulator takes minutes, so this suite runs only the passing case.)
"""

from __future__ import annotations

import json
import subprocess
import time

from hil_support import CHANNEL, SLOW, cablebot_exe, receivers, start_emulator


def _emulator(out_dir, extra=()):
    """The emulator, once its socket is bound (frames sent after that are queued for it)."""
    before = receivers()
    proc = start_emulator(out_dir, list(extra))
    deadline = time.monotonic() + 30 * SLOW
    while receivers() <= before:
        assert proc.popen.poll() is None and time.monotonic() < deadline, proc.describe()
        time.sleep(0.05)
    return proc


def _check(*extra: str) -> tuple[int, dict]:
    proc = subprocess.run([cablebot_exe(), "check", "--interface", "socketcan", "--channel", CHANNEL,
                           "--timeout", f"{1.0 * SLOW:g}", "--json", *extra],
                          capture_output=True, text=True, timeout=120 * SLOW)
    return proc.returncode, json.loads(proc.stdout)


def test_check_passes_on_vcan0_with_the_emulator(vcan0, tmp_path):
    emulator = _emulator(tmp_path / "emulator")
    try:
        code, out = _check()
    finally:
        emulator.stop()
    rows = {r["name"]: r for r in out["rows"]}
    assert code == 0 and out["ok"], out["failures"]
    assert rows["interface up"]["status"] == "PASS"
    assert "vcan" in rows["bitrate"]["detail"]
    # the master writes the PDOs itself: the preflight reports what it will write and what the drive has
    assert all(rows[f"drive {i} (node {i}) PDO mapping"]["status"] == "INFO"
               and rows[f"drive {i} (node {i}) PDO mapping"]["detail"].endswith("the drive has it already")
               for i in (1, 2, 3, 4))

