"""`cablebot service install|show`: the systemd unit that runs the controller on the winch controller PC.

The unit runs ``cablebot serve`` (Type=notify, a watchdog, the control socket under /run/cablebot for
the operators of group ``cablebot``). ``install`` writes the unit to PREFIX/systemd/system/cablebot.service, the robot description to
PREFIX/cablebot/robot.toml and the service user's sysusers.d entry to PREFIX/sysusers.d/cablebot.conf
(PREFIX defaults to /etc); an existing robot description is kept (it holds the site's values) unless
``--force``. The unit runs the preflight and the controller as the system user ``cablebot`` (``--user``)
with no capability (controller/deploy/cablebot.service says why each setting is there). On this machine
(no ``--root``) install creates that user if it is missing (``systemd-sysusers`` with the entry, else
``useradd --system``) and gives it /var/lib/cablebot and its logs/. ``--root DIR`` stages the files under
DIR instead of / (the unit still names the final paths) and creates no user: systemd-sysusers creates it
from the staged entry at the next boot (or ``systemd-sysusers --root DIR``). ``--dry-run`` only prints
what it would do. ``show`` prints the unit.
``--foxglove [HOST:]PORT`` also writes PREFIX/systemd/system/cablebot-viewer.service, the Foxglove
gateway as a unit of its own (controller/deploy/cablebot-viewer.service), so that the controller's
unit keeps its sandbox without IP; a host off loopback needs ``--foxglove-allow`` (the viewers'
networks, IPAddressAllow=).
Then: ``systemctl daemon-reload && systemctl enable --now cablebot.service`` (and cablebot-viewer.service).
"""

from __future__ import annotations

import argparse
import os
import pwd
import shutil
import stat
import subprocess
import sys
from importlib import resources
from pathlib import Path

from controller.loop.realtime import LOOP_PRIORITY
from protocol.errors import InputError

UNIT_NAME = "cablebot.service"
VIEWER_UNIT_NAME = "cablebot-viewer.service"   # the Foxglove gateway (install --foxglove)
DEFAULT_RATE_HZ = 250.0
DEFAULT_TRAJECTORY = "thesis"
DEFAULT_DURATION_S = 3600.0   # one job of the service; it restarts after the job ends cleanly
DEFAULT_USER = "cablebot"
STATE_DIR = "/var/lib/cablebot"      # the unit's StateDirectory=cablebot (and the user's home)
LOG_DIR = STATE_DIR + "/logs"        # StateDirectory=cablebot/logs, the run folders' parent
RUN_DIR = "/run/cablebot"            # RuntimeDirectory=cablebot: the control socket (cablebot serve)
SYSUSERS_NAME = "cablebot.conf"
# Directories the unit hides (ProtectHome=yes): neither the executable nor its interpreter may live there.
HIDDEN_BY_PROTECT_HOME = ("/home", "/root", "/run/user")


def device_unit(channel: str) -> str:
    """The systemd device unit of a network interface, e.g. ``sys-subsystem-net-devices-can0.device``.

    Path escaping as ``systemd-escape --path``: '/' becomes '-', and every byte outside
    [A-Za-z0-9:_.] (and a leading '.') becomes \\xNN.
    """
    out = []
    for i, ch in enumerate(f"sys/subsystem/net/devices/{channel}"):
        if ch == "/":
            out.append("-")
        elif (ch.isascii() and (ch.isalnum() or ch in ":_.")) and not (ch == "." and i == 0):
            out.append(ch)
        else:
            out.extend(f"\\x{b:02x}" for b in ch.encode())
    return "".join(out) + ".device"


def default_executable() -> str:
    """The ``cablebot`` script of the running installation (the venv's), or the one on PATH."""
    beside = Path(sys.executable).parent / "cablebot"
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside.absolute())
    found = shutil.which("cablebot")
    if found:
        return str(Path(found).absolute())
    raise InputError("cannot find the cablebot executable; name it with --exec PATH")


def interpreter_of(executable: str) -> str | None:
    """The interpreter a script's ``#!`` line names (None for a binary or no ``#!``), symlinks resolved."""
    try:
        with open(executable, "rb") as f:
            first = f.readline(4096)
    except OSError:
        return None
    if not first.startswith(b"#!"):
        return None
    words = first[2:].decode(errors="replace").split()
    if not words:
        return None
    if Path(words[0]).name == "env" and len(words) > 1:   # #!/usr/bin/env python3
        found = shutil.which(words[1])
        return os.path.realpath(found) if found else words[1]
    return os.path.realpath(words[0])


def unreachable_reason(path: str, user: str) -> str | None:
    """Why the service user could not run ``path`` under the unit (None: it can, as far as modes tell).

    Under /home, /root or /run/user: hidden by ProtectHome=yes. Else the first directory on the way
    without search permission for others, or a file not readable and executable by others (the user's
    group memberships are not consulted: a system user has none but its own).
    """
    real = os.path.realpath(path)
    where = "" if real == os.path.abspath(path) else f"resolves to {real}, "
    for hidden in HIDDEN_BY_PROTECT_HOME:
        if real == hidden or real.startswith(hidden + "/"):
            return f"{where}under {hidden}, which the unit hides (ProtectHome=yes)"
    for d in reversed(list(Path(real).parents)):
        try:
            mode = d.stat().st_mode
        except OSError as exc:
            return f"{where}{d}: {exc.strerror}"
        if not mode & stat.S_IXOTH:
            return f"{where}{d} (mode {stat.S_IMODE(mode):04o}) cannot be entered by user {user}"
    try:
        mode = Path(real).stat().st_mode
    except OSError as exc:
        return f"{where}{exc.strerror}"
    if (mode & (stat.S_IROTH | stat.S_IXOTH)) != (stat.S_IROTH | stat.S_IXOTH):
        return f"{where}mode {stat.S_IMODE(mode):04o}: not readable and executable by user {user}"
    return None


def reachability_problems(executable: str, user: str) -> list[str]:
    """Why the unit's ExecStart= would not start as ``user``: the executable and its interpreter."""
    problems = []
    for what, path in (("the executable", executable), ("its interpreter", interpreter_of(executable))):
        if path:
            why = unreachable_reason(path, user)
            if why:
                problems.append(f"{what} {path}: {why}")
    return problems


def sysusers_entry(user: str) -> str:
    """The sysusers.d(5) lines that create the service user and its group (automatic system ids)."""
    return (f"# The cablebot winch controller's system user (written by `cablebot service install`).\n"
            f"# systemd-sysusers creates it at boot when it is missing; `systemd-sysusers {SYSUSERS_NAME}` now.\n"
            f"# Home: the unit's StateDirectory (run folders under logs/); no login shell.\n"
            f'u {user} - "cablebot winch controller" {STATE_DIR} /usr/sbin/nologin\n')


def render_unit(executable: str, channel: str = "can0", rate_hz: float = DEFAULT_RATE_HZ, cpus: str = "1",
                priority: int = 40, confdir: str = "/etc/cablebot", trajectory: str = DEFAULT_TRAJECTORY,
                duration_s: float = DEFAULT_DURATION_S, user: str = DEFAULT_USER) -> str:
    """The unit text with its placeholder fields (@NAME@) filled in.

    ``cpus``: CPUAffinity= of the whole process; the loop thread is pinned to the first of them.
    ``priority``: the process' SCHED_FIFO priority; LimitRTPRIO= allows it and the loop's own
    (controller.loop.realtime.LOOP_PRIORITY), which the process raises itself to without a capability.
    """
    if not Path(executable).is_absolute():
        raise InputError(f"--exec {executable}: systemd needs an absolute path")
    if not channel or any(c.isspace() for c in channel) or "/" in channel:
        raise InputError(f"--channel {channel!r}: not a network interface name")
    if not 1 <= priority <= 99:
        raise InputError(f"--priority {priority}: SCHED_FIFO priorities are 1..99")
    if not rate_hz > 0:
        raise InputError(f"--rate {rate_hz}: must be > 0 Hz")
    if not (duration_s > 0 and duration_s != float("inf")):
        raise InputError(f"--duration {duration_s}: must be a positive number of seconds")
    if not trajectory or any(c.isspace() for c in trajectory):
        raise InputError(f"--trajectory {trajectory!r}: a name or a path without spaces")
    if not _valid_user(user):
        raise InputError(f"--user {user!r}: not a valid system user name (lower-case letters, digits, '-', '_')")
    template = resources.files("controller.deploy").joinpath(UNIT_NAME).read_text()
    fields = {"@CABLEBOT@": executable, "@CHANNEL@": channel, "@DEVICE_UNIT@": device_unit(channel),
              "@RATE@": f"{rate_hz:g}", "@CPUS@": cpus, "@LOOP_CPU@": cpus.split(",")[0],
              "@PRIORITY@": str(priority), "@CONFDIR@": confdir, "@TRAJECTORY@": trajectory,
              "@DURATION@": f"{duration_s:g}", "@USER@": user, "@RTPRIO@": str(max(priority, LOOP_PRIORITY)),
              "@RUNDIR@": RUN_DIR}
    for key, value in fields.items():
        template = template.replace(key, value)
    return template


def script_interpreter(executable: str) -> str:
    """The interpreter of the ``cablebot`` script as its ``#!`` line names it, symlinks kept: a venv's
    bin/python is what makes that venv's packages importable (its realpath is the base interpreter)."""
    try:
        with open(executable, "rb") as f:
            first = f.readline(4096)
    except OSError as exc:
        raise InputError(f"--exec {executable}: {exc.strerror or exc}") from None
    words = first[2:].decode(errors="replace").split() if first.startswith(b"#!") else []
    if words and Path(words[0]).name == "env" and len(words) > 1:
        found = shutil.which(words[1])
        words = [found] if found else []
    if not words or not Path(words[0]).is_absolute():
        raise InputError(f"--exec {executable}: not a Python script with a #! line; the viewer unit runs "
                         "`python -m controller.viewer` with its interpreter")
    return words[0]


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def viewer_ip_allow(host: str, allow: list[str]) -> str:
    """IPAddressAllow= of the viewer unit: ``localhost`` and the networks ``allow`` (checked).

    A host off loopback without ``allow`` is refused: which viewers may connect is the installer's
    to say, not a default (IPAddressAllow=any would open the port to every network the PC is on)."""
    import ipaddress

    keywords = ("localhost", "link-local", "multicast", "any")
    out = ["localhost"]
    for a in allow:
        if a not in keywords:
            try:
                ipaddress.ip_network(a, strict=False)
            except ValueError:
                raise InputError(f"--foxglove-allow {a!r}: expected an address, ADDRESS/PREFIX or one of "
                                 f"{', '.join(keywords)}") from None
        if a not in out:
            out.append(a)
    if not _is_loopback(host) and len(out) == 1:
        raise InputError(f"--foxglove {host}: off loopback the viewer unit needs --foxglove-allow ADDRESS[/PREFIX] "
                         "(the viewers' network; IPAddressAllow=)")
    return " ".join(out)


def viewer_url(listen: str) -> str:
    from controller.viewer.__main__ import parse_listen

    host, port = parse_listen(listen, flag="--foxglove")
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


def render_viewer_unit(executable: str, listen: str, allow: list[str] | None = None,
                       confdir: str = "/etc/cablebot", user: str = DEFAULT_USER) -> str:
    """The viewer gateway's unit (cablebot-viewer.service) for ``--foxglove [HOST:]PORT``."""
    from controller.viewer.__main__ import parse_listen

    host, port = parse_listen(listen, flag="--foxglove")
    if not 1 <= port <= 65535:
        raise InputError(f"--foxglove {listen!r}: a unit needs a fixed port 1..65535")
    if not _valid_user(user):
        raise InputError(f"--user {user!r}: not a valid system user name (lower-case letters, digits, '-', '_')")
    python = script_interpreter(executable)
    where = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    template = resources.files("controller.deploy").joinpath(VIEWER_UNIT_NAME).read_text()
    fields = {"@PYTHON@": python, "@LISTEN@": where, "@PORT@": str(port), "@IPALLOW@": viewer_ip_allow(host, allow or []),
              "@CONFDIR@": confdir, "@USER@": user, "@RUNDIR@": RUN_DIR}
    for key, value in fields.items():
        template = template.replace(key, value)
    return template


def _valid_user(name: str) -> bool:
    return (0 < len(name) <= 31 and (name[0].islower() or name[0] == "_") and name.isascii()
            and all(c.islower() or c.isdigit() or c in "-_" for c in name))


def _cpus(text: str) -> str:
    parts = [p.strip() for p in text.split(",")]
    if not parts or not all(p.isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"expected CPU numbers like 1 or 2,3, got {text!r}")
    return ",".join(parts)


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("service", parents=[common], help="install the systemd unit of the controller",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", choices=("install", "show"))
    p.add_argument("--prefix", default="/etc", help="configuration prefix (default /etc)")
    p.add_argument("--root", default="/", help="write under this directory instead of / (staging, tests)")
    p.add_argument("--dry-run", action="store_true", help="print what would be written, write nothing")
    p.add_argument("--force", action="store_true", help="overwrite an existing robot description")
    p.add_argument("--exec", dest="executable", default=None, metavar="PATH",
                   help="the cablebot executable the unit runs (default: this installation's)")
    p.add_argument("--channel", default="can0", help="SocketCAN interface (default can0)")
    p.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, metavar="HZ", help=f"controller rate (default {DEFAULT_RATE_HZ:g})")
    p.add_argument("--trajectory", default=DEFAULT_TRAJECTORY, metavar="NAME|FILE",
                   help="(kept for old scripts, unused: the unit runs `cablebot serve`, whose jobs come over its socket)")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, metavar="S",
                   help="(kept for old scripts, unused: the service runs until `systemctl stop`)")
    p.add_argument("--cpus", type=_cpus, default="1", metavar="LIST", help="CPUAffinity= of the controller (default 1)")
    p.add_argument("--priority", type=int, default=40, help="CPUSchedulingPriority= of the process (default 40)")
    p.add_argument("--user", default=DEFAULT_USER,
                   help=f"system user the preflight and the controller run as (default {DEFAULT_USER}); "
                        "created when missing, except with --root or --dry-run")
    p.add_argument("--foxglove", default=None, metavar="[HOST:]PORT",
                   help="also write cablebot-viewer.service: the Foxglove gateway on ws://HOST:PORT (127.0.0.1 "
                        "unless a host is named) as a unit of its own beside the controller's")
    p.add_argument("--foxglove-allow", action="append", default=[], metavar="ADDRESS[/PREFIX]",
                   help="with --foxglove off loopback: a network whose viewers may connect (IPAddressAllow=; "
                        "repeat for several)")
    p.set_defaults(func=main)


def lookup_user(user: str, root: str | os.PathLike = "/") -> tuple[int, int] | None:
    """(uid, gid) of ``user`` on the system under ``root`` (its etc/passwd; NSS on this machine), or None."""
    if Path(root).resolve() == Path("/"):
        try:
            pw = pwd.getpwnam(user)
        except KeyError:
            return None
        return pw.pw_uid, pw.pw_gid
    try:
        lines = (Path(root) / "etc" / "passwd").read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        fields = line.split(":")
        if len(fields) >= 4 and fields[0] == user:
            return int(fields[2]), int(fields[3])
    return None


def user_command(user: str, entry: Path, root: str | os.PathLike = "/") -> list[str]:
    """The command that creates ``user``: systemd-sysusers with its entry, else useradd --system."""
    tool = shutil.which("systemd-sysusers")
    if tool:
        return [tool, *([] if Path(root).resolve() == Path("/") else [f"--root={root}"]), str(entry)]
    tool = shutil.which("useradd")
    if tool is None:
        raise InputError(f"cannot create system user {user}: neither systemd-sysusers nor useradd is installed; "
                         f"create it (a system user with home {STATE_DIR}) and run install again")
    return [tool, *([] if Path(root).resolve() == Path("/") else ["--root", str(root)]), "--system", "--user-group",
            "--home-dir", STATE_DIR, "--no-create-home", "--shell", "/usr/sbin/nologin",
            "--comment", "cablebot winch controller", user]


def create_user(user: str, entry: Path, root: str | os.PathLike = "/") -> tuple[int, int]:
    """Create the system user (see :func:`user_command`); its (uid, gid). InputError when that fails."""
    cmd = user_command(user, entry, root)
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    ids = lookup_user(user, root)
    if proc.returncode != 0 or ids is None:
        why = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
        raise InputError(f"could not create system user {user} ({' '.join(cmd)}: {why}); "
                         "create it and run install again")
    return ids


def own_state_dirs(uid: int, gid: int, root: str | os.PathLike = "/") -> list[Path]:
    """Create STATE_DIR and LOG_DIR under ``root`` (mode 0750) and give them, and all in them, to uid:gid.

    Run folders written while the controller ran as root become the service user's; systemd's
    StateDirectory= would do the same at the next start, this makes it visible at install time.
    """
    state, logs = (Path(root) / d.lstrip("/") for d in (STATE_DIR, LOG_DIR))
    logs.mkdir(parents=True, exist_ok=True)
    for d in (state, logs):
        d.chmod(0o750)
    for dirpath, dirnames, filenames in os.walk(state):
        for name in [dirpath, *(os.path.join(dirpath, n) for n in dirnames + filenames)]:
            os.chown(name, uid, gid, follow_symlinks=False)
    return [state, logs]


def main(args: argparse.Namespace) -> int:
    from controller.cli import print_json
    from protocol.robot import load_robot

    if args.overrides:
        raise InputError("--set is not applied by `service`: edit the installed robot description instead")
    prefix = Path(args.prefix)
    if not prefix.is_absolute():
        raise InputError(f"--prefix {args.prefix}: must be an absolute path")
    confdir = prefix / "cablebot"
    executable = args.executable or default_executable()
    unit = render_unit(executable, args.channel, args.rate, args.cpus, args.priority, str(confdir),
                       args.trajectory, args.duration, args.user)
    if args.foxglove_allow and args.foxglove is None:
        raise InputError("--foxglove-allow goes with --foxglove")
    viewer = (render_viewer_unit(executable, args.foxglove, args.foxglove_allow, str(confdir), args.user)
              if args.foxglove is not None else None)
    if args.action == "show":
        sys.stdout.write(unit)
        if viewer is not None:
            sys.stdout.write(f"\n# ---- {VIEWER_UNIT_NAME}\n" + viewer)
        return 0

    # The robot description to install: --robot FILE, or the packaged example for real drives.
    if args.robot:
        load_robot(args.robot)   # refuses an unreadable or invalid description (exit 2)
        robot_text = Path(args.robot).read_text()
    else:
        robot_text = resources.files("controller.deploy").joinpath("robot.toml").read_text()
    root = Path(args.root)
    on_host = root.resolve() == Path("/")
    installing = on_host and not args.dry_run
    # The service user must be able to run the executable and its interpreter inside the sandbox:
    # refused for a real installation, a warning when staging (the staged tree may be copied elsewhere).
    warnings = reachability_problems(executable, args.user)
    if installing and warnings:
        raise InputError(f"{warnings[0]}: install cablebot into a virtual environment of a system Python "
                         "under /opt (docs/deployment.md: the service user and its privileges)")
    if installing and os.geteuid() != 0:
        raise InputError("service install writes /etc/systemd/system and creates a system user: run it as root "
                         "(or stage the files with --root DIR, or look with --dry-run)")
    unit_path = root / prefix.relative_to("/") / "systemd" / "system" / UNIT_NAME
    robot_path = root / confdir.relative_to("/") / "robot.toml"
    sysusers_path = root / prefix.relative_to("/") / "sysusers.d" / SYSUSERS_NAME
    final_sysusers = prefix / "sysusers.d" / SYSUSERS_NAME
    viewer_path = unit_path.with_name(VIEWER_UNIT_NAME)
    actions: list[dict[str, str]] = [{"action": "write", "path": str(unit_path), "what": "systemd unit"}]
    if robot_path.exists() and not args.force:
        actions.append({"action": "keep", "path": str(robot_path), "what": "existing robot description (--force replaces it)"})
    else:
        actions.append({"action": "write", "path": str(robot_path),
                        "what": f"robot description from {args.robot or 'the packaged example for real drives'}"})
    actions.append({"action": "write", "path": str(sysusers_path), "what": f"sysusers.d entry of user {args.user}"})
    ids = lookup_user(args.user) if on_host else None
    if not on_host:
        actions.append({"action": "stage", "path": f"user {args.user}",
                        "what": f"not created on this machine: systemd-sysusers creates it at boot from "
                                f"{final_sysusers} (or now: systemd-sysusers --root {root})"})
        actions.append({"action": "stage", "path": f"{STATE_DIR}, {LOG_DIR}",
                        "what": f"created and owned by {args.user} at each start (StateDirectory=)"})
    else:
        if ids is not None:
            actions.append({"action": "keep", "path": f"user {args.user}", "what": f"existing system user (uid {ids[0]})"})
        else:
            actions.append({"action": "create", "path": f"user {args.user}",
                            "what": "system user: " + " ".join(user_command(args.user, final_sysusers))})
        actions.append({"action": "own", "path": f"{STATE_DIR}, {LOG_DIR}",
                        "what": f"state and log directories, owned by {args.user}, mode 0750"})
    if viewer is not None:
        actions.append({"action": "write", "path": str(viewer_path),
                        "what": f"systemd unit of the Foxglove gateway on {viewer_url(args.foxglove)}"})
    if not args.dry_run:
        # The user first: when it cannot be created, no unit is left behind that would run as nobody.
        sysusers_path.parent.mkdir(parents=True, exist_ok=True)
        sysusers_path.write_text(sysusers_entry(args.user))
        if on_host:
            if ids is None:
                ids = create_user(args.user, sysusers_path)
            own_state_dirs(*ids)
        unit_path.parent.mkdir(parents=True, exist_ok=True)
        unit_path.write_text(unit)
        if viewer is not None:
            viewer_path.write_text(viewer)
        if actions[1]["action"] == "write":
            robot_path.parent.mkdir(parents=True, exist_ok=True)
            robot_path.write_text(robot_text)
    next_steps = ["systemctl daemon-reload", f"systemctl enable --now {UNIT_NAME}",
                  f"journalctl -u {UNIT_NAME} -f", f"systemd-analyze security {UNIT_NAME}"]
    if viewer is not None:
        next_steps[1] = f"systemctl enable --now {UNIT_NAME} {VIEWER_UNIT_NAME}"
        next_steps.append(f"systemd-analyze security {VIEWER_UNIT_NAME}")
    if args.json:
        print_json({"dry_run": args.dry_run, "actions": actions, "unit": str(unit_path), "robot": str(robot_path),
                    "sysusers": str(sysusers_path), "viewer_unit": str(viewer_path) if viewer is not None else None,
                    "user": args.user, "warnings": warnings, "next": next_steps})
    else:
        verb = "would " if args.dry_run else ""
        for a in actions:
            sys.stdout.write(f"{verb}{a['action']} {a['path']}  ({a['what']})\n")
        for w in warnings:
            sys.stderr.write(f"warning: {w}: user {args.user} could not start the unit's ExecStart=\n")
        if on_host:
            sys.stdout.write("next: " + " && ".join(next_steps[:2]) + "\n")
    return 0
