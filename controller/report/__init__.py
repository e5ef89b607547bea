"""The run report: ``report.md`` and a self-contained ``report.html`` with PNG figures, in the run folder.

:func:`write_report` reads a run folder (schema: :mod:`controller.loop.records`) with
:func:`controller.report.load.load_run`, which tolerates missing, empty, truncated and corrupt files
and lists what it could not read; the report has a section saying so. Only a path that is not a run
folder at all raises :class:`protocol.errors.InputError`.

The report opens with its verdict (:mod:`controller.report.verdict`: the outcome, tracking, cycle
time against the period, overruns, faults ..., each marked pass / warn / fail against a bound the
run records); run.json's summary follows grouped by topic (:mod:`controller.report.summary`), and an
appendix holds it as the recorder wrote it. docs/reports.md says how to read a report.

Figures for people are rounded in one place, :mod:`controller.report.numbers` (``human``, ``fmt``),
which the run's terminal summary uses too; run.json and the CSVs keep full precision.

Helpers for the recorder: :func:`controller.report.machine.machine_info` (run.json ``machine``) and
:func:`controller.report.cyclictest.start_cyclictest` / :func:`finish_cyclictest` (the machine's own
latency measured beside the loop).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import budget, canbus, verdict
from .cyclictest import finish_cyclictest, load_cyclictest, start_cyclictest
from .figures import draw_all
from .html import render_html
from .load import RunData, load_run
from .machine import machine_info
from .markdown import render_markdown
from .sections import HISTOGRAM_TEXT_FILE, SECTION_TITLES, build_document

REPORT_MD = "report.md"
REPORT_HTML = "report.html"


@dataclass
class ReportResult:
    """Where the report went and what it found."""

    run_dir: Path
    markdown: Path
    html: Path
    figures: dict[str, Path]
    problems: list[str] = field(default_factory=list)  # missing / damaged files, figures not drawn
    summary: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"run_dir": str(self.run_dir), "report_md": str(self.markdown), "report_html": str(self.html),
                "figures": sorted(str(p) for p in self.figures.values()), "problems": self.problems,
                **self.summary}


def write_report(run_dir: str | Path, figures: bool = True) -> ReportResult:
    """(Re)write ``report.md``, ``report.html``, the figures and ``lateness_histogram.txt`` of a run folder.

    ``figures=False`` skips matplotlib (tables only). Raises InputError when ``run_dir`` is not a run
    folder; a folder with missing or damaged files still gets a report, listing what is missing.
    """
    data: RunData = load_run(run_dir)
    path = data.run_dir
    machine = load_cyclictest(path)
    figs, fig_problems = draw_all(data, path, machine) if figures else ({}, [])
    late = budget.lateness(data)
    (path / HISTOGRAM_TEXT_FILE).write_text(late.histogram_text() + "\n", encoding="utf-8")
    doc = build_document(data, figs, machine, fig_problems)
    md = path / REPORT_MD
    md.write_text(render_markdown(doc, path), encoding="utf-8")
    html = path / REPORT_HTML
    html.write_text(render_html(doc), encoding="utf-8")
    summary = {"verdict": verdict.to_dict(verdict.verdict(data)),
               "budget": budget.summary_dict(data), "can": canbus.summary_dict(data),
               "cyclictest": machine.to_dict() if machine else None}
    return ReportResult(path, md, html, figs, data.problems + fig_problems, summary)


__all__ = ["write_report", "ReportResult", "load_run", "RunData", "machine_info", "start_cyclictest",
           "finish_cyclictest", "load_cyclictest", "SECTION_TITLES", "REPORT_MD", "REPORT_HTML"]
