"""run.mcap read back with the `mcap` reader (issue 27).

- every message decodes as JSON and validates against the JSON schema its channel names;
- the state channel has one message per recorded cycle, in order;
- each cable polyline of the scene lies on the elastic catenary of the recorded length between the
  recorded pose and the tower top, to 1 mm, checked with catenary equations written here (Irvine's
  elastic catenary, solved with SciPy), not with the controller's solver; and that catenary's tower
  tension agrees with the recorded load cell (the estimate's cables are consistent with what was read);
- a file cut at any byte is readable, with the `mcap` package's stream reader, up to the last chunk
  wholly before the cut, and a process killed while recording leaves such a file;
- `cablebot report RUN_DIR --mcap` writes run.mcap for a folder recorded before it existed.

The runs come from the recorded fixture folders (tests/fixtures/run_small: 250 Hz, paced, with the
plant's truth; run_lost: a fault), fed through the recorder's own drain path.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message, Schema

import can

from controller.loop.mcap_log import mcap_log_for_run, mcap_process_for_run
from controller.loop.recorder import Recorder
from controller.report.load import load_run

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "run_small"
FIXTURE_LOST = ROOT / "tests" / "fixtures" / "run_lost"
PY = sys.executable

try:
    import jsonschema
except ImportError:  # pragma: no cover - the test extra has it
    jsonschema = None


def record(tmp_path: Path, fixture: Path = FIXTURE, **kw) -> tuple[Path, object]:
    """Feed a fixture folder's records through a Recorder with run.mcap (written by the child process,
    as the runner's), as the loop and the notifier do; returns (run_dir, RunData)."""
    data = load_run(fixture)
    robot = data.run["robot"]
    run_dir = tmp_path / "run"
    # the runner's writer: a child process fed by the drainer
    rec = Recorder(run_dir, data.columns, mcap=lambda d, cols: mcap_process_for_run(d, cols, robot, None, **kw))
    rec.start()
    block = np.column_stack([data.col(c) for c in data.columns])
    fr = data.frames
    for t, cid, payload, ext, rx in zip(fr.t_s, fr.can_id, fr.data, fr.extended, fr.rx):
        rec.can_frame(can.Message(timestamp=float(t), arbitration_id=int(cid), data=payload,
                                  is_extended_id=bool(ext), is_rx=bool(rx)))
    for e in data.events:
        rec.event(e["t_s"], e["cycle"], e["kind"], e["node"], e["detail"])
    for row in block:
        rec.push(row)
    rec.close()
    assert rec.mcap_error is None, rec.mcap_error
    return run_dir, data


def read_all(path: Path) -> tuple[dict[int, tuple[str, str, bytes]], list[tuple[str, Message]]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        out = []
        chans = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            chans[channel.id] = (channel.topic, schema.name, schema.data)
            out.append((channel.topic, message))
    return chans, out


def stream_messages(data: bytes) -> tuple[list[tuple[int, Message]], bool]:
    """Messages of a (possibly cut) MCAP file, read record by record with the `mcap` stream reader
    until the file ends; (messages, cut) where cut says a record was incomplete at the end."""
    msgs = []
    try:
        for rec in StreamReader(io.BytesIO(data), skip_magic=False).records:
            if isinstance(rec, Message):
                msgs.append((rec.channel_id, rec))
    except Exception:  # noqa: BLE001 - the cut record: what came before it is the point
        return msgs, True
    return msgs, False


# ---- schemas and counts ----------------------------------------------------------------------------
def test_every_message_validates_against_its_schema_and_state_is_one_per_cycle(tmp_path):
    run_dir, data = record(tmp_path)
    chans, msgs = read_all(run_dir / "run.mcap")
    topics = {t for t, _, _ in chans.values()}
    assert topics == {"/scene", "/scene/truth", "/state", "/timing", "/can", "/events"}
    validators = {}
    for cid, (topic, name, sdata) in chans.items():
        schema = json.loads(sdata)
        assert schema["title"] == name
        if jsonschema is not None:
            jsonschema.Draft202012Validator.check_schema(schema)
            validators[topic] = jsonschema.Draft202012Validator(schema)
    counts: dict[str, int] = {}
    for topic, m in msgs:
        body = json.loads(m.data)
        counts[topic] = counts.get(topic, 0) + 1
        if jsonschema is not None:
            errs = list(validators[topic].iter_errors(body))
            assert not errs, (topic, errs[0].message)
        for k in validators[topic].schema.get("required", []):
            assert k in body, (topic, k)
        # the message's own time stamp (a scene's: each entity's) is its log time
        for st in ([e["timestamp"] for e in body["entities"]] if "entities" in body else [body["timestamp"]]):
            assert st["sec"] * 10**9 + st["nsec"] == m.log_time
    states = [json.loads(m.data) for t, m in msgs if t == "/state"]
    assert [s["cycle"] for s in states] == [int(c) for c in data.col("cycle")]
    assert counts["/timing"] == data.n_cycles
    assert counts["/can"] == len(data.frames)
    assert counts["/events"] == len(data.events)
    # the scene every 0.1 s of run time (and the last row): 0.88 s of rows
    t = data.col("t_s")
    assert int((t[-1] - t[0]) / 0.1) <= counts["/scene"] <= int((t[-1] - t[0]) / 0.1) + 2
    # cycle 0 is at the first SYNC the controller sent
    fr = data.frames
    first_sync = float(fr.t_s[np.flatnonzero((fr.can_id == 0x80) & ~fr.rx)[0]])
    assert abs(states[0]["timestamp"]["sec"] + states[0]["timestamp"]["nsec"] * 1e-9 - first_sync) < 1e-6
    s = states[len(states) // 2]
    i = len(states) // 2
    assert s["pose_m"] == pytest.approx([data.col(c)[i] for c in ("est_x", "est_y", "est_z")], abs=1e-12)
    assert s["lengths_m"] == pytest.approx([data.col(f"length_meas_{k}")[i] for k in range(1, 5)], abs=1e-12)
    assert s["truth"]["pose_m"] == pytest.approx([data.col(c)[i] for c in ("true_x", "true_y", "true_z")], abs=1e-12)


def test_encode_gives_null_for_non_finite_values_and_keeps_free_text():
    from controller.loop.foxglove import encode

    m = {"a": [1.5, math.nan, math.inf, -math.inf], "b": {"c": math.nan}, "id": "cable/estimate/1"}
    assert json.loads(encode(m)) == {"a": [1.5, None, None, None], "b": {"c": None}, "id": "cable/estimate/1"}
    log = {"message": "detail: [NaN, Infinity]", "v": math.nan}
    assert json.loads(encode(log, free_text=True)) == {"message": "detail: [NaN, Infinity]", "v": None}


def test_faults_reach_the_state_and_the_log_as_errors(tmp_path):
    run_dir, data = record(tmp_path, FIXTURE_LOST)
    _, msgs = read_all(run_dir / "run.mcap")
    fault_events = [e for e in data.events if e["kind"] == "fault"]
    assert fault_events
    first = min(e["cycle"] for e in fault_events)
    states = [json.loads(m.data) for t, m in msgs if t == "/state"]
    assert all(not s["faults"] for s in states if s["cycle"] < first)
    assert all(s["faults"] for s in states if s["cycle"] >= first)
    logs = [json.loads(m.data) for t, m in msgs if t == "/events"]
    assert sum(1 for g in logs if g["level"] == 4 and g["message"].startswith("fault")) == len(fault_events)


# ---- the catenary, independently ----------------------------------------------------------------------
def _xz(H, V, sig, w, EA):
    """Irvine's elastic catenary: the point at unstretched arc length sig from the lower end whose
    end forces are (H, V): horizontal distance and height, m."""
    x = H * sig / EA + (H / w) * (math.asinh((V + w * sig) / H) - math.asinh(V / H))
    z = (V * sig + 0.5 * w * sig * sig) / EA + (math.hypot(H, V + w * sig) - math.hypot(H, V)) / w
    return x, z


def _solve(s, h, L, w, EA, guess):
    from scipy.optimize import fsolve

    def f(u):
        H, V = u
        x, z = _xz(H, V, L, w, EA)
        return [x - s, z - h]

    sol = fsolve(f, guess, xtol=1e-12)
    assert max(abs(r) for r in f(sol)) < 1e-7, f(sol)   # the span equations hold to 0.1 um
    return sol


def test_scene_cables_lie_on_the_catenary_of_the_recorded_lengths(tmp_path):
    from scipy.optimize import brentq

    run_dir, data = record(tmp_path)
    robot = data.run["robot"]
    c = robot["cable"]
    w = c["density_kg_m3"] * math.pi * c["diameter_m"] ** 2 / 4 * robot["gravity_m_s2"]
    EA = c["axial_stiffness_N"]
    anchors = [w_["anchor_m"] for w_ in robot["winch"]]
    _, msgs = read_all(run_dir / "run.mcap")
    t_col = data.col("t_s")
    by_t = {}
    for i in range(data.n_cycles):
        by_t.setdefault(round(t_col[i], 9), i)
    checked = 0
    for topic, m in msgs:
        if topic not in ("/scene", "/scene/truth"):
            continue
        side = "estimate" if topic == "/scene" else "truth"
        pre = "est_" if side == "estimate" else "true_"
        ts = json.loads(m.data)
        # the row this scene was drawn from: its log time is that row's
        t0 = [json.loads(mm.data) for tt, mm in msgs if tt == "/state"][0]["timestamp"]
        t_rel = (m.log_time - (t0["sec"] * 10**9 + t0["nsec"])) * 1e-9 + t_col[0]
        i = min(range(data.n_cycles), key=lambda k: abs(t_col[k] - t_rel))
        assert abs(t_col[i] - t_rel) < 1e-6
        pose = np.array([data.col(pre + a)[i] for a in "xyz"])
        ents = {e["id"]: e for e in ts["entities"]}
        assert np.allclose([ents[f"platform/{side}"]["cubes"][0]["pose"]["position"][a] for a in "xyz"], pose)
        for k in range(4):
            line = ents[f"cable/{side}/{k + 1}"]["lines"][0]
            pts = np.array([[p["x"], p["y"], p["z"]] for p in line["points"]])
            a = np.array(anchors[k], dtype=float)
            L = data.col(f"length_meas_{k + 1}")[i]
            s = math.hypot(*(a[:2] - pose[:2]))
            h = a[2] - pose[2]
            u = (a[:2] - pose[:2]) / s
            T_rec = data.col(f"tension_meas_{k + 1}")[i] if side == "estimate" else math.nan
            # a parabola's guess: sag d from the slack over the chord, H = w s^2 / (8 d)
            chord = math.hypot(s, h)
            d = math.sqrt(max(3.0 * chord * (L * (1 + 1e4 / EA) - chord) / 8.0, 1e-3))
            H0 = w * s * s / (8.0 * d)
            H, V = _solve(s, h, L, w, EA, [H0, H0 * h / s - 0.5 * w * L])
            # both ends, 1 mm
            assert np.linalg.norm(pts[0] - pose) < 1e-3
            assert np.linalg.norm(pts[-1] - a) < 1e-3
            for p in pts[1:-1]:
                d = p[:2] - pose[:2]
                r = float(d @ u)
                lateral = abs(d[0] * u[1] - d[1] * u[0])
                assert lateral < 1e-3
                sig = brentq(lambda q: _xz(H, V, q, w, EA)[0] - r, 0.0, L)
                assert abs(pose[2] + _xz(H, V, sig, w, EA)[1] - p[2]) < 1e-3
            # the drawn cable sags: its midpoint is below the chord by centimetres at least
            mid = pts[len(pts) // 2]
            chord_z = pose[2] + h * float((mid[:2] - pose[:2]) @ u) / s
            assert chord_z - mid[2] > 0.05
            if math.isfinite(T_rec):
                assert math.hypot(H, V + w * L) == pytest.approx(T_rec, rel=0.01)
            checked += 1
    assert checked >= 4 * 16   # 9 scenes of each side


# ---- a killed run, a cut file ----------------------------------------------------------------------
def test_a_cut_file_is_readable_up_to_its_last_whole_chunk(tmp_path):
    # the drainer's writer, one chunk per 10 rows (as a flush every drain of 10 rows would make)
    data = load_run(FIXTURE)
    path = tmp_path / "run.mcap"
    log = mcap_log_for_run(tmp_path, data.columns, data.run["robot"], None)
    fr = data.frames
    for t, cid, payload, ext, rx in zip(fr.t_s, fr.can_id, fr.data, fr.extended, fr.rx):
        log.can_frame(float(t), int(cid), payload, bool(ext), False, bool(rx))
    block = np.column_stack([data.col(c) for c in data.columns])
    for k in range(0, len(block), 10):
        log.rows(block[k:k + 10])
        log.flush()
    log.close()
    whole = path.read_bytes()
    with open(path, "rb") as f:
        summ = make_reader(f).get_summary()
    chunks = sorted(summ.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 20
    ends = [c.chunk_start_offset + c.chunk_length for c in chunks]
    # messages up to the end of each chunk, read from the whole file (records in file order)
    upto = [len(stream_messages(whole[:e])[0]) for e in ends]
    assert upto == sorted(upto) and upto[-1] == summ.statistics.message_count
    rng = np.random.default_rng(27)
    cuts = [int(c) for c in rng.integers(8, len(whole), 16)] + ends[::4] + [e - 1 for e in ends[1::4]]
    for cut in cuts:
        msgs, _ = stream_messages(whole[:cut])
        before = [k for k, e in enumerate(ends) if e <= cut]
        assert len(msgs) == (upto[before[-1]] if before else 0), cut
        # what was read is the file's beginning: the states are cycles 0, 1, 2 ... in order
        cycles = [json.loads(m.data)["cycle"] for _, m in msgs if "lengths_m" in json.loads(m.data)]
        assert cycles == list(range(len(cycles)))


KILLED = textwrap.dedent("""
    import sys, time
    import numpy as np
    import can
    from controller.loop.mcap_log import mcap_process_for_run
    from controller.loop.recorder import Recorder
    from controller.report.load import load_run
    data = load_run(sys.argv[1])
    robot = data.run["robot"]
    rec = Recorder(sys.argv[2], data.columns, drain_period_s=0.01,
                   mcap=lambda d, cols: mcap_process_for_run(d, cols, robot, None, flush_period_s=0.05))
    rec.start()
    rec.can_frame(can.Message(timestamp=time.time(), arbitration_id=0x80, data=b"", is_rx=False))
    rows = np.column_stack([data.col(c) for c in data.columns])
    for row in rows[:-20]:
        rec.push(row)
        time.sleep(0.002)
    # wait (no wall-clock promise) until the writer has flushed a chunk with the last row's state
    import io, json
    from mcap.records import Message
    from mcap.stream_reader import StreamReader
    last, deadline = int(data.col("cycle")[-21]), time.monotonic() + 120
    while time.monotonic() < deadline:
        seen = -1
        try:
            for r in StreamReader(io.BytesIO(open(sys.argv[2] + "/run.mcap", "rb").read())).records:
                if isinstance(r, Message) and b'"lengths_m"' in r.data:
                    seen = json.loads(r.data)["cycle"]
        except Exception:
            pass
        if seen == last:
            break
        time.sleep(0.1)
    try:
        print("pushed", flush=True)
        time.sleep(60)       # killed or interrupted here
    except KeyboardInterrupt:
        # Ctrl-C: the run's last cycles are drained and the recorder closed, as the runner does
        for row in rows[-20:]:
            rec.push(row)
        rec.close()
""")


def _killed_run(tmp_path: Path, whole_group: bool, sig: int = signal.SIGKILL) -> bytes:
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([PY, "-c", KILLED, str(FIXTURE), str(out)], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                         text=True, start_new_session=True)
    try:
        assert p.stdout.readline().strip() == "pushed"
    finally:
        if whole_group:
            os.killpg(p.pid, sig)   # the controller and its writer, at once
        else:
            p.kill()                # the controller alone (its writer sees the pipe end)
        p.wait(30)
    path = out / "run.mcap"
    deadline = time.monotonic() + 30
    # killed alone, the writer finishes the file after its parent died: wait for the closing magic
    while (not whole_group or sig != signal.SIGKILL) and time.monotonic() < deadline and path.read_bytes()[-8:] != b"\x89MCAP0\r\n":
        time.sleep(0.1)
    return path.read_bytes()


@pytest.mark.parametrize("how", ["controller-killed", "group-interrupted"])
def test_a_killed_controller_leaves_a_whole_run_mcap(tmp_path, how):
    """Killed alone (SIGKILL), or Ctrl-C to the whole group, the controller's writer process finishes
    the file: indexed, every drained row."""
    whole = _killed_run(tmp_path, whole_group=how == "group-interrupted", sig=signal.SIGINT)
    summ = make_reader(io.BytesIO(whole)).get_summary()
    assert summ is not None and summ.statistics.message_count > 0
    data = load_run(FIXTURE)
    _, msgs = read_all_bytes(whole)
    states = [json.loads(m.data) for t, m in msgs if t == "/state"]
    cycles = [int(c) for c in data.col("cycle")]
    # killed: the rows it had handed over; interrupted: also the last ones it drained after Ctrl-C,
    # which the writer, ignoring the group's SIGINT, still received
    assert [s["cycle"] for s in states] == (cycles if how == "group-interrupted" else cycles[:-20])


def test_a_killed_controller_and_writer_leave_run_mcap_readable_up_to_its_last_chunk(tmp_path):
    whole = _killed_run(tmp_path, whole_group=True)
    with pytest.raises(Exception):   # no summary, no footer: the file was never finished
        make_reader(io.BytesIO(whole)).get_summary().statistics  # noqa: B018
    msgs, cut = stream_messages(whole)
    data = load_run(FIXTURE)
    states = [json.loads(m.data) for _, m in msgs if "lengths_m" in json.loads(m.data)]
    # the kill came after the writer had flushed the last row handed over: none of it is lost
    assert [s["cycle"] for s in states] == [int(c) for c in data.col("cycle")][:-20]


def read_all_bytes(whole: bytes):
    reader = make_reader(io.BytesIO(whole))
    out = []
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        out.append((channel.topic, message))
    return None, out


# ---- report --mcap on a folder recorded before run.mcap ---------------------------------------------------
def test_report_mcap_writes_run_mcap_for_an_old_folder(tmp_path):
    run = tmp_path / "old"
    shutil.copytree(FIXTURE, run)
    assert not (run / "run.mcap").exists()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([PY, "-m", "controller", "report", str(run), "--mcap", "--no-figures", "--json"],
                       env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["mcap"] == str(run / "run.mcap")
    assert Path(out["report_md"]).is_file()   # the report is still written, as without the flag
    data = load_run(FIXTURE)
    chans, msgs = read_all(run / "run.mcap")
    states = [json.loads(m.data) for t, m in msgs if t == "/state"]
    assert [s["cycle"] for s in states] == [int(c) for c in data.col("cycle")]
    assert sum(1 for t, _ in msgs if t == "/can") == len(data.frames)
    assert any(t == "/scene/truth" for t, _ in msgs)
    # the same file as the drainer writes from the same records (same channels, same messages)
    run_dir, _ = record(tmp_path / "live")
    _, live = read_all(run_dir / "run.mcap")
    assert [(t, m.log_time) for t, m in msgs if t == "/state"] == [(t, m.log_time) for t, m in live if t == "/state"]
    assert [m.data for t, m in msgs if t == "/scene"] == [m.data for t, m in live if t == "/scene"]


def test_report_mcap_bad_folder_is_bad_input(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([PY, "-m", "controller", "report", str(tmp_path / "nope"), "--mcap"],
                       env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1


# ---- the robot drawn in the report --------------------------------------------------------------------
def test_robot_figure_moments_are_start_largest_error_fault_end():
    from controller.report.robot_figure import moments

    data = load_run(FIXTURE_LOST)
    got = moments(data)
    labels = [l for l, _ in got]
    idx = [k for _, k in got]
    assert labels[0] == "start" and labels[-1] == "end" and idx == sorted(idx)
    fault = min(e["cycle"] for e in data.events if e["kind"] == "fault")
    assert any(l.startswith("first fault") and int(data.col("cycle")[k]) == fault for l, k in got)
    pe = data.col("pose_error_mm")
    ok = np.isfinite(data.col("est_x")) & np.isfinite(data.col("true_x")) & np.isfinite(pe)
    k_max = int(np.argmax(np.where(ok, pe, -np.inf)))
    assert any(l.startswith("largest est. error") and k == k_max for l, k in got)
    assert int(data.col("phase")[idx[0]]) == 1   # the start of the motion


def test_report_draws_the_robot(tmp_path):
    from controller.report import write_report

    run = tmp_path / "r"
    shutil.copytree(FIXTURE, run)
    result = write_report(run)
    assert "fig_robot.png" in result.figures
    assert result.figures["fig_robot.png"].stat().st_size > 10_000
    assert "fig_robot.png" in (run / "report.md").read_text()


def test_a_dead_writer_costs_the_run_only_run_mcap(tmp_path):
    """The writer process killed mid-run: the recorder keeps every row in cycles.csv, stops feeding
    the writer (nothing piles up for it) and says why in run.json."""
    data = load_run(FIXTURE)
    robot = data.run["robot"]
    rec = Recorder(tmp_path / "run", data.columns, drain_period_s=0.01,
                   mcap=lambda d, cols: mcap_process_for_run(d, cols, robot, None))
    rec.start()
    block = np.column_stack([data.col(c) for c in data.columns])
    for row in block[:50]:
        rec.push(row)
    time.sleep(0.2)
    rec._mcap._proc.kill()
    rec._mcap._proc.wait(10)
    for row in block[50:]:
        rec.push(row)
        time.sleep(0.001)
    rec.close()
    rec.write_run_json(summary={})
    assert rec.rows_on_disk == len(block)
    assert rec.mcap_error is not None
    assert "mcap_error" in json.loads((tmp_path / "run" / "run.json").read_text())


# ---- a real run: the runner's wiring ------------------------------------------------------------------
def _states_and_rows(run_dir: Path):
    import csv

    with open(run_dir / "cycles.csv") as f:
        rows = list(csv.DictReader(f))
    _, msgs = read_all(run_dir / "run.mcap")
    return [json.loads(m.data) for t, m in msgs if t == "/state"], rows, msgs


def test_an_embedded_run_writes_run_mcap_with_one_state_per_recorded_cycle(tmp_path):
    from controller.commands.run import run_embedded
    from controller.loop.runner import RunOptions
    from protocol.robot import load_robot

    opts = RunOptions(rate_hz=100.0, duration_s=1.0, paced=False, realtime=False, log_dir=str(tmp_path), run_id="run")
    summary, _ = run_embedded(load_robot(), opts)
    states, rows, msgs = _states_and_rows(tmp_path / "run")
    assert [s["cycle"] for s in states] == [int(r["cycle"]) for r in rows] and len(rows) == summary["cycles"]
    assert any(t == "/scene/truth" for t, _ in msgs) and any(t == "/can" for t, _ in msgs)
    assert "mcap_error" not in json.loads((tmp_path / "run" / "run.json").read_text())


@pytest.mark.slow
def test_ctrl_c_to_a_run_s_process_group_leaves_a_whole_run_mcap(tmp_path):
    """Ctrl-C in a terminal signals the whole foreground group, the writer process included."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([PY, "-m", "controller", "run", "--lockstep", "--duration", "60", "--log-dir",
                             str(tmp_path), "--run-id", "sig", "--no-realtime", "--no-report", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=str(tmp_path),
                            start_new_session=True)
    csv_path = tmp_path / "sig" / "cycles.csv"
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end and not (csv_path.exists() and sum(1 for _ in open(csv_path)) > 80):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err.decode()
    states, rows, _ = _states_and_rows(tmp_path / "sig")
    assert [s["cycle"] for s in states] == [int(r["cycle"]) for r in rows] and len(rows) > 80
