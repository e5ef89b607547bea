"""The thesis' studies: numbers against ../shared/data/thesis_snapshot.json and the thesis method's own
recomputation (SciPy fsolve + linprog, controller/offline/baseline_scipy.py); every study writes CSV and PNG."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from controller.offline.baseline_scipy import GUESS_STRAIGHT_FORCE, GUESS_THESIS_CODE, ThesisParams, thesis_ipk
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


# --- the studies -------------------------------------------------------------------------------------

from controller.offline.studies import MATERIALS, SNAPSHOT_POSES, STUDIES, StudyContext, run_study  # noqa: E402


def _plant(robot):
    from winch_emulator.plant import Plant

    return Plant(robot)


def _read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def inextensible_ctx() -> StudyContext:
    # The thesis and the snapshot's plant checks are for inextensible cables.
    return StudyContext(load_robot(overrides=["cable.axial_stiffness_N=inf"]), _plant, quick=True)


@pytest.fixture(scope="module")
def snapshot_rows(inextensible_ctx, tmp_path_factory) -> list[dict[str, str]]:
    res = run_study("snapshot", inextensible_ctx, tmp_path_factory.mktemp("snapshot"))
    assert res.csv_path.exists() and res.png_path.exists()
    return _read(res.csv_path)


def _col(rows, pose_index, key, **where) -> list[float]:
    sel = [r for r in rows if int(r["pose_index"]) == pose_index and all(r[k] == v for k, v in where.items())]
    return [float(r[key]) for r in sorted(sel, key=lambda r: int(r["cable"]))]


def test_snapshot_study_matches_tables_3_4(snapshot, snapshot_rows):
    assert [tuple(s["pose_m"]) for s in snapshot["snapshots"]] == [tuple(map(float, p)) for p in SNAPSHOT_POSES]
    for k, snap in enumerate(snapshot["snapshots"], start=1):
        ref = snap["recomputed"]
        np.testing.assert_allclose(_col(snapshot_rows, k, "Le_m"), ref["Le_m"], atol=1e-4)
        np.testing.assert_allclose(_col(snapshot_rows, k, "thesis_L_m"), ref["L_m"], atol=1e-4)
        np.testing.assert_allclose(_col(snapshot_rows, k, "thesis_D_mm"), ref["D_mm"], atol=0.1)
        np.testing.assert_allclose(_col(snapshot_rows, k, "thesis_T_N"), ref["T_lp_N"], atol=0.1)
        np.testing.assert_allclose(_col(snapshot_rows, k, "thesis_pi_T_N"), ref["T_pi_N"], atol=0.1)
        # This project's Newton on the thesis equations against SciPy fsolve + linprog.
        np.testing.assert_allclose(_col(snapshot_rows, k, "thesis_L_m"), _col(snapshot_rows, k, "scipy_thesis_L_m"),
                                   atol=1e-7)
        np.testing.assert_allclose(_col(snapshot_rows, k, "thesis_T_N"), _col(snapshot_rows, k, "scipy_thesis_T_N"),
                                   atol=1e-4)


def test_snapshot_study_consistent_nominal_and_where_the_plant_settles(snapshot, snapshot_rows):
    cn = snapshot["consistent_nominal"]
    np.testing.assert_allclose(_col(snapshot_rows, 1, "consistent_L_m"), cn["L_m"], atol=1e-5)
    np.testing.assert_allclose(_col(snapshot_rows, 1, "consistent_D_mm"), cn["D_mm"], atol=0.1)
    np.testing.assert_allclose(_col(snapshot_rows, 1, "consistent_T_N"), cn["tension_tower_N"], atol=0.1)
    checks = {c["what"]: c["settles_at_m"] for c in snapshot["plant_checks"]}
    for pose_index, method, what in ((1, "thesis", "thesis lengths, nominal pose"),
                                     (1, "straight", "straight-line lengths, nominal pose"),
                                     (1, "consistent", "consistent catenary lengths, nominal pose"),
                                     (2, "thesis", "thesis lengths, pose 2"),
                                     (2, "straight", "straight-line lengths, pose 2")):
        got = [_col(snapshot_rows, pose_index, f"{method}_settles_{a}_m")[0] for a in "xyz"]
        np.testing.assert_allclose(got, checks[what], atol=2e-3, err_msg=what)
    # The pose error a user would see: thesis ~1 m off, the consistent lengths hold the pose.
    for k in range(1, len(SNAPSHOT_POSES) + 1):
        assert _col(snapshot_rows, k, "consistent_pose_error_mm")[0] < 1e-3
        assert _col(snapshot_rows, k, "thesis_pose_error_mm")[0] > _col(snapshot_rows, k, "straight_pose_error_mm")[0]
    assert _col(snapshot_rows, 1, "thesis_pose_error_mm")[0] == pytest.approx(1040.0, abs=2.0)


def test_materials_study(snapshot, inextensible_ctx, tmp_path):
    res = run_study("materials", inextensible_ctx, tmp_path)
    rows = _read(res.csv_path)
    assert {r["material"] for r in rows} == {name for name, _ in MATERIALS}
    # Steel (7860 kg/m^3) is the snapshot itself.
    for k, snap in enumerate(snapshot["snapshots"], start=1):
        np.testing.assert_allclose(_col(rows, k, "thesis_L_m", material="steel"), snap["recomputed"]["L_m"], atol=1e-4)
        np.testing.assert_allclose(_col(rows, k, "thesis_T_N", material="steel"), snap["recomputed"]["T_lp_N"], atol=0.1)
    # Polythene and Kevlar against the thesis method's own recomputation (SciPy) for that density.
    for name, rho in MATERIALS:
        params = ThesisParams.from_robot(load_robot(overrides=[f"cable.density_kg_m3={rho}"]))
        for k, pose in enumerate(SNAPSHOT_POSES, start=1):
            ref = thesis_ipk(params, pose)
            np.testing.assert_allclose(_col(rows, k, "thesis_L_m", material=name), ref.lengths_m, atol=1e-6)
            np.testing.assert_allclose(_col(rows, k, "thesis_D_mm", material=name), ref.D_mm, atol=1e-3)
            np.testing.assert_allclose(_col(rows, k, "thesis_T_N", material=name), ref.tensions_N, atol=1e-3)
            # Lighter cables sag less, in both methods (the tensions are the same straight-line LP's).
            if name != "steel":
                for key in ("thesis_D_mm", "consistent_D_mm"):
                    lighter = np.array(_col(rows, k, key, material=name))
                    steel = np.array(_col(rows, k, key, material="steel"))
                    assert np.all(lighter <= steel + 1e-6), (name, k, key)
            assert _col(rows, k, "consistent_pose_error_mm", material=name)[0] < 1e-3


@pytest.mark.parametrize("name", [n for n in STUDIES if n not in ("snapshot", "materials", "remaining-workspace")])
def test_every_study_writes_csv_and_png(name, tmp_path):
    ctx = StudyContext(load_robot(), _plant, quick=True)
    res = run_study(name, ctx, tmp_path)
    rows = _read(res.csv_path)
    assert len(rows) == len(res.rows) > 0
    assert res.png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    if name != "iterations":
        # Both methods side by side, each with where the plant settles.
        for key in ("thesis_L_m", "consistent_L_m", "thesis_pose_error_mm", "consistent_pose_error_mm"):
            assert key in rows[0]
        # The default (elastic) plant holds the consistent method's pose.
        errs = [float(r["consistent_pose_error_mm"]) for r in rows]
        assert max(errs) < 1e-2
        # This project's Newton on the thesis equations agrees with SciPy's fsolve wherever the
        # equations have a root, and both report the poses where they have none.
        ok = [r for r in rows if r["scipy_thesis_converged"] == "True"]
        assert ok
        np.testing.assert_allclose([float(r["thesis_L_m"]) for r in ok], [float(r["scipy_thesis_L_m"]) for r in ok],
                                   atol=1e-6)
        # Rows of one evaluation share the columns before x_m (the parameter value and pose index).
        keys = list(rows[0])[: list(rows[0]).index("x_m")]
        groups: dict[tuple, list] = {}
        for r in rows:
            groups.setdefault(tuple(r[k] for k in keys), []).append(r)
        for g in groups.values():
            if g[0]["thesis_converged"] == "True":
                assert all(r["scipy_thesis_converged"] == "True" for r in g), g[0]
    else:
        one = [r for r in rows if r["group"] == "1kHz"]
        assert one and max(int(r["consistent_1kHz_iterations_max"]) for r in one) <= 3


def test_trajectory_poses_are_the_thesis_trajectory(snapshot):
    from controller.offline.studies import TRAJECTORY_POSES

    assert [list(p) for p in TRAJECTORY_POSES] == snapshot["trajectory_poses_m"]


def test_study_command_unknown_name_is_exit_2(tmp_path, capsys):
    from controller.cli import main

    assert main(["study", "nonsense", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "unknown study 'nonsense'" in err and len(err.strip().splitlines()) == 1


def test_study_command_writes_files(tmp_path):
    from controller.cli import main

    assert main(["study", "snapshot", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "snapshot.csv").exists() and (tmp_path / "snapshot.png").exists()
