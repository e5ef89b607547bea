"""`python -m winch_emulator settle`: reproduces the thesis snapshot's plant_checks; bad input -> exit 2."""

import json
import subprocess
import sys

import pytest

from winch_emulator.settle_cli import main

PLANT_CHECKS = [
    ([56.704] * 4, (0.0, 0.0, -1.04)),
    ([56.4967] * 4, (0.0, 0.0, 0.315)),
    ([56.54184] * 4, (0.0, 0.0, 0.0)),
    ([45.2592, 27.7265, 81.3824, 87.8745], (-30.19, 10.25, -0.537)),
    ([45.1334, 27.7154, 79.009, 86.6678], (-29.198, 10.187, 2.162)),
]


def _run(*args):
    return subprocess.run(
        [sys.executable, "-m", "winch_emulator", "settle", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize("lengths, expected", PLANT_CHECKS)
def test_cli_reproduces_plant_checks(lengths, expected):
    r = _run(*lengths, "--set", "cable.axial_stiffness_N=inf", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert max(abs(a - b) for a, b in zip(out["pose_m"], expected)) < 2e-3
    assert len(out["tensions_tower_N"]) == 4 and len(out["tensions_effector_N"]) == 4
    assert all(t > e > 0 for t, e in zip(out["tensions_tower_N"], out["tensions_effector_N"]))
    assert out["status"] == "ok" and out["slack"] == [False] * 4


def test_text_output(capsys):
    assert main(["56.54184", "56.54184", "56.54184", "56.54184", "--set", "cable.axial_stiffness_N=inf"]) == 0
    out = capsys.readouterr().out
    line = next(l for l in out.splitlines() if l.startswith("pose_m:"))
    assert max(abs(float(v)) for v in line.split()[1:]) < 1e-4
    assert "cable 4: tower 9905." in out
    assert not out.lstrip().startswith("{")


def test_json_has_no_nan_for_no_equilibrium(capsys):
    assert main(["70", "70", "70", "70", "--json"]) == 2
    cap = capsys.readouterr()
    out = json.loads(cap.out)  # strict JSON: null, not NaN
    assert out["status"] == "no_equilibrium" and out["pose_m"] == [None, None, None]
    assert "NaN" not in cap.out
    assert cap.err.count("\n") == 1 and "below the ground" in cap.err


def test_slack_reported_in_json(capsys):
    assert main(["56.54184", "56.54184", "56.54184", "80", "--set", "cable.axial_stiffness_N=inf", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "slack" and out["slack"] == [False, False, False, True]
    assert out["tensions_tower_N"][3] == 0.0


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["56", "56", "56"], "expected 4 lengths"),
        (["56", "56", "56", "56", "56"], "expected 4 lengths"),
        (["56", "56", "abc", "56"], "L3"),
        (["56", "56", "-3", "56"], "L3"),
        (["56", "0", "56", "56"], "L2"),
        (["56", "56", "56", "nan"], "L4"),
        (["56", "56", "56", "56", "--set", "cable.nope=1"], "cable.nope"),
        (["56", "56", "56", "56", "--set", "effector.mass_kg=-1"], "effector.mass_kg"),
        (["56", "56", "56", "56", "--robot", "/nonexistent/robot.toml"], "/nonexistent/robot.toml"),
        (["56", "56", "56", "56", "--bogus"], "--bogus"),
    ],
)
def test_bad_input_exit_2_one_line(capsys, argv, needle):
    assert main(argv) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    assert cap.err.count("\n") == 1 and needle in cap.err


def test_bad_input_subprocess_no_traceback():
    r = _run(56, 56, "x", 56)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert r.stdout == ""
