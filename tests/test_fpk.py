"""FPK: circular checks, with tower tensions, the plant checks, warm starts, thesis and straight."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from controller.mechanics.fpk import make_fpk
from controller.mechanics.ipk import make_ipk
from controller.mechanics.model import RobotModel
from protocol.robot import load_robot
from reference import SNAPSHOT_FILE

SNAP_PATH = SNAPSHOT_FILE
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


def _path(p0, p1, n):
    return [np.asarray(p0) + (np.asarray(p1) - np.asarray(p0)) * k / (n - 1) for k in range(n)]


def test_track_takes_one_gauss_newton_step_per_cycle_and_matches_the_full_solve():
    # 0.6 m in 300 cycles (2 mm per cycle, the loop's worst case), noisy load cells.
    ipk, fpk, full = make_ipk(MODEL), make_fpk(MODEL), make_fpk(MODEL)
    rng = np.random.default_rng(7)
    st = fpk.new_track()
    warm = None
    for k, p in enumerate(_path((-3.0, -4.0, 1.2), (-2.6, -3.6, 1.6), 300)):
        r = ipk.solve(p, warm)
        warm = r
        T = r.tensions_tower_N + rng.normal(0.0, 5.0, 4)
        fpk.track(r.lengths_m, T, st, 6)
        assert st.converged
        if k > 0:
            assert st.iterations == 1 and st.status == "tracked"
        if k % 30 == 0:
            f = full.solve(r.lengths_m, tensions=T)
            assert np.abs(st.pose_m - f.pose_m).max() < 1e-6
            assert np.abs(st.H_N - f.H_N).max() < 1e-2


def test_track_continues_with_the_full_iteration_when_one_step_is_not_enough():
    ipk, fpk = make_ipk(MODEL), make_fpk(MODEL)
    st = fpk.new_track()
    r0 = ipk.solve((0.0, 0.0, 1.0))
    fpk.track(r0.lengths_m, r0.tensions_tower_N, st, 8)
    r1 = ipk.solve((0.3, -0.2, 1.4))  # 0.3 m away: beyond the one-step bound
    fpk.track(r1.lengths_m, r1.tensions_tower_N, st, 8)
    assert st.converged and st.iterations > 1 and st.status == "solved"
    assert np.abs(st.pose_m - (0.3, -0.2, 1.4)).max() < 1e-6
    # lengths only: the square Newton system, also tracked from the warm state
    fpk.track(r1.lengths_m + 1e-4, None, st, 8)
    assert st.converged and st.iterations <= 3


def test_thesis_fpk_never_hands_a_nan_to_lapack(capfd):
    # Warm start where the thesis model has no lengths (LP allocation infeasible: NaN). The old
    # finite-difference FPK passed those NaNs to lstsq, and LAPACK printed DLASCL errors on stdout.
    class Warm:
        pose_m = np.array([40.0, 28.0, 1.0])
    r = make_ipk(MODEL, "thesis", "lp").solve((0.0, 0.0, 1.0))
    f = make_fpk(MODEL, "thesis").solve(r.lengths_m, warm=Warm, max_iter=6)
    assert not f.converged and "no solution at the start pose" in f.status
    g = make_fpk(MODEL, "thesis").solve(np.full(4, np.nan))
    assert not g.converged and "non-finite" in g.status
    out = capfd.readouterr()
    assert out.out == "" and "DLASCL" not in out.err


def test_thesis_fpk_with_the_loops_allocator_inverts_the_loops_ipk():
    p = np.array([-3.0, -4.0, 1.5])
    r = make_ipk(MODEL, "thesis", "qp").solve(p)
    fpk = make_fpk(MODEL, "thesis", allocator="qp")
    f = fpk.solve(r.lengths_m)
    assert f.converged and np.abs(f.pose_m - p).max() < 1e-6
    st = fpk.new_track()
    r2 = make_ipk(MODEL, "thesis", "qp").solve(p + 0.002)
    fpk.track(r.lengths_m, None, st, 6)
    fpk.track(r2.lengths_m, None, st, 6)
    assert st.converged and np.abs(st.pose_m - (p + 0.002)).max() < 1e-6
    assert st.iterations == 1 and st.status == "tracked"  # one damped step from the last pose
