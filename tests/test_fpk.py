"""FPK: circular checks, with tower tensions, the plant checks, warm starts, thesis and straight."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from controller.fpk import make_fpk
from controller.ipk import make_ipk
from controller.model import RobotModel
from protocol.robot import load_robot

SNAP_PATH = Path("/work/shared/data/thesis_snapshot.json")
MODEL = RobotModel.from_description(load_robot())
INEXT = MODEL.replace(EA=math.inf)


@pytest.fixture(scope="module")
def snap():
    if not SNAP_PATH.exists():
        pytest.skip("thesis_snapshot.json not available")
    return json.loads(SNAP_PATH.read_text())


@pytest.mark.parametrize("model", [MODEL, INEXT], ids=["elastic", "inextensible"])
def test_circular_at_snapshots(snap, model):
    ipk, fpk = make_ipk(model), make_fpk(model)
    for s in snap["snapshots"]:
        r = ipk.solve(s["pose_m"])
        f = fpk.solve(r.lengths_m)
        assert f.converged and np.abs(f.pose_m - s["pose_m"]).max() < 1e-6
        assert np.abs(f.H_N - r.H_N).max() < 1e-3
        ft = fpk.solve(r.lengths_m, tensions=r.tensions_tower_N)
        assert ft.converged and np.abs(ft.pose_m - s["pose_m"]).max() < 1e-6
        fw = fpk.solve(r.lengths_m + 1e-4, warm=f)
        assert fw.converged and fw.iterations <= 3


def test_noisy_tensions_least_squares_stays_near():
    r = make_ipk(MODEL).solve((10.0, -5.0, 2.0))
    rng = np.random.default_rng(3)
    f = make_fpk(MODEL).solve(r.lengths_m, tensions=r.tensions_tower_N + rng.normal(0, 5, 4))
    assert np.abs(f.pose_m - (10.0, -5.0, 2.0)).max() < 1e-3


def test_plant_checks_of_the_spec(snap):
    fpk = make_fpk(INEXT)
    for c in snap["plant_checks"]:
        f = fpk.solve(c["lengths_m"])
        assert f.converged and np.abs(f.pose_m - c["settles_at_m"]).max() < 2e-3, c["what"]


def test_thesis_and_straight_fpk_are_circular():
    p = np.array([-33.0, -18.8, 2.0])
    r = make_ipk(MODEL, "thesis", "lp").solve(p)
    f = make_fpk(MODEL, "thesis").solve(r.lengths_m, tensions=r.tensions_N)
    assert np.abs(f.pose_m - p).max() < 1e-6
    f = make_fpk(MODEL, "straight").solve(r.straight_lengths_m)
    assert f.converged and np.abs(f.pose_m - p).max() < 1e-8
