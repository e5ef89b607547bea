"""`cablebot study remaining-workspace` (controller/offline/remaining_workspace.py), --quick."""

from __future__ import annotations

import contextlib
import csv
import io
import json

import numpy as np
import pytest

from controller.offline.remaining_workspace import sweep_samples
from controller.loop.trajectories_data import SWEEP_POSES_M


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    from controller.cli import main

    out = tmp_path_factory.mktemp("rw")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["study", "remaining-workspace", "--quick", "--out", str(out), "--json"])
    assert code == 0
    with open(out / "remaining-workspace.csv") as f:
        rows = list(csv.DictReader(f))
    return json.loads(buf.getvalue())["studies"]["remaining-workspace"], rows, out


def test_the_study_writes_its_csv_png_and_the_sweeps_share(quick):
    summary, rows, out = quick
    assert (out / "remaining-workspace.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert summary["rows"] == len(rows) and summary["heights_m"] == [1.0, 1.5, 2.0]
    share = summary["sweep_share_holdable"]
    # with no cable broken the whole sweep lies in the 4-cable robot's workspace (the same margin)
    assert share["none"] == 1.0
    # one cable gone: the remaining triangle is half the pond; the sweep's lanes cross it
    for j in (1, 2, 3, 4):
        assert 0.25 < share[f"cable_{j}"] < 0.6
    # the pond's symmetry: the point reflection through its centre maps cable 1's triangle onto cable 3's
    assert share["cable_1"] == pytest.approx(share["cable_3"], abs=0.02)
    assert share["cable_2"] == pytest.approx(share["cable_4"], abs=0.02)
    # the share is the sweep rows' (recomputed from the CSV, sample by sample)
    for j in (1, 2, 3, 4):
        sw = [r for r in rows if r["kind"] == "sweep" and int(r["broken_cable"]) == j]
        s = np.array([float(r["s_m"]) for r in sw])
        ok = np.array([r["holdable"] == "True" for r in sw], dtype=float)
        inside = float(np.sum(np.diff(s) * 0.5 * (ok[1:] + ok[:-1])))
        assert inside / (s[-1] - s[0]) == pytest.approx(share[f"cable_{j}"])


def test_grid_rows_are_holdable_only_inside_the_remaining_triangle(quick):
    _, rows, _ = quick
    grid = [r for r in rows if r["kind"] == "grid"]
    assert {int(r["broken_cable"]) for r in grid} == {1, 2, 3, 4}
    for r in grid:
        if r["holdable"] == "True":
            x, y, j = float(r["x_m"]), float(r["y_m"]), int(r["broken_cable"])
            # cable 1 (-, -) or 3 (+, +) broken: the triangle lies on the far side of the diagonal
            # y = -(31.1/46.55) x from the broken cable's tower
            side = y + (31.1 / 46.55) * x
            assert (side > 0) if j == 1 else (side < 0) if j == 3 else True
            assert float(r["min_tension_N"]) >= 2536.866 * 1.1 - 1e-6
    assert any(r["holdable"] == "True" for r in grid) and any(r["holdable"] == "False" for r in grid)


def test_sweep_samples_follow_the_path():
    pts = sweep_samples(0.5)
    s = np.array([t for t, _ in pts])
    assert np.all(np.diff(s) > 0) and np.all(np.diff(s) <= 0.5 + 1e-9)
    assert pts[0][1] == SWEEP_POSES_M[0] and np.allclose(pts[-1][1], SWEEP_POSES_M[-1])
    total = sum(np.linalg.norm(np.subtract(b, a)) for a, b in zip(SWEEP_POSES_M[:-1], SWEEP_POSES_M[1:]))
    assert s[-1] == pytest.approx(total)
