"""The `cablebot` command line (contract: ../shared/spec/cli.md).

Each sub-command lives in its own module of :mod:`controller.commands` with ``register(subparsers,
common)`` adding its parser and setting ``func``. Exit codes: 0 success, 2 bad input (one line on
stderr, no traceback), 1 a failure of the program itself.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import traceback
from typing import Any, Sequence

from protocol.errors import ConfigurationError, InputError

# Sub-command modules, in the order `cablebot --help` lists them.
COMMANDS = ("ipk", "fpk", "run", "report", "bench", "study", "check", "service", "serve", "ctl")


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def common_parser() -> argparse.ArgumentParser:
    """Options every command takes: --robot, --set (repeatable), --json."""
    p = OneLineParser(add_help=False)
    p.add_argument("--robot", metavar="FILE", default=None, help="robot description (TOML); default: the thesis robot")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one value of the robot description by its dotted key (repeatable)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout and nothing else")
    return p


def load_robot_from_args(args: argparse.Namespace):
    """The robot description named by --robot with the --set overrides applied."""
    from protocol.robot import load_robot

    return load_robot(args.robot, args.overrides)


def print_json(obj: Any) -> None:
    """Print one JSON object on stdout; non-finite floats become null (strict JSON)."""
    sys.stdout.write(json.dumps(_finite(obj), indent=2) + "\n")


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _finite(obj.tolist())
    if hasattr(obj, "item"):
        return _finite(obj.item())
    return obj


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="cablebot", description="Controller for large sagging-cable robots.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    common = common_parser()
    for name in COMMANDS:
        module = importlib.import_module(f"controller.commands.{name}")
        module.register(sub, common)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = args.func(args)
    except InputError as exc:
        sys.stderr.write(f"cablebot {args.command}: error: {exc}\n")
        return 2
    except ConfigurationError as exc:   # the deployment refused to move the robot (cli.md: exit 3)
        sys.stderr.write(f"cablebot {args.command}: refused: {exc}\n")
        return 3
    except KeyboardInterrupt:
        sys.stderr.write(f"cablebot {args.command}: interrupted\n")
        return 130
    except BrokenPipeError:
        return 1
    except Exception as exc:  # a failure of the program itself: exit 1, traceback only on request
        sys.stderr.write(f"cablebot {args.command}: internal error: {type(exc).__name__}: {exc}\n")
        if os.environ.get("CABLEBOT_DEBUG"):
            traceback.print_exc()
        return 1
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
