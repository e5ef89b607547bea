"""`cablebot ipk` and `cablebot fpk` as cli.md specifies them."""

import json
from pathlib import Path

import numpy as np
import pytest

from controller.cli import main
from reference import SNAPSHOT_FILE

SNAP_PATH = SNAPSHOT_FILE


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_ipk_json_keys_and_nominal_inextensible(capsys):
    code, out, err = run(capsys, "ipk", "0", "0", "0", "--set", "cable.axial_stiffness_N=inf", "--json")
    assert code == 0 and err == ""
    d = json.loads(out)
    for k in ("pose_m", "lengths_m", "straight_lengths_m", "tensions_N", "method", "allocator", "iterations",
              "equilibrium_residual_N"):
        assert k in d
    assert np.abs(np.array(d["lengths_m"]) - 56.5418).max() < 5e-4
    assert d["equilibrium_residual_N"] < 1e-6
    assert d["thesis_equilibrium_residual_N"] > 1000  # the thesis method's, reported beside
    assert d["method"] == "consistent" and d["allocator"] == "qp"


def test_ipk_thesis_snapshots_via_cli(capsys):
    if not SNAP_PATH.exists():
        pytest.skip("thesis_snapshot.json not available")
    for s in json.loads(SNAP_PATH.read_text())["snapshots"]:
        args = [str(v) for v in s["pose_m"]]
        code, out, _ = run(capsys, "ipk", *args, "--method", "thesis", "--allocator", "lp", "--json")
        d = json.loads(out)
        assert code == 0
        assert np.abs(np.array(d["lengths_m"]) - s["recomputed"]["L_m"]).max() < 5e-4
        assert np.abs(np.array(d["tensions_N"]) - s["recomputed"]["T_lp_N"]).max() < 0.5
        assert d["equilibrium_residual_N"] > 100
        code, out, _ = run(capsys, "ipk", *args, "--method", "thesis", "--allocator", "pi", "--json")
        assert np.abs(np.array(json.loads(out)["tensions_N"]) - s["recomputed"]["T_pi_N"]).max() < 0.5


def test_ipk_human_readable(capsys):
    code, out, _ = run(capsys, "ipk", "-29.4", "10.2", "1.5")
    assert code == 0 and "length m" in out and "equilibrium residual" in out
    with pytest.raises(json.JSONDecodeError):
        json.loads(out)


@pytest.mark.parametrize("argv,what", [
    (["ipk", "60", "0", "0"], "outside the feasible workspace"),
    (["ipk", "0", "0", "9"], "outside the feasible workspace"),
    (["ipk", "0", "0", "0", "--set", "tension.max_N=3000"], "no feasible tension distribution"),
    (["fpk", "1", "2", "3"], "expected 4 cable lengths"),
    (["fpk", "56", "56", "56", "-1"], "L4"),
    (["fpk", "56", "56", "56", "56", "--tensions", "1", "2"], "--tensions"),
])
def test_bad_input_exits_2_with_one_line(capsys, argv, what):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and what in err and "Traceback" not in err


def test_fpk_json_and_circular(capsys):
    code, out, _ = run(capsys, "ipk", "10", "-5", "2", "--json")
    d = json.loads(out)
    L = [str(v) for v in d["lengths_m"]]
    code, out, _ = run(capsys, "fpk", *L, "--json")
    f = json.loads(out)
    assert code == 0 and {"pose_m", "iterations", "residual"} <= set(f)
    assert np.abs(np.array(f["pose_m"]) - (10, -5, 2)).max() < 1e-6
    code, out, _ = run(capsys, "fpk", *L, "--tensions", *[str(v) for v in d["tensions_tower_N"]], "--json")
    assert np.abs(np.array(json.loads(out)["pose_m"]) - (10, -5, 2)).max() < 1e-6
    code, out, _ = run(capsys, "fpk", *L, "--method", "straight")
    assert code == 0 and out.startswith("pose ")
