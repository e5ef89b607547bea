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
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.loop.records import STAGES
from controller.report import SECTION_TITLES, write_report
from controller.report.cyclictest import (cyclictest_path, finish_cyclictest, parse_cyclictest,
                                          start_cyclictest)
from controller.report.figures import FIGURES, TRUTH_FIGURES
from controller.report.load import load_run
from controller.report.machine import machine_info
from protocol.errors import InputError

# Recorded embedded runs (tests/fixtures/record_run_small.py re-records them): run_small is 250 Hz
# paced with one TPDO of drive 3 dropped through the rig's fault hook at cycle DROP_CYCLE; run_lost is
# 100 Hz lockstep where drive 3 stops sending TPDOs and supervision faults the run.
FIXTURE = Path(__file__).parent / "fixtures" / "run_small"
FIXTURE_LOST = Path(__file__).parent / "fixtures" / "run_lost"
DROP_CYCLE, LOST_NODE = 100, 3
PYTHON = sys.executable


def _run_json(run: Path) -> dict:
    return json.loads((run / "run.json").read_text())


def _events(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines() if line]


def _pdo_counts(run: Path, cob_base: int, node: int) -> tuple[int, int, int]:
    """(PDOs logged, SYNC periods without the node's PDO, PDOs fewer than periods) between its first
    and last PDO, from can.log parsed here (candump -l lines), not by the report's loader."""
    sync, pdo = [], []
    for line in (run / "can.log").read_text().splitlines():
        ts, _ch, frame = line.split()[:3]
        can_id = int(frame.split("#")[0], 16)
        if can_id == 0x080:
            sync.append(float(ts.strip("()")))
        elif can_id == cob_base + node:
            pdo.append(float(ts.strip("()")))
    k = np.searchsorted(np.array(sync), np.array(pdo), side="right") - 1
    k = k[k >= 0]
    span = k.max() - k.min() + 1
    return len(pdo), int(span - np.unique(k).size), int(span - k.size)


def _copy(tmp_path: Path, name: str = "run", src: Path = FIXTURE) -> Path:
    dst = tmp_path / name
    shutil.copytree(src, dst)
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


def _controlled(cycles: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The rows of the cycles that controlled the drives: phase not ``done`` (4), which the budget
    counts apart (the last cycle here)."""
    keep = cycles["phase"] != 4
    return {k: v[keep] for k, v in cycles.items()}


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
    # the fixture predates the plant's truth columns (mass_true_kg): the truth figures are absent
    assert set(result.figures) == {name for name, _, _ in FIGURES} - TRUTH_FIGURES
    for name in result.figures:
        data = (run / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"]({name})" in md
    assert html.count('src="data:image/png;base64,') == len(FIGURES) - len(TRUTH_FIGURES)
    assert "<img" in html and 'src="fig_' not in html  # self-contained: no file references


def test_budget_table_matches_the_records(report):
    run, _result, md, _html = report
    every = _read_csv_independently(run / "cycles.csv")
    cycles = _controlled(every)
    assert every["phase"][-1] == 4 and cycles["phase"].size == every["phase"].size - 1
    rows = _table_rows(_section(md, "Budget"))
    meta = _run_json(run)
    budgets = meta["budgets_us"] | {"cycle": meta["budgets_us"].get("cycle", meta["period_us"])}
    assert cycles["t_cycle_us"].size > 100 and np.ptp(cycles["t_cycle_us"]) > 0  # a real, varied recording
    for stage in STAGES + ("cycle",):
        if f"t_{stage}_us" not in cycles:
            # a stage added after this recording (t_safety_us): its row says it has no statistics
            assert rows[stage][:6] == ["0", "-", "-", "-", "-", "-"], (stage, rows[stage])
            continue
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
    cycles = _controlled(_read_csv_independently(run / "cycles.csv"))
    late = cycles["lateness_us"]
    sec = _section(md, "Lateness")
    line = re.search(r"^T: 0 \(.*\) P:\s*(\S+) I:(\d+) C:\s*(\d+) Min:\s*(\d+) Act:\s*(\d+) Avg:\s*(\d+) Max:\s*(\d+)$",
                     sec, flags=re.M)
    assert line, sec[:400]
    prio, interval, c, vmin, act, avg, vmax = line.groups()
    rt = _run_json(run)["realtime"]
    assert (prio, int(interval), int(c)) == (str(rt["priority"]) if rt["sched_fifo"] else "0", 4000, late.size)
    assert late.max() > 0  # paced: the machine's own lateness, not lockstep zeros
    assert (int(vmin), int(act), int(avg), int(vmax)) == tuple(round(x) for x in (late.min(), late[-1], late.mean(), late.max()))
    # the cyclictest-style histogram: 1 us buckets of floor(lateness)
    hist = dict(re.findall(r"^(\d{6}) (\d{6})$", (run / "lateness_histogram.txt").read_text(), flags=re.M))
    # buckets up to the period (4000 us); later wake-ups count as overflows, as in cyclictest -h
    counts = np.bincount(np.floor(late).astype(int))
    assert {int(k): int(v) for k, v in hist.items()} == {k: int(n) for k, n in enumerate(counts[:4000]) if n}
    overflows = int(np.sum(late >= 4000))
    assert f"# Histogram Overflows: {overflows:05d}" in (run / "lateness_histogram.txt").read_text()
    over = _table_rows(_section(md, "Lateness"))
    skipped = int(np.nansum(cycles["skipped"]))
    assert skipped > 0  # the recording keeps only runs with an overrun (record_run_small.py)
    assert over["periods skipped"] == [str(skipped)]
    assert over["cycles after skipped periods"] == [str(int(np.sum(cycles["skipped"] > 0)))]
    assert over["overrun events"] == [str(sum(e["kind"] == "overrun" for e in _events(run)))]
    assert over["cycles whose compute time exceeded the period"] == [str(int(np.sum(cycles["t_cycle_us"] > 4000)))]
    assert "**Not available**" in sec


def test_iterations_can_motion_events_machine(report):
    run, _result, md, _html = report
    cycles = _read_csv_independently(run / "cycles.csv")
    caps = _run_json(run)["iteration_caps"]
    it = _table_rows(_section(md, "Iteration budgets"))
    qp = cycles["qp_iterations"][np.isfinite(cycles["qp_iterations"])]
    assert it["QP"][2:5] == [str(int(qp.max())), str(caps["qp"]), str(int(np.sum(qp >= caps["qp"])))]
    # the IPK's cap is on its allocate+finish rounds (ipk_outer), not on the per-cable Newton count
    outer = cycles["ipk_outer"][np.isfinite(cycles["ipk_outer"])]
    assert it["IPK rounds (allocate+finish)"][3:5] == [str(caps["ipk_outer"]), str(int(np.sum(outer >= caps["ipk_outer"])))]
    assert it["IPK Newton (largest per cable)"][3] == "-"
    assert it["FPK"][3] == str(caps["fpk"])
    fb = int(np.sum(cycles["qp_fallback"] > 0))
    assert f"**{fb}** cycles" in _section(md, "Iteration budgets")
    can = _section(md, "CAN")
    rows = _table_rows(can)
    # SYNC + 4 RPDO (6 B) + 4 TPDO (8 B), worst case: 55 + 4 (55 + 60) + 4 (55 + 80) = 1055 bits at 250 Hz
    assert rows["worst-case stuffing"][1] == "26.4"
    # drive 3 dropped its TPDO of cycle DROP_CYCLE (the rig's fault hook): the loop saw it one cycle old
    age = {i: cycles[f"tpdo_age_{i}"][cycles["cycle"] == DROP_CYCLE][0] for i in range(1, 5)}
    assert age[LOST_NODE] >= 1
    lost_total = 0
    for node in range(1, 5):
        a = cycles[f"tpdo_age_{node}"]
        logged, missing, lost = _pdo_counts(run, 0x180, node)
        lost_total += lost
        # age max, stale cycles (age > 0: no fresh TPDO that cycle), TPDOs logged, periods missing, lost
        assert rows[str(node)][3:8] == [str(int(np.nanmax(a))), str(int(np.sum(a > 0))), str(logged),
                                        str(missing), str(lost)]
    assert _pdo_counts(run, 0x180, LOST_NODE)[2] >= 1 and lost_total >= 1
    assert f"Frames lost: **{lost_total}** TPDOs and **0** RPDOs never logged; **0** frames refused" in can
    motion = _table_rows(_section(md, "Motion"))
    err = np.sqrt(sum((cycles[f"true_{a}"] - cycles[f"desired_{a}"]) ** 2 for a in "xyz")) * 1e3
    assert float(motion["tracking (true - desired)"][2]) == pytest.approx(np.nanmax(err), abs=0.006)
    ev = _table_rows(_section(md, "Events"))
    kinds = [e["kind"] for e in _events(run)]
    assert ev["state"] == [str(kinds.count("state"))] and ev["overrun"] == [str(kinds.count("overrun"))]
    mach = _section(md, "Machine and software")
    meta = _run_json(run)
    assert ("**PREEMPT_RT**" in mach) == meta["realtime"]["preempt_rt"]
    assert ("**SCHED_FIFO**" in mach) == meta["realtime"]["sched_fifo"]
    assert meta["machine"]["cpu"] in mach and "algae harvesting robot" in mach


def test_a_fallback_is_reported_with_its_time(tmp_path):
    """No recorded run falls back (the rig cannot make the QP fail): a documented minimal edit of the
    recorded files marks one cycle as a QP fallback at its cap, with the loop's fallback event."""
    run = _copy(tmp_path)
    with open(run / "cycles.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    cap = _run_json(run)["iteration_caps"]["qp"]
    row = rows[50]
    row |= {"qp_fallback": "1", "qp_iterations": str(cap)}
    with open(run / "cycles.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    with open(run / "events.jsonl", "a") as fh:
        fh.write(json.dumps({"t_s": float(row["t_s"]), "cycle": int(row["cycle"]), "kind": "fallback", "node": None,
                             "detail": {"status": "max iterations"}}) + "\n")
    md, _ = _report_md(run)
    sec = _section(md, "Iteration budgets")
    assert f"**1** cycles, at {float(row['t_s']):.3f} s (cycle {row['cycle']}); 1 fallback events." in sec
    assert _table_rows(sec)["QP"][3:5] == [str(cap), "1"]


def test_report_of_a_run_stopped_by_a_lost_drive(tmp_path):
    """run_lost: drive 3 stopped sending TPDOs; supervision faulted the run and quick-stopped all drives."""
    run = _copy(tmp_path, src=FIXTURE_LOST)
    result = write_report(run)
    md = result.markdown.read_text()
    assert result.problems == [] and "fig_events.png" in result.figures
    faults = [e for e in _events(run) if e["kind"] == "fault"]
    assert len(faults) == 1 and faults[0]["node"] == LOST_NODE
    ev = _section(md, "Events")
    assert _table_rows(ev)["fault"] == ["1"] and _table_rows(ev)["quick_stop"] == ["1"]
    assert faults[0]["detail"]["reason"] in ev
    assert "| stop reason | fault | - |" in _section(md, "Run")
    assert "| stop_reason | fault |" in _section(md, "Appendix: the summary as recorded")
    cycles = _read_csv_independently(run / "cycles.csv")
    rows = _table_rows(_section(md, "CAN"))
    # drive 3's TPDOs end at the fault, the others' go on through the controlled stop
    logged = {n: _pdo_counts(run, 0x180, n)[0] for n in range(1, 5)}
    assert all(rows[str(n)][5] == str(logged[n]) for n in logged)
    assert logged[LOST_NODE] < min(v for n, v in logged.items() if n != LOST_NODE)
    assert rows[str(LOST_NODE)][3] == str(int(np.nanmax(cycles[f"tpdo_age_{LOST_NODE}"])))
    assert int(rows[str(LOST_NODE)][3]) > 100 and int(rows["1"][3]) <= 1
    # a lockstep run: no lateness to speak of, and no load over can.log's (faster than real) clock
    assert "**Lockstep run**" in _section(md, "Lateness")
    assert "Mean over the whole log" not in _section(md, "CAN") and result.summary["can"]["bus_load"]["mean_percent_exact"] is None


def test_a_paced_run_has_no_lockstep_notes(report):
    _run, result, md, _html = report
    assert "Lockstep" not in _section(md, "Lateness")
    assert "Mean over the whole log's span (exact)" in _section(md, "CAN")
    assert result.summary["can"]["bus_load"]["mean_percent_exact"] > 0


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
    n = len(_read_csv_independently(FIXTURE / "cycles.csv")["cycle"])
    assert _table_rows(_section(md, "Budget"))["cycle"][0] == str(n - 1)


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
    every = _read_csv_independently(FIXTURE / "cycles.csv")
    assert out["budget"]["stages"]["cycle"]["n"] == len(_controlled(every)["cycle"]) == len(every["cycle"]) - 1
    assert out["budget"]["cycles_stopped"] == 1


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
    """The report's loader against controller.loop.recorder's own files (not the fixture generator's)."""
    import can

    from controller.loop.records import CYCLE_COLUMNS, RUN_JSON_KEYS
    from controller.loop.recorder import Recorder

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


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.integers(0, (1 << 29) - 1), st.binary(min_size=0, max_size=8)),
                min_size=1, max_size=40))
def test_batched_exact_stuffing_equals_the_per_frame_count(frames):
    """The report's batched bit count is protocol.busload.frame_bits_exact, frame by frame."""
    from controller.report.canbus import exact_bits
    from controller.report.load import CanFrames
    from protocol.busload import frame_bits_exact

    ids = [i if ext else i & 0x7FF for ext, i, _ in frames]
    fr = CanFrames(t_s=np.arange(len(frames), dtype=float), can_id=np.array(ids), data=[d for _, _, d in frames],
                   extended=np.array([ext for ext, _, _ in frames]), rx=np.zeros(len(frames), dtype=bool))
    expected = [frame_bits_exact(i, d, ext) for i, (ext, _, d) in zip(ids, frames)]
    assert exact_bits(fr).tolist() == expected
