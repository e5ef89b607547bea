"""cablebot-viewer.service: the Foxglove gateway's unit, written by `cablebot service install --foxglove`.

The controller's unit keeps its sandbox without IP; the gateway gets a unit of its own with IP and
nothing else (no CAN, no real time, the rest of the controller's hardening). As in
tests/test_service_unit.py: `systemd-analyze verify` checks both installed units, `systemd-analyze
security --offline=true --root=DIR` rates each <= 2.0, and the viewer unit without its hardening
rates far above (so the check can fail).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from controller.cli import main
from test_service_unit import CABLEBOT, HARDENING, _exposure, _install, _unit, _verify

ROOT = Path(__file__).resolve().parents[1]
SECURITY = shutil.which("systemd-analyze")
UNITS = Path("etc") / "systemd" / "system"

# The viewer unit's sandbox settings (each with a comment saying why, as the controller's).
VIEWER_HARDENING = tuple(k for k in HARDENING if k not in (
    "StateDirectory", "StateDirectoryMode", "CacheDirectory", "RuntimeDirectory", "RuntimeDirectoryMode",
    "LimitMEMLOCK", "CPUSchedulingResetOnFork")) + (
    "PrivateUsers", "ProcSubset", "IPAddressAllow", "SocketBindAllow", "SocketBindDeny", "DevicePolicy",
    "KeyringMode", "Nice")
# Kept exactly as the controller's unit has them.
SAME_AS_CONTROLLER = ("User", "Group", "CapabilityBoundingSet", "AmbientCapabilities", "NoNewPrivileges",
                      "RestrictSUIDSGID", "RestrictNamespaces", "LockPersonality", "RemoveIPC", "ProtectSystem",
                      "ProtectHome", "PrivateTmp", "PrivateMounts", "PrivateDevices", "ProtectKernelTunables",
                      "ProtectKernelModules", "ProtectKernelLogs", "ProtectControlGroups", "ProtectClock",
                      "ProtectHostname", "ProtectProc", "IPAddressDeny", "SystemCallArchitectures",
                      "SystemCallErrorNumber")


def _install_viewer(tmp_path: Path, *extra: str) -> tuple[Path, Path]:
    main_unit = _install(tmp_path, "--foxglove", *extra)
    return main_unit, main_unit.with_name("cablebot-viewer.service")


def test_install_foxglove_writes_the_viewer_unit_and_leaves_the_controller_s_sandbox(tmp_path, capsys):
    plain = _install(tmp_path / "plain").read_text()
    assert not (tmp_path / "plain" / UNITS / "cablebot-viewer.service").exists()   # off by default
    main_path, viewer_path = _install_viewer(tmp_path / "fx", "8765", "--user", "cablebot")
    assert f"write {viewer_path}" in capsys.readouterr().out
    # the controller's unit is the one without --foxglove: still no IP at all
    assert main_path.read_text() == plain
    ctl = _unit(plain)["Service"]
    assert set(ctl["RestrictAddressFamilies"].split()) == {"AF_CAN", "AF_NETLINK", "AF_UNIX"}
    assert ctl["IPAddressDeny"] == "any" and not ctl.all("IPAddressAllow")

    text = viewer_path.read_text()
    assert not re.search(r"@[A-Z_]+@", text)   # every template field filled in
    unit = _unit(text)
    u, svc = unit["Unit"], unit["Service"]
    assert u["PartOf"] == "cablebot.service" and "cablebot.service" in u["After"].split()
    assert unit["Install"]["WantedBy"] == "cablebot.service"
    # the gateway, with the controller's socket and robot description, on loopback
    python = CABLEBOT.read_text().splitlines()[0][2:].split()[0]
    assert svc["ExecStart"] == (f"{python} -m controller.viewer --socket /run/cablebot/control.sock "
                                "--listen 127.0.0.1:8765 --robot /etc/cablebot/robot.toml")
    # IP for this process only, loopback only, and its one port
    assert set(svc["RestrictAddressFamilies"].split()) == {"AF_UNIX", "AF_INET", "AF_INET6"}
    assert svc["IPAddressDeny"] == "any" and svc["IPAddressAllow"] == "localhost"
    assert svc["SocketBindAllow"] == "tcp:8765" and svc["SocketBindDeny"] == "any"
    # no real time, no CAN device, nothing writable
    assert svc["RestrictRealtime"] == "yes" and svc["LimitRTPRIO"] == "0"
    assert not svc.all("CPUSchedulingPolicy") and not svc.all("CPUAffinity")
    assert svc["MemoryDenyWriteExecute"] == "yes"
    for key in ("StateDirectory", "RuntimeDirectory", "CacheDirectory", "BindsTo"):
        assert not svc.all(key), key   # (a RuntimeDirectory= here would remove the controller's socket dir)
    # the rest of the controller's hardening, as it has it
    for key in SAME_AS_CONTROLLER:
        assert svc[key] == ctl[key], key
    assert svc.all("SystemCallFilter")[0] == ctl.all("SystemCallFilter")[0] == "@system-service"


def test_every_viewer_hardening_setting_has_a_comment_saying_why(tmp_path):
    _, viewer_path = _install_viewer(tmp_path, "8765")
    lines = viewer_path.read_text().splitlines()
    seen = set()
    for i, line in enumerate(lines):
        key = line.partition("=")[0]
        if key in VIEWER_HARDENING:
            seen.add(key)
            assert lines[i - 1].startswith("# ") and len(lines[i - 1]) > 10, f"{line}: no comment above it"
    assert seen == set(VIEWER_HARDENING)


def test_a_host_off_loopback_needs_the_viewers_network(tmp_path, capsys):
    args = ["service", "install", "--root", str(tmp_path), "--exec", str(CABLEBOT)]
    assert main([*args, "--foxglove", "0.0.0.0:8765"]) == 2
    assert "--foxglove-allow" in capsys.readouterr().err
    assert not (tmp_path / "etc").exists()
    assert main([*args, "--foxglove", "0.0.0.0:8765", "--foxglove-allow", "192.168.10.0/24",
                 "--foxglove-allow", "fd00::/8", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    svc = _unit(Path(out["viewer_unit"]).read_text())["Service"]
    assert svc["IPAddressAllow"].split() == ["localhost", "192.168.10.0/24", "fd00::/8"]
    assert "--listen 0.0.0.0:8765 " in svc["ExecStart"]
    assert "systemctl enable --now cablebot.service cablebot-viewer.service" in out["next"]
    _, v6 = _install_viewer(tmp_path / "v6", "[::1]:9000")
    svc = _unit(v6.read_text())["Service"]
    assert svc["IPAddressAllow"] == "localhost" and "--listen [::1]:9000 " in svc["ExecStart"]


@pytest.mark.parametrize("extra, flag", [(["--foxglove", "abc"], "--foxglove"),
                                         (["--foxglove", "127.0.0.1:0"], "--foxglove"),
                                         (["--foxglove", "8765", "--foxglove-allow", "10.0.0.0/99"], "--foxglove-allow"),
                                         (["--foxglove-allow", "10.0.0.0/8"], "--foxglove-allow")])
def test_bad_viewer_values_exit_2_naming_the_flag(tmp_path, capsys, extra, flag):
    assert main(["service", "install", "--root", str(tmp_path), "--exec", str(CABLEBOT), *extra]) == 2
    err = capsys.readouterr().err
    assert flag in err and "Traceback" not in err
    assert not (tmp_path / "etc").exists()


def test_the_unit_s_exec_start_starts_the_gateway(tmp_path):
    """ExecStart= as the unit has it (paths moved under tmp_path): the gateway takes its arguments."""
    _, viewer_path = _install_viewer(tmp_path, "8765")
    argv = _unit(viewer_path.read_text())["Service"]["ExecStart"].split()
    argv = [a.replace("/etc/cablebot", str(tmp_path / "etc" / "cablebot")).replace("/run/cablebot", str(tmp_path))
            for a in argv]
    argv[argv.index("--listen") + 1] = "127.0.0.1:0"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(iter(p.stderr.readline, "")), daemon=True)
        reader.start()
        t_end = time.monotonic() + 60
        while not any("listening on ws://127.0.0.1:" in l for l in lines):
            assert p.poll() is None and time.monotonic() < t_end, "".join(lines)
            time.sleep(0.1)
        assert any(str(tmp_path / "control.sock") in l for l in lines)
    finally:
        p.terminate()
        assert p.wait(10) == 0


@pytest.mark.skipif(SECURITY is None, reason="systemd-analyze not installed (Debian: apt-get install systemd)")
def test_both_units_pass_systemd_analyze_verify(tmp_path):
    main_path, viewer_path = _install_viewer(tmp_path, "8765")
    for path in (main_path, viewer_path):
        proc = _verify(path)
        problems = [l for l in (proc.stdout + proc.stderr).splitlines() if path.name in l]
        assert proc.returncode == 0 and not problems, proc.stdout + proc.stderr


@pytest.mark.skipif(SECURITY is None, reason="systemd-analyze not installed (Debian: apt-get install systemd)")
def test_systemd_analyze_security_rates_each_unit_ok(tmp_path):
    _install_viewer(tmp_path, "8765")
    assert _exposure(tmp_path, "cablebot.service") <= 2.0
    assert _exposure(tmp_path, "cablebot-viewer.service") <= 2.0


@pytest.mark.skipif(SECURITY is None, reason="systemd-analyze not installed (Debian: apt-get install systemd)")
@pytest.mark.parametrize("removed", ["all", "RestrictAddressFamilies", "IPAddressDeny", "PrivateUsers",
                                     "RestrictRealtime"])
def test_the_viewer_security_check_fails_without_its_hardening(tmp_path, removed):
    _, viewer_path = _install_viewer(tmp_path, "8765")
    hardened = viewer_path.read_text()
    score = _exposure(tmp_path, "cablebot-viewer.service")
    keys = VIEWER_HARDENING if removed == "all" else (removed,)
    viewer_path.write_text("\n".join(l for l in hardened.splitlines() if l.partition("=")[0] not in keys) + "\n")
    worse = _exposure(tmp_path, "cablebot-viewer.service")
    assert worse > 9.0 if removed == "all" else worse > score

