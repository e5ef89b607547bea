"""The run report: content from the fixture run folder, and damaged run folders (no traceback)."""

from __future__ import annotations

import csv
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.records import STAGES
from controller.report import SECTION_TITLES, write_report
from controller.report.cyclictest import (cyclictest_path, finish_cyclictest, parse_cyclictest,
                                          start_cyclictest)
from controller.report.figures import FIGURES
from controller.report.load import load_run
from controller.report.machine import machine_info
from protocol.errors import InputError

FIXTURE = Path(__file__).parent / "fixtures" / "run_small"
PYTHON = sys.executable


def _copy(tmp_path: Path, name: str = "run") -> Path:
    dst = tmp_path / name
    shutil.copytree(FIXTURE, dst)
    for p in dst.glob("report.*"):
        p.unlink()
    for p in dst.glob("fig_*.png"):
        p.unlink()
    return dst


def _section(md: str, title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", md, flags=re.S | re.M)
    assert m, f"section {title!r} missing"
    return m.group(1)


def _table_rows(text: str) -> dict[str, list[str]]:
    rows = {}
    for line in text.splitlines():
        if line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = cells[1:]
    return rows


def _read_csv_independently(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows]) for k in rows[0]}


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    run = _copy(tmp_path_factory.mktemp("report"))
    result = write_report(run)
    return run, result, result.markdown.read_text(), result.html.read_text()


def test_every_section_is_in_both_reports(report):
    _run, result, md, html = report
    for title in SECTION_TITLES:
        assert re.search(rf"^## {re.escape(title)}$", md, flags=re.M), title
        assert f">{title}</h2>" in html, title
    assert result.problems == []
    assert "None: run.json, cycles.csv, events.jsonl and can.log were all read completely." in md


def test_figures_are_png_files_and_embedded_in_the_html(report):
    run, result, md, html = report
    assert set(result.figures) == {name for name, _, _ in FIGURES}
    for name in result.figures:
        data = (run / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"]({name})" in md
    assert html.count('src="data:image/png;base64,') == len(FIGURES)
    assert "<img" in html and 'src="fig_' not in html  # self-contained: no file references


def test_budget_table_matches_the_records(report):
    run, _result, md, _html = report
    cycles = _read_csv_independently(run / "cycles.csv")
    rows = _table_rows(_section(md, "Budget"))
    budgets = json.loads((run / "run.json").read_text())["budgets_us"]
    for stage in STAGES + ("cycle",):
        v = cycles[f"t_{stage}_us"]
        n, vmin, p50, p99, p999, vmax, budget, over = rows[stage][:8]
        assert int(n) == v.size
        expected = [v.min(), np.percentile(v, 50), np.percentile(v, 99), np.percentile(v, 99.9), v.max()]
        for shown, exp in zip((vmin, p50, p99, p999, vmax), expected):
            assert abs(float(shown) - exp) <= 0.05 + 1e-9, (stage, shown, exp)
        assert float(budget) == budgets[stage]
        assert int(over) == int(np.sum(v > budgets[stage]))


def test_lateness_summary_histogram_and_overruns(report):
    run, _result, md, _html = report
    cycles = _read_csv_independently(run / "cycles.csv")
    late = cycles["lateness_us"]
    sec = _section(md, "Lateness")
    line = re.search(r"^T: 0 \(.*\) P:\s*(\S+) I:(\d+) C:\s*(\d+) Min:\s*(\d+) Act:\s*(\d+) Avg:\s*(\d+) Max:\s*(\d+)$",
                     sec, flags=re.M)
    assert line, sec[:400]
    prio, interval, c, vmin, act, avg, vmax = line.groups()
    assert (prio, int(interval), int(c)) == ("50", 4000, late.size)
    assert (int(vmin), int(act), int(avg), int(vmax)) == tuple(round(x) for x in (late.min(), late[-1], late.mean(), late.max()))
    # the cyclictest-style histogram: 1 us buckets of floor(lateness)
    hist = dict(re.findall(r"^(\d{6}) (\d{6})$", (run / "lateness_histogram.txt").read_text(), flags=re.M))
    counts = np.bincount(np.floor(late).astype(int))
    assert {int(k): int(v) for k, v in hist.items()} == {k: int(n) for k, n in enumerate(counts) if n}
    over = _table_rows(_section(md, "Lateness"))
    assert over["periods skipped"] == [str(int(np.nansum(cycles["skipped"])))]
    assert over["cycles whose compute time exceeded the period"] == [str(int(np.sum(cycles["t_cycle_us"] > 4000)))]
    assert "**Not available**" in sec


def test_iterations_can_motion_events_machine(report):
    run, _result, md, _html = report
    cycles = _read_csv_independently(run / "cycles.csv")
    it = _table_rows(_section(md, "Iteration budgets"))
    assert it["QP"][2:5] == [str(int(cycles["qp_iterations"].max())), "25", str(int(np.sum(cycles["qp_iterations"] >= 25)))]
    # the IPK's cap is on its allocate+finish rounds (ipk_outer), not on the per-cable Newton count
    assert it["IPK rounds (allocate+finish)"][3:5] == ["3", str(int(np.sum(cycles["ipk_outer"] >= 3)))]
    assert it["IPK Newton (largest per cable)"][3] == "-"
    fb = int(np.sum(cycles["qp_fallback"] > 0))
    assert f"**{fb}** cycles" in _section(md, "Iteration budgets")
    can = _section(md, "CAN")
    rows = _table_rows(can)
    # SYNC + 4 RPDO (6 B) + 4 TPDO (8 B), worst case: 55 + 4 (55 + 60) + 4 (55 + 80) = 1055 bits at 250 Hz
    assert rows["worst-case stuffing"][1] == "26.4"
    # the fixture lost one TPDO of drive 3: its age went to 2 and one SYNC period holds none
    assert rows["3"][3] == "2" and rows["3"][6] == "1"
    assert rows["1"][3] == "1" and rows["1"][6] == "0"
    assert "Frames lost: **1** TPDOs and **0** RPDOs missing from their periods; **0** frames refused" in can
    motion = _table_rows(_section(md, "Motion"))
    err = np.sqrt(sum((cycles[f"true_{a}"] - cycles[f"desired_{a}"]) ** 2 for a in "xyz")) * 1e3
    assert float(motion["tracking (true - desired)"][2]) == pytest.approx(err.max(), abs=0.006)
    ev = _table_rows(_section(md, "Events"))
    assert ev["state"] == ["12"] and ev["overrun"] == ["1"]
    mach = _section(md, "Machine and software")
    assert "**PREEMPT_RT**" in mach and "SCHED_FIFO" in mach and "algae harvesting robot" in mach


def _report_md(run: Path) -> tuple[str, object]:
    result = write_report(run, figures=False)
    return result.markdown.read_text(), result


def test_missing_cycles_csv_is_reported(tmp_path):
    run = _copy(tmp_path)
    (run / "cycles.csv").unlink()
    result = write_report(run)  # with figures: those without data are left out, none raises
    md = result.markdown.read_text()
    assert "cycles.csv is missing" in _section(md, "Missing or damaged files")
    assert all(f"## {t}" in md for t in SECTION_TITLES)
    assert "No cycle rows" in _section(md, "Budget")
    assert "fig_stages.png" not in result.figures and "fig_busload.png" in result.figures


def test_truncated_cycles_csv_drops_the_partial_row(tmp_path):
    run = _copy(tmp_path)
    text = (run / "cycles.csv").read_text()
    (run / "cycles.csv").write_text(text[: len(text) - 40])  # cut inside the last row
    md, result = _report_md(run)
    assert any("cycles.csv is truncated" in p for p in result.problems)
    assert "cycles.csv is truncated" in _section(md, "Missing or damaged files")
    assert _table_rows(_section(md, "Budget"))["cycle"][0] == "199"


def test_missing_events_and_can_log_are_reported(tmp_path):
    run = _copy(tmp_path)
    (run / "events.jsonl").unlink()
    (run / "can.log").unlink()
    md, _ = _report_md(run)
    missing = _section(md, "Missing or damaged files")
    assert "events.jsonl is missing" in missing and "can.log is missing" in missing
    assert "No events recorded." in _section(md, "Events")
    assert "No frames in can.log" in _section(md, "CAN")


def test_empty_can_log_and_truncated_events(tmp_path):
    run = _copy(tmp_path)
    (run / "can.log").write_text("")
    ev = (run / "events.jsonl").read_text()
    (run / "events.jsonl").write_text(ev[:-15])
    md, _ = _report_md(run)
    missing = _section(md, "Missing or damaged files")
    assert "can.log holds no frames" in missing
    assert "events.jsonl is truncated" in missing


def test_corrupt_and_incomplete_run_json(tmp_path):
    run = _copy(tmp_path)
    (run / "run.json").write_text('{"run_id": "x", "rate_hz": 25')
    md, _ = _report_md(run)
    assert "run.json is not valid JSON" in _section(md, "Missing or damaged files")
    # the period then comes from the t_s grid of cycles.csv
    assert "period 4000.0 us" in _section(md, "Budget")
    obj = json.loads((FIXTURE / "run.json").read_text())
    for key in ("budgets_us", "machine", "bitrate_bit_s"):
        del obj[key]
    (run / "run.json").write_text(json.dumps(obj))
    md, _ = _report_md(run)
    assert "run.json lacks the keys bitrate_bit_s, budgets_us, machine" in md
    assert "The machine was not recorded in run.json." in md


def test_loader_refuses_what_is_not_a_run_folder(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_run(tmp_path / "nope")
    with pytest.raises(InputError, match="not a run folder"):
        load_run(tmp_path)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-m", "controller", "report", *args], capture_output=True, text=True, timeout=120)


def test_cli_exit_codes(tmp_path):
    p = _cli(str(tmp_path / "nope"))
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "does not exist" in p.stderr
    p = _cli(str(tmp_path))
    assert p.returncode == 2 and "not a run folder" in p.stderr
    run = _copy(tmp_path)
    (run / "can.log").unlink()
    p = _cli(str(run), "--json", "--no-figures")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["problems"] == ["can.log is missing"]
    assert out["budget"]["stages"]["cycle"]["n"] == 200


CYCLICTEST_OUTPUT = """# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000001 000000
000002 000500
000003 000400
000004 000090
000005 000005
000007 000000
# Total: 000001000
# Min Latencies: 00002
# Avg Latencies: 00003
# Max Latencies: 01200
# Histogram Overflows: 00005
# Histogram Overflow at cycle number:
# Thread 0: 00017 00260 00463 00464 00465
"""


def test_parse_cyclictest_histogram():
    r = parse_cyclictest(CYCLICTEST_OUTPUT)
    assert (r.min_us, r.avg_us, r.max_us, r.overflows, r.total) == (2, 3, 1200, 5, 1000)
    assert r.histogram[2:6].tolist() == [500, 400, 90, 5]
    assert r.percentile_us(50) == 2 and r.percentile_us(90) == 3
    assert r.to_dict()["p99_us"] == 4
    assert parse_cyclictest("cyclictest: unable to change scheduling policy\n") is None


def test_machine_latency_beside_the_loop_as_a_ratio(tmp_path):
    run = _copy(tmp_path)
    (run / "cyclictest.txt").write_text(CYCLICTEST_OUTPUT)
    md, result = _report_md(run)
    sec = _section(md, "Lateness")
    rows = _table_rows(sec.split("The machine's own latency")[1])
    late = _read_csv_independently(run / "cycles.csv")["lateness_us"]
    assert float(rows["max"][1]) == 1200.0
    assert float(rows["max"][2]) == pytest.approx(late.max() / 1200.0, abs=0.006)
    assert float(rows["p50"][2]) == pytest.approx(np.percentile(late, 50) / 2.0, abs=0.006)
    assert result.summary["cyclictest"]["max_us"] == 1200.0


@pytest.mark.skipif(cyclictest_path() is None, reason="cyclictest (rt-tests) not installed")
def test_cyclictest_runs_in_the_background(tmp_path):
    handle = start_cyclictest(tmp_path, duration_s=1, interval_us=1000)
    summary = finish_cyclictest(handle)
    assert summary["available"] is True, summary
    assert summary["total"] > 100 and summary["min_us"] <= summary["avg_us"] <= summary["max_us"]
    assert parse_cyclictest((tmp_path / "cyclictest.txt").read_text()).total == summary["total"]


def test_cyclictest_missing_is_said(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))
    summary = finish_cyclictest(start_cyclictest(tmp_path, duration_s=1, interval_us=1000))
    assert summary == {"available": False, "reason": "cyclictest (Debian package rt-tests) is not on PATH"}


def test_machine_info_records_kernel_and_versions():
    info = machine_info()
    assert isinstance(info["preempt_rt"], bool) and info["kernel"]
    assert info["packages"]["numpy"] == np.__version__
    assert info["scheduling"]["policy"].startswith("SCHED_")
    json.dumps(info)


def test_loader_reads_what_the_recorder_writes(tmp_path):
    """The report's loader against controller.recorder's own files (not the fixture generator's)."""
    import can

    from controller.records import CYCLE_COLUMNS, RUN_JSON_KEYS
    from controller.recorder import Recorder

    rec = Recorder(tmp_path / "run", capacity=64)
    idx = {c: i for i, c in enumerate(CYCLE_COLUMNS)}
    for k in range(10):
        row = np.full(len(CYCLE_COLUMNS), np.nan)
        row[idx["cycle"]], row[idx["period_index"]], row[idx["t_s"]] = k, k, k * 0.004
        row[idx["lateness_us"]], row[idx["t_cycle_us"]] = 3.5 + k, 100.0 + k
        rec.push(row)
        rec.can_frame(can.Message(timestamp=100.0 + k * 0.004, arbitration_id=0x080, data=b"", is_extended_id=False,
                                  is_rx=False, channel="vcan0"))
        rec.can_frame(can.Message(timestamp=100.0 + k * 0.004 + 1e-4, arbitration_id=0x181, data=bytes(8),
                                  is_extended_id=False, channel="vcan0"))
    rec.event(0.0, 0, "start")
    rec.write_run_json(**{k: None for k in RUN_JSON_KEYS} | {"rate_hz": 250.0, "period_us": 4000.0})
    rec.close()
    data = load_run(tmp_path / "run")
    assert data.problems == []
    assert data.n_cycles == 10 and np.allclose(data.col("t_cycle_us"), 100.0 + np.arange(10))
    assert np.isnan(data.col("est_x")).all()
    assert len(data.frames) == 20 and int((~data.frames.rx).sum()) == 10
    assert data.events[0]["kind"] == "start"
