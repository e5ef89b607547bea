"""`cablebot service install|show`: the systemd unit that runs the controller on the winch controller PC.

``install`` writes the unit to PREFIX/systemd/system/cablebot.service and the robot description to
PREFIX/cablebot/robot.toml (PREFIX defaults to /etc); an existing robot description is kept (it
holds the site's values) unless ``--force``. ``--root DIR`` writes under DIR instead of / (the unit
still names the final paths), ``--dry-run`` only prints what it would do. ``show`` prints the unit.
Then: ``systemctl daemon-reload && systemctl enable --now cablebot.service``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from importlib import resources
from pathlib import Path

from protocol.errors import InputError

UNIT_NAME = "cablebot.service"
DEFAULT_RATE_HZ = 250.0
DEFAULT_TRAJECTORY = "thesis"
DEFAULT_DURATION_S = 3600.0   # one job of the service; it restarts after the job ends cleanly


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


def render_unit(executable: str, channel: str = "can0", rate_hz: float = DEFAULT_RATE_HZ, cpus: str = "1",
                priority: int = 40, confdir: str = "/etc/cablebot", trajectory: str = DEFAULT_TRAJECTORY,
                duration_s: float = DEFAULT_DURATION_S) -> str:
    """The unit text with its placeholder fields (@NAME@) filled in.

    ``cpus``: CPUAffinity= of the whole process; the loop thread is pinned to the first of them.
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
    template = resources.files("controller.deploy").joinpath(UNIT_NAME).read_text()
    fields = {"@CABLEBOT@": executable, "@CHANNEL@": channel, "@DEVICE_UNIT@": device_unit(channel),
              "@RATE@": f"{rate_hz:g}", "@CPUS@": cpus, "@LOOP_CPU@": cpus.split(",")[0],
              "@PRIORITY@": str(priority), "@CONFDIR@": confdir, "@TRAJECTORY@": trajectory,
              "@DURATION@": f"{duration_s:g}"}
    for key, value in fields.items():
        template = template.replace(key, value)
    return template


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
                   help=f"trajectory of each job (default {DEFAULT_TRAJECTORY}; a file: give its absolute path)")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, metavar="S",
                   help=f"length of each job, s (default {DEFAULT_DURATION_S:g})")
    p.add_argument("--cpus", type=_cpus, default="1", metavar="LIST", help="CPUAffinity= of the controller (default 1)")
    p.add_argument("--priority", type=int, default=40, help="CPUSchedulingPriority= of the process (default 40)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from controller.cli import print_json
    from protocol.robot import load_robot

    if args.overrides:
        raise InputError("--set is not applied by `service`: edit the installed robot description instead")
    prefix = Path(args.prefix)
    if not prefix.is_absolute():
        raise InputError(f"--prefix {args.prefix}: must be an absolute path")
    confdir = prefix / "cablebot"
    unit = render_unit(args.executable or default_executable(), args.channel, args.rate, args.cpus,
                       args.priority, str(confdir), args.trajectory, args.duration)
    if args.action == "show":
        sys.stdout.write(unit)
        return 0

    # The robot description to install: --robot FILE, or the packaged example for real drives.
    if args.robot:
        load_robot(args.robot)   # refuses an unreadable or invalid description (exit 2)
        robot_text = Path(args.robot).read_text()
    else:
        robot_text = resources.files("controller.deploy").joinpath("robot.toml").read_text()
    root = Path(args.root)
    unit_path = root / prefix.relative_to("/") / "systemd" / "system" / UNIT_NAME
    robot_path = root / confdir.relative_to("/") / "robot.toml"
    actions: list[dict[str, str]] = [{"action": "write", "path": str(unit_path), "what": "systemd unit"}]
    if robot_path.exists() and not args.force:
        actions.append({"action": "keep", "path": str(robot_path), "what": "existing robot description (--force replaces it)"})
    else:
        actions.append({"action": "write", "path": str(robot_path),
                        "what": f"robot description from {args.robot or 'the packaged example for real drives'}"})
    if not args.dry_run:
        unit_path.parent.mkdir(parents=True, exist_ok=True)
        unit_path.write_text(unit)
        if actions[1]["action"] == "write":
            robot_path.parent.mkdir(parents=True, exist_ok=True)
            robot_path.write_text(robot_text)
    next_steps = ["systemctl daemon-reload", f"systemctl enable --now {UNIT_NAME}",
                  f"journalctl -u {UNIT_NAME} -f"]
    if args.json:
        print_json({"dry_run": args.dry_run, "actions": actions, "unit": str(unit_path), "robot": str(robot_path),
                    "next": next_steps})
    else:
        verb = "would " if args.dry_run else ""
        for a in actions:
            sys.stdout.write(f"{verb}{a['action']} {a['path']}  ({a['what']})\n")
        if str(root) == "/":
            sys.stdout.write("next: " + " && ".join(next_steps[:2]) + "\n")
    return 0
