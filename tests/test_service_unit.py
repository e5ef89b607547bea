"""The systemd unit of the controller and `cablebot service install`.

`systemd-analyze verify` (Debian's systemd package) checks the installed unit. It needs the
executables the unit names to exist, so the unit verified is the one `service install` writes for
this environment's `cablebot`. `systemd-analyze security --offline=true --root=DIR` rates the
installed unit's exposure (0 = locked down, 10 = unsafe); the hardened unit must stay <= 2.0 and the
same unit with its hardening removed rates far above (so the check can fail). The systemd tests skip,
saying why, only when systemd-analyze (or systemd-sysusers) is absent.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from controller.cli import main
from controller.commands.service import (LOG_DIR, STATE_DIR, create_user, device_unit, interpreter_of, lookup_user,
                                         own_state_dirs, reachability_problems, render_unit, unreachable_reason)
from protocol.robot import load_robot

CABLEBOT = Path(sys.executable).parent / "cablebot"


def _install(tmp_path: Path, *extra: str) -> Path:
    assert main(["service", "install", "--root", str(tmp_path), "--exec", str(CABLEBOT), *extra]) == 0
    return tmp_path / "etc" / "systemd" / "system" / "cablebot.service"


class _Section(dict):
    """KEY -> list of values in order (systemd accumulates repeated keys); ``s[KEY]`` is the only value."""

    def __getitem__(self, key: str) -> str:
        values = dict.__getitem__(self, key)
        assert len(values) == 1, f"{key}= appears {len(values)} times"
        return values[0]

    def all(self, key: str) -> list[str]:
        return dict.get(self, key, [])


def _unit(text: str) -> dict[str, _Section]:
    sections: dict[str, _Section] = {}
    current = None
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), _Section())
            continue
        key, sep, value = line.partition("=")
        assert sep and current is not None, f"not KEY=VALUE inside a section: {line!r}"
        dict.setdefault(current, key, []).append(value)
    return sections


def test_install_writes_unit_and_robot_description(tmp_path, capsys):
    unit_path = _install(tmp_path)
    out = capsys.readouterr().out
    robot_path = tmp_path / "etc" / "cablebot" / "robot.toml"
    sysusers_path = tmp_path / "etc" / "sysusers.d" / "cablebot.conf"
    assert f"write {unit_path}" in out and f"write {robot_path}" in out and f"write {sysusers_path}" in out
    # Staging creates no user on this machine and says who will.
    assert "stage user cablebot  (not created on this machine: systemd-sysusers creates it at boot" in out
    unit = _unit(unit_path.read_text())
    svc = unit["Service"]
    # The controller runs from its system locations with the installed robot description.
    assert svc["ExecStart"].startswith(f"{CABLEBOT} serve --robot /etc/cablebot/robot.toml --interface socketcan --channel can0")
    assert svc["ExecStartPre"].startswith(f"{CABLEBOT} check --robot /etc/cablebot/robot.toml --interface socketcan --channel can0")
    # The service notifies READY=1 and pings the watchdog from the loop's health (controller/service/notify.py).
    assert svc["Type"] == "notify" and svc["NotifyAccess"] == "main" and 1 <= int(svc["WatchdogSec"]) <= 30
    # Restarted after a failure (exit 1, a crash, the watchdog); a controlled stop (SIGTERM) exits 0 and stays down.
    assert svc["Restart"] == "on-failure"
    assert "SuccessExitStatus" not in svc
    # The control socket under the runtime directory, for the operators of group cablebot.
    assert svc["RuntimeDirectory"] == "cablebot" and svc["RuntimeDirectoryMode"] == "0750"
    assert svc["Group"] == "cablebot"
    assert svc["KillSignal"] == "SIGTERM"
    assert int(svc["TimeoutStopSec"]) > 0
    assert svc["CPUSchedulingPolicy"] == "fifo" and 1 <= int(svc["CPUSchedulingPriority"]) <= 99
    # The loop raises itself to 50 without a capability: the rtprio limit must allow that.
    assert svc["LimitMEMLOCK"] == "infinity" and int(svc["LimitRTPRIO"]) >= max(50, int(svc["CPUSchedulingPriority"]))
    assert svc["CPUAffinity"] == "1" and "--cpu 1 " in svc["ExecStart"]
    assert "--trajectory" not in svc["ExecStart"] and "--duration" not in svc["ExecStart"]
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
    assert out["sysusers"] == str(tmp_path / "usr/local/etc/sysusers.d/cablebot.conf")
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
    text = unit_path.read_text().replace("Restart=on-failure", "Restart=sometimes")
    unit_path.write_text(text)
    proc = _verify(unit_path)
    assert "restart" in (proc.stdout + proc.stderr).lower()
    unit_path.write_text(text.replace(str(CABLEBOT), str(tmp_path / "no-such-cablebot")))
    assert _verify(unit_path).returncode != 0


# ----------------------------------------------------------------------------- least privilege

def test_unit_runs_as_the_service_user_with_no_capability(tmp_path):
    unit = _unit(_install(tmp_path, "--user", "winch").read_text())
    svc = unit["Service"]
    assert svc["User"] == "winch" and svc["Group"] == "winch"
    # No capability at all: SCHED_FIFO and mlockall come from the two rlimits instead.
    assert svc["CapabilityBoundingSet"] == "" and svc["AmbientCapabilities"] == ""
    assert svc["NoNewPrivileges"] == "yes" and svc["RestrictRealtime"] == "no"
    # CAN sockets for the drives, netlink for the preflight's `ip link show`, AF_UNIX for the control
    # socket and sd_notify; no IP.
    assert set(svc["RestrictAddressFamilies"].split()) == {"AF_CAN", "AF_NETLINK", "AF_UNIX"}
    assert svc["ProtectSystem"] == "strict" and svc["ProtectHome"] == "yes"
    # The only writable places: the state directory with the run folders, and the caches.
    assert svc["StateDirectory"].split() == ["cablebot", "cablebot/logs"]
    assert f"--log-dir {LOG_DIR}" in svc["ExecStart"] and svc["WorkingDirectory"] == STATE_DIR
    env = " ".join(svc.all("Environment"))
    assert "NUMBA_CACHE_DIR=/var/cache/cablebot/" in env and svc["CacheDirectory"] == "cablebot"
    # numba maps its compiled kernels executable: write-xor-execute would stop the controller.
    assert svc["MemoryDenyWriteExecute"] == "no"
    assert svc.all("SystemCallFilter") == ["@system-service", "~@privileged"]


# Every sandbox and privilege setting of the unit says, in the comment line above it, why.
HARDENING = ("User", "Group", "StateDirectory", "StateDirectoryMode", "CacheDirectory", "RuntimeDirectory",
             "RuntimeDirectoryMode", "UMask", "LimitRTPRIO",
             "LimitMEMLOCK", "CPUSchedulingResetOnFork", "RestrictRealtime", "CapabilityBoundingSet",
             "AmbientCapabilities", "NoNewPrivileges", "RestrictSUIDSGID", "RestrictNamespaces", "LockPersonality",
             "RemoveIPC", "MemoryDenyWriteExecute", "ProtectSystem", "ProtectHome", "PrivateTmp", "PrivateMounts",
             "PrivateDevices", "ProtectKernelTunables", "ProtectKernelModules", "ProtectKernelLogs",
             "ProtectControlGroups", "ProtectClock", "ProtectHostname", "ProtectProc", "RestrictAddressFamilies",
             "IPAddressDeny", "SystemCallFilter", "SystemCallArchitectures", "SystemCallErrorNumber")


def test_every_hardening_setting_has_a_comment_saying_why():
    lines = render_unit(str(CABLEBOT)).splitlines()
    seen = set()
    for i, line in enumerate(lines):
        key = line.partition("=")[0]
        if key in HARDENING:
            seen.add(key)
            assert lines[i - 1].startswith("# ") and len(lines[i - 1]) > 10, f"{line}: no comment above it"
    assert seen == set(HARDENING)


def _without_hardening(text: str) -> str:
    """The unit as it was before least privilege: every HARDENING key removed (runs as root, no sandbox)."""
    keep = [line for line in text.splitlines() if line.partition("=")[0] not in HARDENING]
    return "\n".join(keep) + "\n"


SECURITY = shutil.which("systemd-analyze")


def _exposure(root: Path, name: str = "cablebot.service") -> float:
    """Overall exposure of the unit ``name`` installed under ``root`` (systemd-analyze security, offline)."""
    proc = subprocess.run([SECURITY, "security", "--offline=true", f"--root={root}", name],
                          capture_output=True, text=True, timeout=120)
    m = re.search(rf"Overall exposure level for {re.escape(name)}: (\d+\.\d+)", proc.stdout + proc.stderr)
    assert m, proc.stdout + proc.stderr
    return float(m.group(1))


@pytest.mark.skipif(SECURITY is None, reason="systemd-analyze not installed (Debian: apt-get install systemd)")
def test_systemd_analyze_security_rates_the_unit_ok(tmp_path):
    _install(tmp_path)
    assert _exposure(tmp_path) <= 2.0


@pytest.mark.skipif(SECURITY is None, reason="systemd-analyze not installed (Debian: apt-get install systemd)")
@pytest.mark.parametrize("removed", ["all", "User", "CapabilityBoundingSet", "RestrictAddressFamilies",
                                     "SystemCallFilter", "ProtectSystem"])
def test_the_security_check_fails_without_the_hardening(tmp_path, removed):
    """The check above can fail: the same unit without its hardening rates UNSAFE, and each of these
    settings alone lowers the exposure."""
    unit_path = _install(tmp_path)
    hardened = unit_path.read_text()
    hardened_score = _exposure(tmp_path)
    if removed == "all":
        unit_path.write_text(_without_hardening(hardened))
        assert _exposure(tmp_path) > 9.0
    else:
        unit_path.write_text("\n".join(l for l in hardened.splitlines() if l.partition("=")[0] != removed) + "\n")
        assert _exposure(tmp_path) > hardened_score


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None,
                    reason="systemd-sysusers not installed (Debian: apt-get install systemd)")
def test_the_staged_sysusers_entry_creates_the_service_user(tmp_path):
    _install(tmp_path)
    entry = tmp_path / "etc" / "sysusers.d" / "cablebot.conf"
    assert lookup_user("cablebot", tmp_path) is None
    # What boot (or `systemd-sysusers`) does with the entry, here inside the staged root only.
    uid, gid = create_user("cablebot", entry, root=tmp_path)
    passwd = {l.split(":")[0]: l.split(":") for l in (tmp_path / "etc" / "passwd").read_text().splitlines()}
    name, _, puid, pgid, _, home, shell = passwd["cablebot"]
    assert (int(puid), int(pgid)) == (uid, gid) and uid < 1000          # a system user
    assert home == STATE_DIR and shell == "/usr/sbin/nologin"
    assert (tmp_path / "etc" / "group").read_text().startswith(f"cablebot:x:{gid}:")


@pytest.mark.skipif(os.geteuid() != 0, reason="chown to another uid needs root")
def test_install_gives_existing_run_folders_to_the_service_user(tmp_path):
    old = tmp_path / STATE_DIR.lstrip("/") / "logs" / "20261201T000000Z-1"
    old.mkdir(parents=True)
    (old / "run.json").write_text("{}")
    dirs = own_state_dirs(4242, 4243, root=tmp_path)
    assert [d.relative_to(tmp_path).as_posix() for d in dirs] == [STATE_DIR.lstrip("/"), LOG_DIR.lstrip("/")]
    for p in (*dirs, old, old / "run.json"):
        st = p.stat()
        assert (st.st_uid, st.st_gid) == (4242, 4243), p
    assert dirs[0].stat().st_mode & 0o777 == 0o750


def test_an_interpreter_the_service_user_cannot_reach_is_named(tmp_path):
    private = tmp_path / "private"
    private.mkdir(mode=0o700)
    (private / "python3").write_text("")
    (private / "python3").chmod(0o755)
    script = tmp_path / "cablebot"
    script.write_text(f"#!{private / 'python3'}\nimport sys\n")
    assert interpreter_of(str(script)) == str(private / "python3")
    assert "cannot be entered by user cablebot" in unreachable_reason(str(private / "python3"), "cablebot")
    assert "ProtectHome=yes" in unreachable_reason("/root/.pyenv/versions/3.11.7/bin/python3", "cablebot")
    assert "ProtectHome=yes" in unreachable_reason("/home/ops/venv/bin/python", "cablebot")
    assert unreachable_reason("/bin/sh", "cablebot") is None
    problems = reachability_problems(str(script), "cablebot")
    assert any(p.startswith(f"its interpreter {private / 'python3'}") for p in problems)


def test_staging_warns_about_an_unreachable_interpreter_but_writes(tmp_path, capsys):
    script = tmp_path / "cablebot"
    script.write_text("#!/root/venv/bin/python\n")
    script.chmod(0o755)
    root = tmp_path / "root"
    assert main(["service", "install", "--root", str(root), "--exec", str(script)]) == 0
    err = capsys.readouterr().err
    assert "its interpreter /root/venv/bin/python: under /root, which the unit hides (ProtectHome=yes)" in err
    assert (root / "etc" / "systemd" / "system" / "cablebot.service").is_file()


def test_bad_user_name_exits_2(tmp_path, capsys):
    assert main(["service", "install", "--root", str(tmp_path), "--exec", str(CABLEBOT), "--user", "Bad User"]) == 2
    assert "--user" in capsys.readouterr().err
