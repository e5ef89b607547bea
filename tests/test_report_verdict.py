"""The report opens with its verdict: the first table of report.md (and of report.html) says how the run
ended, how well it tracked, whether the cycle fitted its period, the overruns and the faults, each
marked against the bound the run folder records; the rest of the summary follows grouped by topic,
nothing dropped.

Run folders: tests/fixtures/run_small (finished, paced, 250 Hz) and run_lost (stopped by a lost drive)
were recorded on 2026-12-12, before the safety counters, the fault kinds and the plant's truth
columns existed; run_dynamic (finished, dynamic plant) and run_estimator_fault (stopped by an
``estimator`` fault: load cell 2 reads 20 % high) were recorded on 2026-12-23 by main at 10705c7,
before the verdict existed, with

    cablebot run --lockstep --duration 1.5 --no-report --run-id run_dynamic
    cablebot run --lockstep --duration 10 --plant-set winch.2.load_cell_gain=1.2 --no-report \\
        --run-id run_estimator_fault

(the four files the recorder writes, no report). Every expected figure below is recomputed from the
recorded files, not read from the report's own code.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from controller.report import write_report
from controller.report.numbers import human

FIXTURES = Path(__file__).parent / "fixtures"
FINISHED = ("run_small", "run_dynamic")
FAULTED = ("run_lost", "run_estimator_fault")
VERDICT_ITEMS = ("Outcome", "Tracking error", "Estimate error", "Cycle compute", "Overruns", "Worst stage",
                 "Faults and safety", "CAN", "Payload", "Plant", "Machine", "Real-time grant")


def _copy(tmp_path: Path, name: str) -> Path:
    dst = tmp_path / name
    shutil.copytree(FIXTURES / name, dst)
    for p in list(dst.glob("report.*")) + list(dst.glob("fig_*.png")):
        p.unlink()
    return dst


def _meta(run: Path) -> dict:
    return json.loads((run / "run.json").read_text())


def _cycles(run: Path) -> dict[str, np.ndarray]:
    lines = (run / "cycles.csv").read_text().splitlines()
    head = lines[0].split(",")
    cells = [ln.split(",") for ln in lines[1:] if ln]
    return {h: np.array([float(c[i]) if c[i] not in ("",) else np.nan for c in cells]) for i, h in enumerate(head)}


def first_table(md: str) -> tuple[list[str], dict[str, list[str]], str]:
    """(header cells, item -> [mark, value, bound], the text before the table) of report.md's first table."""
    lines = md.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    end = next((i for i in range(start, len(lines)) if not lines[i].startswith("|")), len(lines))
    rows = [[c.strip() for c in ln.strip("|").split(" | ")] for ln in lines[start:end]]
    assert set(lines[start + 1]) <= set("|-"), "a Markdown table: header, rule, rows"
    body = {r[1]: [r[0], r[2], r[3]] for r in rows[2:]}
    assert len(body) == len(rows) - 2, "one row per item"
    return rows[0], body, "\n".join(lines[:start])


@pytest.fixture(scope="module")
def reports(tmp_path_factory) -> dict[str, tuple[Path, object, str, str]]:
    """The report of each fixture, tables only (the figures cost seconds each: one test draws them)."""
    out = {}
    for name in FINISHED + FAULTED:
        run = _copy(tmp_path_factory.mktemp(name), name)
        result = write_report(run, figures=False)
        out[name] = (run, result, result.markdown.read_text(), result.html.read_text())
    return out


@pytest.mark.parametrize("name", FINISHED + FAULTED)
def test_the_first_table_is_the_verdict_with_at_most_12_rows(reports, name):
    run, _result, md, _html = reports[name]
    head, rows, before = first_table(md)
    assert head == ["mark", "item", "this run", "bound"]
    assert len(rows) <= 12 and list(rows) == list(VERDICT_ITEMS)
    assert "## Verdict" in before and all(r[0] in ("PASS", "WARN", "FAIL", "-") for r in rows.values())
    # the headline before it carries the overall mark: the worst of the rows'
    overall = re.search(r"^\*\*(PASS|WARN|FAIL|-)\*\*: ", before, flags=re.M)
    assert overall, before
    marks = [r[0] for r in rows.values()]
    worst = next((m for m in ("FAIL", "WARN", "PASS") if m in marks), "-")
    assert overall.group(1) == worst


@pytest.mark.parametrize("name", FINISHED + FAULTED)
def test_the_verdict_names_outcome_tracking_cycle_time_overruns_and_faults(reports, name):
    run, _result, md, _html = reports[name]
    _head, rows, before = first_table(md)
    meta, cyc = _meta(run), _cycles(run)
    summary = meta["summary"]
    events = [json.loads(ln) for ln in (run / "events.jsonl").read_text().splitlines() if ln]
    faults = [e for e in events if e["kind"] == "fault"]
    mark, value, _bound = rows["Outcome"]
    if name in FINISHED:
        assert not faults and summary["stop_reason"] == "finished"
        assert mark == "PASS" and value.startswith("**finished**")
        assert "Finished (" in before
    else:
        assert faults and summary["stop_reason"] == "fault"
        f = faults[0]
        assert mark == "FAIL" and value.startswith("**stopped**")
        assert f["detail"]["reason"] in value and f"at cycle {f['cycle']}" in value
        if f["node"] is not None:
            assert f"of drive {f['node']}" in value
        if f["detail"].get("kind"):
            assert f"`{f['detail']['kind']}` fault" in value and f"`{f['detail']['kind']}` fault" in before
        assert rows["Faults and safety"][0] == "FAIL" and "**1 fault**" in rows["Faults and safety"][1]
    # tracking: the recorder's own rms / max (over the motion), rounded for people
    tr = summary["tracking_error_mm"]
    assert f"rms {human(tr['rms'])} mm, max {human(tr['max'])} mm" in rows["Tracking error"][1]
    if name in ("run_dynamic", "run_estimator_fault"):  # over the motion's rows (phase 1) since 2026-12-23
        err = np.sqrt(sum((cyc[f"true_{a}"] - cyc[f"desired_{a}"]) ** 2 for a in "xyz")) * 1e3
        assert tr["max"] == pytest.approx(np.nanmax(err[cyc["phase"] == 1]), abs=1e-3)
    # cycle compute against the period, recomputed from cycles.csv over the cycles that controlled the
    # drives (phase done, every drive stopped, is counted apart)
    t = cyc["t_cycle_us"][np.isfinite(cyc["t_cycle_us"]) & (cyc["phase"] != 4)]
    p50, p99 = np.percentile(t, [50, 99])
    period = meta["period_us"]
    value = rows["Cycle compute"][1]
    assert f"p50 {human(p50)}, p99 {human(p99)}, max {human(t.max())} us of a {human(period)} us period" in value
    assert f"p99 {100 * p99 / period:.0f} %" in value
    cap = meta["budgets_us"].get("cycle", period)
    assert rows["Cycle compute"][0] == ("PASS" if t.max() <= cap else "WARN" if p99 <= cap else "FAIL")
    # overruns and skipped periods, as the loop counted them
    ov = rows["Overruns"][1]
    assert ov.startswith(f"{summary['overruns']} overrun") and f"{summary['skipped_periods']} period" in ov
    assert int(re.search(r"(\d+) cycles? computed longer", ov).group(1)) == int(np.sum(t > period))


def test_a_paced_run_is_judged_on_its_overruns_and_real_time_grant(reports):
    run, _result, md, _html = reports["run_small"]
    rows = first_table(md)[1]
    summary, cyc = _meta(run)["summary"], _cycles(run)
    skipped = summary["skipped_periods"]
    assert skipped > 0  # the recording keeps only runs with an overrun (record_run_small.py)
    periods = len(cyc["cycle"]) + skipped
    assert rows["Overruns"][0] == ("WARN" if skipped <= 0.01 * periods else "FAIL")
    late = cyc["lateness_us"][cyc["phase"] != 4]   # (the controlled cycles: phase done apart)
    assert f"start lateness p99 {human(np.percentile(late, 99))} us" in rows["Overruns"][1]
    rt = _meta(run)["realtime"]
    assert rows["Real-time grant"][0] == ("PASS" if rt["sched_fifo"] and rt["mlockall"] else "WARN")
    assert rows["Machine"][0] == ("PASS" if rt["preempt_rt"] else "WARN")
    assert "not PREEMPT_RT" in rows["Machine"][1] or rt["preempt_rt"]


def test_a_lockstep_run_has_no_lateness_to_judge(reports):
    _run, _result, md, _html = reports["run_dynamic"]
    rows = first_table(md)[1]
    assert rows["Overruns"][0] == "-" and "**lockstep**" in rows["Overruns"][1]
    assert rows["Machine"][0] == "-" and rows["Real-time grant"][0] == "-"


def test_the_marks_follow_the_recorded_bounds(tmp_path):
    """The same recorded run, judged against edited bounds: the marks move with them."""
    run = _copy(tmp_path, "run_dynamic")
    meta = _meta(run)
    tr_max = meta["summary"]["tracking_error_mm"]["max"]
    cyc = _cycles(run)
    t = cyc["t_cycle_us"][cyc["phase"] != 4]
    robot = meta["robot"]

    def judge(**edit) -> dict[str, list[str]]:
        m = json.loads(json.dumps(meta))
        for path, v in edit.items():
            obj = m
            *head, last = path.split("__")
            for k in head:
                obj = obj[k]
            obj[last] = v
        (run / "run.json").write_text(json.dumps(m))
        return first_table(write_report(run, figures=False).markdown.read_text())[1]

    assert tr_max < robot["safety"]["encoder_tolerance_m"] * 1e3
    assert judge()["Tracking error"][0] == "PASS"
    rows = judge(robot__safety__encoder_tolerance_m=tr_max / 2e3)
    assert rows["Tracking error"][0] == "WARN" and f"pass <= {human(tr_max / 2)} mm" in rows["Tracking error"][2]
    rows = judge(robot__safety__encoder_tolerance_m=tr_max / 4e3, robot__drive__following_error_window_m=tr_max / 2e3)
    assert rows["Tracking error"][0] == "FAIL"
    # a cycle budget below the p99: fail; between p99 and max: warn
    p99 = float(np.percentile(t, 99))
    assert judge(budgets_us__cycle=p99 / 2)["Cycle compute"][0] == "FAIL"
    assert judge(budgets_us__cycle=(p99 + np.nanmax(t)) / 2)["Cycle compute"][0] == "WARN"
    # a stage budget below its max: the worst stage row names it and warns
    rows = judge(budgets_us__ipk=1.0)
    assert rows["Worst stage"][0] == "WARN" and rows["Worst stage"][1].startswith("`ipk`")
    # a bus limit below the recorded load fails the CAN row
    assert judge(robot__bus__max_load=0.01)["CAN"][0] == "FAIL"


def test_a_folder_older_than_the_safety_table_falls_back(reports):
    _run, _result, md, _html = reports["run_small"]
    rows = first_table(md)[1]
    assert "(default: not recorded)" in rows["Tracking error"][2]
    assert "safety counters not recorded" in rows["Faults and safety"][1]
    assert "plant kind not recorded" in rows["Plant"][1]


def test_a_run_without_its_summary_is_judged_from_its_events(tmp_path):
    """A run killed before it wrote its summary: the outcome from events.jsonl, else 'unknown'."""
    run = _copy(tmp_path, "run_estimator_fault")
    meta = _meta(run)
    meta["summary"] = None
    (run / "run.json").write_text(json.dumps(meta))
    rows = first_table(write_report(run, figures=False).markdown.read_text())[1]
    fault = next(json.loads(ln) for ln in (run / "events.jsonl").read_text().splitlines() if '"fault"' in ln)
    assert rows["Outcome"][0] == "FAIL" and fault["detail"]["reason"] in rows["Outcome"][1]
    # the tracking then comes from cycles.csv (the motion's rows)
    cyc = _cycles(run)
    tr = cyc["tracking_error_mm"][cyc["phase"] == 1]
    assert f"max {human(np.nanmax(tr))} mm" in rows["Tracking error"][1]
    events = [ln for ln in (run / "events.jsonl").read_text().splitlines() if '"fault"' not in ln
              and '"stop"' not in ln]
    (run / "events.jsonl").write_text("\n".join(events) + "\n")
    rows = first_table(write_report(run, figures=False).markdown.read_text())[1]
    assert rows["Outcome"][0] == "WARN" and rows["Outcome"][1].startswith("**unknown**")


@pytest.mark.parametrize("name", FINISHED + FAULTED)
def test_the_html_opens_with_the_verdict(reports, name):
    _run, _result, md, html = reports[name]
    body = html.split("<body>", 1)[1]
    banner = body.index('<div class="banner')
    table = body.index("<table")
    assert banner < table and body[table:].startswith('<table class="verdict">')  # the first table
    overall = re.search(r'<div class="banner v-(\w+)"><span class="mark m-\w+">(\w+)</span>', body)
    assert overall and overall.group(2) == re.search(r"^\*\*(\w+)\*\*: ", md, flags=re.M).group(1)
    # its marks, coloured by class, in the order of report.md's
    marks = re.findall(r'<tr><td><span class="mark (m-\w+)">', body[table:body.index("</table>", table)])
    assert [m[2:] for m in marks] == [r[0].lower() if r[0] != "-" else "info" for r in first_table(md)[1].values()]


def test_the_verdicts_figure_comes_first(tmp_path):
    """The first figure of both reports is the verdict's: tracking error, cycle compute against the period."""
    run = _copy(tmp_path, "run_estimator_fault")
    result = write_report(run)
    md, html = result.markdown.read_text(), result.html.read_text()
    assert (run / "fig_verdict.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert re.search(r'<img alt="([^"]+)"', html).group(1).startswith("The verdict")
    assert re.search(r"!\[[^\]]*\]\(([^)]+)\)", md).group(1) == "fig_verdict.png"
    assert html.index('<table class="verdict">') < html.index("<img") < html.index("<table>")
    # tracking error and cycle time are in it; the budget's and the errors' own figures come later
    assert md.index("fig_verdict.png") < md.index("fig_stages.png") < md.index("fig_errors.png")


@pytest.mark.parametrize("name", ("run_dynamic", "run_estimator_fault", "run_lost"))
def test_every_summary_key_is_shown_grouped_with_a_label_and_in_the_appendix(reports, name):
    run, _result, md, _html = reports[name]
    summary = _meta(run)["summary"]
    run_sec = md.split("\n## Run\n", 1)[1].split("\n## ", 1)[0]
    appendix = md.split("\n## Appendix: the summary as recorded\n", 1)[1].split("\n## ", 1)[0]

    def leaves(obj, prefix=""):
        if isinstance(obj, dict) and obj:
            for k, v in obj.items():
                yield from leaves(v, f"{prefix}{k}.")
        elif isinstance(obj, list) and obj and all(isinstance(x, dict) for x in obj):
            for i, x in enumerate(obj, start=1):
                yield from leaves(x, f"{prefix}{i}.")
        else:
            yield prefix.rstrip("."), obj

    keys = dict(leaves(summary))
    for key in keys:
        assert f"| {key} | " in appendix, key
    # grouped: no raw dotted key in the Run section's tables (each has a label), groups by topic
    for group in ("Configuration", "Timing", "Tracking and solvers", "Start-up times", "Safety counters"):
        assert f"### {group}" in run_sec, group
    assert "Other recorded figures" not in run_sec  # every key of these recorders has a label
    assert "| tracking error (true - desired pose) max | " in run_sec
    assert f"| cycle compute p99 | {human(summary['cycle_time_us']['p99'], 4)} | us |" in run_sec
    safety = summary.get("safety")
    if safety:
        # one table, a row per drive
        for node, n in safety["tpdo_rejected"].items():
            assert f"| {node} | {n} | {safety['tpdo_bad_length'][node]} |" in run_sec
        assert "tpdo_rejected" not in run_sec
        assert f"| cycles with a target clamped to the drives' speed and acceleration | " \
               f"{safety['targets_clamped_cycles']} | cycles |" in run_sec


def test_the_post_fault_bus_line_and_stopped_cycle_keys_have_labels(tmp_path):
    """The summary keys of today's recorder after a fault stop (post_fault.py's figures, every one of
    them), the bus lines and the stopped cycles' times are labelled, grouped, never raw keys."""
    from types import SimpleNamespace

    from controller.loop.post_fault import PostFaultRecording

    rec = PostFaultRecording(4)
    truth = SimpleNamespace(pose_m=np.array([1.0, 2.0, 0.5]), velocity_m_s=np.zeros(3),
                            tensions_tower_N=np.array([9e3, 0.0, 8e3, 7e3]), mass_kg=258.6)
    k = 0
    while k == 0 or rec.active:
        rec.step(k * 0.01, k * 0.01, 100 + k, True, truth)
        k += 1
    run = _copy(tmp_path, "run_dynamic")
    meta = _meta(run)
    meta["summary"]["post_fault"] = rec.summary()
    meta["summary"]["cycle_time_stopped_us"] = {"cycles": 101, "p50": 4501.0, "p99": 8578.0, "max": 10686.0}
    meta["summary"]["bus_lines"] = [{"name": "can0", "bitrate_bit_s": 1e6, "max_load": 0.6, "load_mean": 0.11,
                                     "load_max": 0.13, "bits_per_cycle_max": 1315, "drives": [1, 2, 3, 4]}]
    (run / "run.json").write_text(json.dumps(meta))
    md = write_report(run, figures=False).markdown.read_text()
    run_sec = md.split("## Appendix: the summary as recorded", 1)[0]
    assert "Other recorded figures" not in run_sec
    after = run_sec.split("### After the fault stop", 1)[1].split("\n#", 1)[0]
    assert "| outcome | at rest | - |" in after and "| lowest z (the pond's surface is z = 0) | 0.5 | m |" in after
    assert "| peak tension at each tower (cables 1..n) | [9000, 0, 8000, 7000] | N |" in after
    assert "| cycles with every drive stopped (not in the budget) | 101 | cycles |" in run_sec
    assert "| line 1: drives (node ids) | [1, 2, 3, 4] | - |" in run_sec


def test_the_weighing_keys_have_labels(tmp_path):
    """The summary's `weighing` of a --weighing rope-modes run (runner._weighing_summary's keys, every one
    of them) is labelled in the estimator's group, never raw keys."""
    from types import SimpleNamespace

    from controller.loop.runner import Controller

    w = SimpleNamespace(rebuilds=871, rebuild_failures=0, rebuild_waits=77, fpk_failures=0, releases=2,
                        last_rebuild_error="")
    fake = SimpleNamespace(opts=SimpleNamespace(weighing="rope-modes"), cycle=SimpleNamespace(weigher=w, mass_estimation=True))
    kept = {"mass_weighed_kg": np.array([258.6, 309.0]), "phase": np.array([1, 1])}
    summary = Controller._weighing_summary(fake, kept, np.array([True, True]))
    assert set(summary) == {"source", "mass_kg", "rebuilds", "rebuild_failures", "rebuild_waits", "fpk_failures",
                            "releases", "last_rebuild_error"}
    run = _copy(tmp_path, "run_dynamic")
    meta = _meta(run)
    meta["summary"]["weighing"] = summary
    (run / "run.json").write_text(json.dumps(meta))
    md = write_report(run, figures=False).markdown.read_text()
    run_sec = md.split("## Appendix: the summary as recorded", 1)[0]
    assert "Other recorded figures" not in run_sec
    assert "| weighing (the wrench's mass from) | rope-modes | - |" in run_sec
    assert "| weighing: releases (the mass taken to have changed) | 2 | - |" in run_sec
    assert "| weighing: mass at the end | 309 | kg |" in run_sec


def test_a_key_no_label_names_is_shown_under_its_raw_name(tmp_path):
    run = _copy(tmp_path, "run_dynamic")
    meta = _meta(run)
    meta["summary"]["brake_checks"] = {"passed": 4}
    (run / "run.json").write_text(json.dumps(meta))
    md = write_report(run, figures=False).markdown.read_text()
    other = md.split("### Other recorded figures\n", 1)[1].split("\n## ", 1)[0]
    assert "| `brake_checks.passed` | 4 |" in other
    assert "| brake_checks.passed | 4 |" in md.split("## Appendix: the summary as recorded", 1)[1]


def test_the_json_result_carries_the_verdict(reports):
    _run, result, md, _html = reports["run_estimator_fault"]
    v = result.to_dict()["verdict"]
    assert v["overall"] == "fail" and [r["item"] for r in v["rows"]] == list(VERDICT_ITEMS)
    assert v["rows"][0]["mark"] == "fail" and "estimator" in v["rows"][0]["value"]
    json.dumps(v)


@pytest.mark.slow
def test_a_run_recorded_now_opens_with_its_verdict(tmp_path):
    """A run of this code (not a fixture): its report, written with the run, opens with the verdict."""
    from controller.cli import main

    code = main(["run", "--lockstep", "--duration", "1", "--log-dir", str(tmp_path), "--run-id", "r"])
    assert code == 0
    md = (tmp_path / "r" / "report.md").read_text()
    rows = first_table(md)[1]
    assert list(rows) == list(VERDICT_ITEMS)
    assert rows["Outcome"][0] == "PASS" and rows["Faults and safety"][0] in ("PASS", "WARN")
    summary = _meta(tmp_path / "r")["summary"]
    assert f"max {human(summary['tracking_error_mm']['max'])} mm" in rows["Tracking error"][1]


def test_a_verdict_on_part_of_the_records_is_no_pass(tmp_path):
    """cycles.csv lost: the rows run.json can answer are still judged, the headline warns and says why."""
    run = _copy(tmp_path, "run_dynamic")
    (run / "cycles.csv").unlink()
    md = write_report(run, figures=False).markdown.read_text()
    _head, rows, before = first_table(md)
    summary = _meta(run)["summary"]
    assert rows["Outcome"][0] == "PASS" and f"{summary['cycles']} cycles" in rows["Outcome"][1]
    assert rows["Cycle compute"][0] == "-" and "no cycle times recorded" in rows["Cycle compute"][1]
    assert re.search(r"^\*\*WARN\*\*: .*records incomplete: cycles.csv is missing", before, flags=re.M)
