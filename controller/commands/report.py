"""`cablebot report RUN_DIR [--mcap] [--json]`: (re)write the report of a run folder.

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
    p.add_argument("--mcap", action="store_true",
                   help="also write run.mcap (the run for Foxglove) from the folder's records, e.g. for a "
                        "folder recorded before run.mcap existed (docs/foxglove.md)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from controller.cli import print_json
    from controller.report import write_report

    result = write_report(args.run_dir, figures=not args.no_figures)
    mcap_path = None
    if args.mcap:
        from controller.report.load import load_run
        from controller.report.mcap_export import write_mcap

        mcap_path, mcap_problems = write_mcap(load_run(args.run_dir))
        result.problems.extend(mcap_problems)
    if args.json:
        out = result.to_dict()
        if mcap_path is not None:
            out["mcap"] = str(mcap_path)
        print_json(out)
        return 0
    sys.stdout.write(f"{result.markdown}\n{result.html}\n")
    if mcap_path is not None:
        sys.stdout.write(f"{mcap_path}\n")
    for problem in result.problems:
        sys.stdout.write(f"warning: {problem}\n")
    return 0
