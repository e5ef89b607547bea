"""The systemd unit of the controller and `cablebot service install`.

`systemd-analyze verify` (Debian's systemd package) checks the installed unit. It needs the
executables the unit names to exist, so the unit verified is the one `service install` writes for
this environment's `cablebot`. The verify test skips, saying why, only when systemd-analyze is absent.
"""

from __future__ import annotations

import configparser
import json
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from controller.cli import main
from controller.commands.service import device_unit, render_unit
from protocol.robot import load_robot

CABLEBOT = Path(sys.executable).parent / "cablebot"


def _install(tmp_path: Path, *extra: str) -> Path:
    assert main(["service", "install", "--root", str(tmp_path), "--exec", str(CABLEBOT), *extra]) == 0
    return tmp_path / "etc" / "systemd" / "system" / "cablebot.service"


def _unit(text: str) -> configparser.ConfigParser:
    # systemd allows repeated keys; none are repeated in this unit, so a strict parser is a check too.
    cp = configparser.ConfigParser(interpolation=None, strict=True)
    cp.optionxform = str
    cp.read_string(text)
    return cp


def test_install_writes_unit_and_robot_description(tmp_path, capsys):
    unit_path = _install(tmp_path)
    out = capsys.readouterr().out
    robot_path = tmp_path / "etc" / "cablebot" / "robot.toml"
    assert f"write {unit_path}" in out and f"write {robot_path}" in out
    unit = _unit(unit_path.read_text())
    svc = unit["Service"]
    # The controller runs from its system locations with the installed robot description.
    assert svc["ExecStart"].startswith(f"{CABLEBOT} run --robot /etc/cablebot/robot.toml --interface socketcan --channel can0")
    assert svc["ExecStartPre"].startswith(f"{CABLEBOT} check --robot /etc/cablebot/robot.toml --interface socketcan --channel can0")
    # Restart only after a clean exit (a controlled stop); SIGTERM is the controlled stop.
    assert svc["Restart"] == "on-success"
    # 130 is `cablebot run`'s status after a handled SIGTERM/SIGINT (a controlled stop); nothing else.
    assert svc["SuccessExitStatus"] == "130"
    assert svc["KillSignal"] == "SIGTERM"
    assert int(svc["TimeoutStopSec"]) > 0
    assert svc["CPUSchedulingPolicy"] == "fifo" and 1 <= int(svc["CPUSchedulingPriority"]) <= 99
    assert svc["LimitMEMLOCK"] == "infinity" and int(svc["LimitRTPRIO"]) >= int(svc["CPUSchedulingPriority"])
    assert svc["CPUAffinity"] == "1" and "--cpu 1 " in svc["ExecStart"]
    assert "--trajectory thesis --duration 3600" in svc["ExecStart"]
    assert unit["Unit"]["BindsTo"] == "sys-subsystem-net-devices-can0.device"
    assert "sys-subsystem-net-devices-can0.device" in unit["Unit"]["After"].split()
    assert not re.search(r"@[A-Z_]+@", unit_path.read_text())  # every template field filled in
    # The installed robot description is a valid one for real drives.
    robot = load_robot(robot_path)
    assert robot.node_ids == [1, 2, 3, 4]


def test_install_keeps_an_edited_robot_description_unless_forced(tmp_path, capsys):
    _install(tmp_path)
    robot_path = tmp_path / "etc" / "cablebot" / "robot.toml"
    edited = robot_path.read_text().replace("radius_m = 0.25", "radius_m = 0.31")
    robot_path.write_text(edited)
    _install(tmp_path)
    assert "keep" in capsys.readouterr().out
    assert tomllib.loads(robot_path.read_text())["drum"]["radius_m"] == 0.31
    _install(tmp_path, "--force")
    assert tomllib.loads(robot_path.read_text())["drum"]["radius_m"] == 0.25


def test_dry_run_writes_nothing_and_prefix_moves_both_files(tmp_path, capsys):
    assert main(["service", "install", "--root", str(tmp_path), "--exec", str(CABLEBOT), "--prefix", "/usr/local/etc",
                 "--channel", "can1", "--rate", "100", "--dry-run", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["dry_run"] is True
    assert out["unit"] == str(tmp_path / "usr/local/etc/systemd/system/cablebot.service")
    assert out["robot"] == str(tmp_path / "usr/local/etc/cablebot/robot.toml")
    assert not any(tmp_path.iterdir())
    text = render_unit(str(CABLEBOT), channel="can1", rate_hz=100, confdir="/usr/local/etc/cablebot")
    assert "--robot /usr/local/etc/cablebot/robot.toml --interface socketcan --channel can1 --rate 100" in text
    assert "BindsTo=sys-subsystem-net-devices-can1.device" in text


def test_device_unit_escapes_like_systemd_escape():
    assert device_unit("can0") == "sys-subsystem-net-devices-can0.device"
    assert device_unit("can-left") == "sys-subsystem-net-devices-can\\x2dleft.device"
    escape = shutil.which("systemd-escape")
    if escape:
        want = subprocess.run([escape, "--path", "--suffix=device", "/sys/subsystem/net/devices/can-left"],
                              capture_output=True, text=True, check=True).stdout.strip()
        assert device_unit("can-left") == want


def test_bad_input_exits_2(tmp_path, capsys):
    assert main(["service", "install", "--root", str(tmp_path), "--exec", "cablebot"]) == 2
    assert "absolute path" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 1\n")
    assert main(["service", "install", "--root", str(tmp_path), "--exec", str(CABLEBOT), "--robot", str(bad)]) == 2
    assert main(["service", "install", "--root", str(tmp_path), "--exec", str(CABLEBOT), "--set", "drum.radius_m=1"]) == 2
    assert not (tmp_path / "etc").exists()


def _verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([shutil.which("systemd-analyze"), "verify", str(path)], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze not installed (Debian: apt-get install systemd); the unit is not verified")
def test_unit_passes_systemd_analyze_verify(tmp_path):
    assert CABLEBOT.is_file(), f"{CABLEBOT} missing: install cablebot into this environment (pip install -e .)"
    unit_path = _install(tmp_path)
    proc = _verify(unit_path)
    # verify exits 0 even for unknown keys and unparsable values: it only warns about them, so any
    # message naming the unit counts as a failure too.
    problems = [line for line in (proc.stdout + proc.stderr).splitlines() if "cablebot.service" in line]
    assert proc.returncode == 0 and not problems, proc.stdout + proc.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze not installed (Debian: apt-get install systemd)")
def test_systemd_analyze_verify_catches_a_broken_unit(tmp_path):
    """The verify test above can fail: the same check on a unit with a bad value and a missing binary."""
    unit_path = _install(tmp_path)
    text = unit_path.read_text().replace("Restart=on-success", "Restart=sometimes")
    unit_path.write_text(text)
    proc = _verify(unit_path)
    assert "restart" in (proc.stdout + proc.stderr).lower()
    unit_path.write_text(text.replace(str(CABLEBOT), str(tmp_path / "no-such-cablebot")))
    assert _verify(unit_path).returncode != 0
