"""The thesis' studies: numbers against ../shared/data/thesis_snapshot.json and the thesis method's own
recomputation (SciPy fsolve + linprog, controller/baseline_scipy.py); every study writes CSV and PNG."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from controller.baseline_scipy import GUESS_STRAIGHT_FORCE, GUESS_THESIS_CODE, ThesisParams, thesis_ipk
from protocol.robot import load_robot

SNAPSHOT_FILE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "thesis_snapshot.json"


@pytest.fixture(scope="module")
def snapshot() -> dict:
    if not SNAPSHOT_FILE.exists():
        pytest.skip(f"reference data {SNAPSHOT_FILE} is absent (it lives beside the repository, in ../shared/data)")
    return json.loads(SNAPSHOT_FILE.read_text())


@pytest.fixture(scope="module")
def params() -> ThesisParams:
    return ThesisParams.from_robot(load_robot())


def test_scipy_baseline_reproduces_tables_3_4(snapshot, params):
    for snap in snapshot["snapshots"]:
        ref = snap["recomputed"]
        r = thesis_ipk(params, snap["pose_m"], allocator="lp", guess=GUESS_STRAIGHT_FORCE)
        assert r.converged
        np.testing.assert_allclose(r.straight_lengths_m, ref["Le_m"], atol=1e-4)
        np.testing.assert_allclose(r.lengths_m, ref["L_m"], atol=1e-4)
        np.testing.assert_allclose(r.D_mm, ref["D_mm"], atol=0.1)
        np.testing.assert_allclose(r.tensions_N, ref["T_lp_N"], atol=0.1)
        pi = thesis_ipk(params, snap["pose_m"], allocator="pi", guess=GUESS_STRAIGHT_FORCE)
        np.testing.assert_allclose(pi.tensions_N, ref["T_pi_N"], atol=0.1)
        # And against the thesis' printed digits (the thesis truncated: 0.15 N / 0.15 mm / 0.01 m).
        printed = snap["thesis_printed"]
        np.testing.assert_allclose(r.tensions_N, printed["T_lp_N"], atol=0.15)
        np.testing.assert_allclose(r.lengths_m, printed["L_m"], atol=0.011)


def test_scipy_baseline_lp_is_central_at_symmetric_pose(params):
    # mechanics.md: at (0, 0, 2) the thesis printed 6371.9 N in every cable (a vertex LP gives 6892/2537).
    r = thesis_ipk(params, (0.0, 0.0, 2.0))
    np.testing.assert_allclose(r.tensions_N, 6371.9, atol=0.1)


def test_thesis_code_guess_lands_on_a_wrong_branch(params):
    # From (10, -10, Le) MINPACK converges to another root of the thesis' equations at the nominal pose.
    good = thesis_ipk(params, (0.0, 0.0, 0.0), guess=GUESS_STRAIGHT_FORCE)
    code = thesis_ipk(params, (0.0, 0.0, 0.0), guess=GUESS_THESIS_CODE)
    assert abs(good.lengths_m[0] - 56.704) < 1e-3
    assert abs(code.lengths_m[0] - good.lengths_m[0]) > 1.0
