"""Figures for people are rounded (the terminal summary of `cablebot run`, report.md and report.html);
figures for programs (--json, run.json, cycles.csv) keep full precision."""

import csv
import json
import re

import pytest

from controller.cli import main
from controller.commands.run import summary_text
from controller.report.numbers import fmt, human, human_json

# A decimal number with more than 5 digits after the point: a figure nobody rounded.
UNROUNDED = re.compile(r"\d\.\d{6,}")


@pytest.mark.parametrize("value,text", [
    (1125.6821999999988, "1126"), (0.15736492192257062, "0.157"), (0.036149, "0.0361"), (0.1034, "0.103"),
    (39.62, "39.6"), (2.0, "2"), (100.0, "100"), (-0.5, "-0.5"), (4.2e-05, "4.2e-05"), (0.0, "0"),
    (7, "7"), (None, "-"), (float("nan"), "-"), (float("inf"), "inf"), (999.96, "1000"),
])
def test_human_keeps_three_significant_figures_and_the_integer_part(value, text):
    assert human(value) == text


def test_fmt_and_human_json():
    assert fmt(1125.6821999999988) == "1125.7" and fmt(None) == "-" and fmt(3) == "3"
    assert human_json({"pose_m": [-2.9999969840342997, 1.0000393366686928], "ok": True, "n": None}, 4) == \
        '{"pose_m": [-3, 1], "ok": true, "n": null}'


def test_the_summary_text_rounds_every_figure():
    summary = {"run_dir": "logs/x", "cycles": 2758, "overruns": 3, "stop_reason": "finished",
               "cycle_time_us": {"p50": 389.1234567, "p99": 1125.6821999999988, "max": 11852.29},
               "tracking_error_mm": {"rms": 0.036149123, "max": 0.10345678},
               "pose_error_mm": {"rms": 0.15736492192257062, "max": 0.5298855573308491},
               "ipk_iterations": {"mean": 1.0, "max": 1}, "qp_fallbacks": 0, "faults": []}
    text = summary_text(summary)
    assert "tracking error rms 0.0361 mm, max 0.103 mm" in text
    assert "cycle compute p50 389 us, p99 1126 us, max 11852 us" in text
    assert "pose error rms 0.157 mm, max 0.53 mm" in text
    assert not UNROUNDED.search(text)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One short embedded run: its terminal output and its folder."""
    import io
    from contextlib import redirect_stderr, redirect_stdout

    logs = tmp_path_factory.mktemp("logs")
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(["run", "--lockstep", "--duration", "2", "--log-dir", str(logs), "--run-id", "r"])
    assert code == 0, err.getvalue()
    return out.getvalue(), logs / "r"


def test_the_run_summary_on_the_terminal_is_rounded(run):
    out, run_dir = run
    summary = json.loads((run_dir / "run.json").read_text())["summary"]
    tr = summary["tracking_error_mm"]
    assert f"tracking error rms {human(tr['rms'])} mm, max {human(tr['max'])} mm" in out
    assert f"p99 {human(summary['cycle_time_us']['p99'])} us" in out
    assert not UNROUNDED.search(out)


def test_the_report_rounds_its_figures_and_run_json_and_csv_keep_full_precision(run):
    _, run_dir = run
    summary = json.loads((run_dir / "run.json").read_text())["summary"]
    md = (run_dir / "report.md").read_text()
    p99 = summary["cycle_time_us"]["p99"]
    rms = summary["tracking_error_mm"]["rms"]
    assert f"| cycle_time_us.p99 | {human(p99)} |" in md
    assert f"| tracking_error_mm.rms | {human(rms)} |" in md
    assert not UNROUNDED.search(md)
    assert not UNROUNDED.search((run_dir / "report.html").read_text())
    # run.json: the figures as computed (a rounded one would equal its own 4-figure rounding).
    assert rms != float(f"{rms:.4g}") and isinstance(p99, float)
    # cycles.csv: the recorded values, not the report's rounding.
    with open(run_dir / "cycles.csv") as f:
        errs = [r["tracking_error_mm"] for r in csv.DictReader(f) if r["tracking_error_mm"] not in ("", "nan")]
    assert errs and any(len(e.split(".")[-1]) > 5 for e in errs)
