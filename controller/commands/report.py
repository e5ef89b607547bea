"""`cablebot report RUN_DIR [--json]`: (re)write the report of a run folder.

A RUN_DIR that does not exist or is not a run folder is bad input (one line, exit 2). A run folder
with missing or damaged files still gets a report, which lists them; the exit code is then 0 and the
problems are also printed (or returned under ``problems`` with --json).
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers, common: argparse.ArgumentParser) -> None:
    p = subparsers.add_parser("report", parents=[common], help="(re)write the report of a run folder",
                              description="Write report.md, report.html and the figures of a run folder.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder written by `cablebot run`")
    p.add_argument("--no-figures", action="store_true", help="tables only (no matplotlib)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from controller.cli import print_json
    from controller.report import write_report

    result = write_report(args.run_dir, figures=not args.no_figures)
    if args.json:
        print_json(result.to_dict())
        return 0
    sys.stdout.write(f"{result.markdown}\n{result.html}\n")
    for problem in result.problems:
        sys.stdout.write(f"warning: {problem}\n")
    return 0
