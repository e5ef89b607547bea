"""The recorder: ring buffer -> run folder, no row lost on close; a paced loop's full ring drops and counts
instead of blocking, a lockstep one waits for the drainer."""

import csv
import json
import math

import can
import numpy as np

from controller.loop.records import CYCLE_COLUMNS, EVENT_KEYS
from controller.loop.recorder import Recorder


def _row(rec, k):
    row = np.full(len(rec.columns), np.nan)
    row[rec.index["cycle"]] = k
    row[rec.index["t_cycle_us"]] = 100.0 + k
    row[rec.index["state_1"]] = 4
    return row


def test_every_pushed_row_reaches_cycles_csv(tmp_path):
    rec = Recorder(tmp_path / "run", capacity=64, drain_period_s=0.01, keep=["t_cycle_us"])
    rec.start()
    for k in range(500):  # many times the capacity: the drainer keeps up in between
        rec.push(_row(rec, k))
        if k % 32 == 31:
            rec.drain()
    rec.event(0.0, 3, "fault", node=2, detail={"reason": "test"})
    rec.write_run_json(run_id="x", summary={"cycles": 500, "nan": math.nan})
    rec.close()
    with open(tmp_path / "run" / "cycles.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0].keys()) == CYCLE_COLUMNS
    assert [int(r["cycle"]) for r in rows] == list(range(500))
    assert rows[7]["state_1"] == "4" and rows[7]["est_x"] == ""   # ints as ints, NaN as empty
    assert float(rows[7]["t_cycle_us"]) == 107.0
    ev = [json.loads(line) for line in open(tmp_path / "run" / "events.jsonl")]
    assert ev == [dict(zip(EVENT_KEYS, (0.0, 3, "fault", 2, {"reason": "test"})))]
    run = json.load(open(tmp_path / "run" / "run.json"))
    assert run["run_id"] == "x" and run["summary"]["nan"] is None
    assert rec.kept()["t_cycle_us"][-1] == 599.0
    assert rec.dropped_rows == 0


def test_a_full_ring_drops_and_counts_instead_of_blocking(tmp_path):
    rec = Recorder(tmp_path / "run", capacity=8)
    for k in range(20):  # no drainer running
        rec.push(_row(rec, k))
    assert rec.dropped_rows == 12
    rec.close()
    rows = list(csv.DictReader(open(tmp_path / "run" / "cycles.csv")))
    assert [int(r["cycle"]) for r in rows] == list(range(8))


def test_a_lockstep_recorder_waits_for_the_drainer_instead_of_dropping(tmp_path):
    # capacity 8, the drainer every 20 ms: 400 rows pushed at once outrun it 50 times over
    rec = Recorder(tmp_path / "run", capacity=8, drain_period_s=0.02, block_when_full=True)
    rec.start()
    for k in range(400):
        rec.push(_row(rec, k))
    rec.close()
    assert rec.dropped_rows == 0 and rec.full_waits > 0
    rows = list(csv.DictReader(open(tmp_path / "run" / "cycles.csv")))
    assert [int(r["cycle"]) for r in rows] == list(range(400))
    # the same pushes with a paced recorder (the default) drop and count
    fast = Recorder(tmp_path / "paced", capacity=8, drain_period_s=0.02)
    fast.start()
    for k in range(400):
        fast.push(_row(fast, k))
    fast.close()
    assert fast.dropped_rows > 0 and fast.rows_on_disk + fast.dropped_rows == 400


def test_a_lockstep_recorder_whose_drainer_is_not_running_drops_rather_than_hangs(tmp_path):
    rec = Recorder(tmp_path / "run", capacity=8, block_when_full=True)  # never started
    for k in range(20):
        rec.push(_row(rec, k))
    assert rec.dropped_rows == 12
    rec.close()


def test_can_frames_are_written_in_candump_format(tmp_path):
    rec = Recorder(tmp_path / "run")
    rec.can_frame(can.Message(timestamp=1700000000.5, arbitration_id=0x181, data=bytes([0x37, 6, 0, 0, 0, 0, 0, 0]),
                              is_extended_id=False, channel="vcan0"))
    rec.close()
    text = (tmp_path / "run" / "can.log").read_text().strip()
    # python-can appends the direction (R received / T transmitted), which its LogReader reads back
    assert text == "(1700000000.500000) vcan0 181#3706000000000000 R"
    # python-can reads it back
    msgs = list(can.LogReader(str(tmp_path / "run" / "can.log")))
    assert msgs[0].arbitration_id == 0x181


def test_close_after_an_exception_keeps_the_rows(tmp_path):
    rec = Recorder(tmp_path / "run", drain_period_s=10.0)  # the drainer would not run in time
    rec.start()
    try:
        for k in range(37):
            rec.push(_row(rec, k))
        raise RuntimeError("boom")
    except RuntimeError:
        pass
    finally:
        rec.close()
    rows = list(csv.DictReader(open(tmp_path / "run" / "cycles.csv")))
    assert len(rows) == 37
