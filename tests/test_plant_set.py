"""`--plant-set` makes the real robot (the embedded rig's plant, drives and sensors) differ from the
controller's model; `--plant` chooses the plant; both are recorded. Lockstep, embedded rig."""

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from controller.cli import main as cablebot
from protocol.errors import InputError
from protocol.robot import load_robot
from protocol.units import scaling_from_robot
from winch_emulator.run_cli import main as emulator
from winch_emulator.sensors import LoadCell, make_rng

HEAVY = "effector.mass_kg=358.6"


def _run(tmp_path, capsys, *argv):
    # The static twin has no inertia: the controller's feed-forward and payload estimation (on by
    # default, for the real robot) are off here, so the controller keeps the model's mass and statics.
    code = cablebot(["run", "--lockstep", "--duration", "1.5", "--json", "--no-report",
                     "--log-dir", str(tmp_path), "--run-id", "r", "--feedforward", "off", "--mass-estimation", "off",
                     *argv])
    out = capsys.readouterr()
    assert code == 0, out.err
    return json.loads(out.out), Path(tmp_path) / "r"


def test_a_heavier_plant_than_the_model(tmp_path, capsys):
    summary, run_dir = _run(tmp_path, capsys, "--plant", "static", "--plant-set", HEAVY)
    assert summary["plant"] == "static"
    assert summary["mass_true_kg"]["final"] == pytest.approx(358.6)  # the plant's, not the model's
    run = json.loads((run_dir / "run.json").read_text())
    assert run["robot"]["effector"]["mass_kg"] == 258.6          # the controller's model
    assert run["plant_robot"]["effector"]["mass_kg"] == 358.6    # the real robot
    assert run["plant"] == "static"
    with open(run_dir / "cycles.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "1"]
    assert rows and all(float(r["mass_true_kg"]) == pytest.approx(358.6) for r in rows)
    # The truth is the heavier robot's: its towers carry more than the model's allocation asks for.
    true = np.array([[float(r[f"tension_true_{i}"]) for i in range(1, 5)] for r in rows])
    cmd = np.array([[float(r[f"tension_cmd_{i}"]) for i in range(1, 5)] for r in rows])
    assert true.sum(axis=1).mean() > cmd.sum(axis=1).mean() + 0.2 * 100 * 9.81


def test_the_same_run_without_plant_set_has_the_models_mass(tmp_path, capsys):
    summary, run_dir = _run(tmp_path, capsys, "--plant", "static")
    assert summary["mass_true_kg"]["final"] == pytest.approx(258.6)
    assert summary["tracking_error_mm"]["max"] < 1.0  # the static twin of the model: sub-mm
    run = json.loads((run_dir / "run.json").read_text())
    assert run["plant_robot"] == run["robot"]


def test_set_changes_both_descriptions(tmp_path, capsys):
    summary, run_dir = _run(tmp_path, capsys, "--plant", "static", "--set", "effector.mass_kg=300",
                            "--plant-set", "load_cell.gain=1.01")
    run = json.loads((run_dir / "run.json").read_text())
    assert run["robot"]["effector"]["mass_kg"] == 300 and run["plant_robot"]["effector"]["mass_kg"] == 300
    assert run["plant_robot"]["load_cell"]["gain"] == 1.01 and run["robot"]["load_cell"]["gain"] == 1.0
    assert summary["mass_true_kg"]["final"] == pytest.approx(300.0)


@pytest.mark.parametrize("argv, says", [
    (["--plant-set", "effector.mass_kg=-1"], "effector.mass_kg: must be > 0"),
    (["--plant-set", "effector.mass"], "--plant-set 'effector.mass': expected KEY=VALUE"),
    (["--plant-set", "effector.colour=red"], "--plant-set effector.colour: unknown key"),
    (["--plant-set", "winch.7.anchor_m=[0,0,0]"], "--plant-set winch.7.anchor_m: there is no winch 7"),
    (["--plant-set", "load_cell.gain=0"], "load_cell.gain: must be > 0"),
    (["--plant", "wobbly"], "--plant"),
    (["--plant", "static", "--interface", "virtual", "--channel", "x"], "--plant"),
])
def test_bad_plant_options_exit_2_with_one_line(argv, says, tmp_path, capsys):
    try:
        code = cablebot(["run", "--lockstep", "--log-dir", str(tmp_path / "logs"), *argv])
    except SystemExit as exc:  # argparse's own refusals (one line, exit 2: controller/cli.py)
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and says in err[0], err
    assert not (tmp_path / "logs").exists()


def test_the_emulator_takes_the_same_plant_options(capsys):
    code = emulator(["--interface", "virtual", "--channel", "x", "--plant-set", "effector.colour=red"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--plant-set effector.colour: unknown key" in err[0]
    code = emulator(["--interface", "virtual", "--channel", "plant-set-ok", "--plant", "static",
                     "--plant-set", HEAVY, "--duration", "0.1"])
    assert code == 0


def test_json_reports_the_plant(tmp_path, capsys):
    summary, _ = _run(tmp_path, capsys, "--plant", "static")
    assert summary["plant"] == "static" and "mass_true_kg" in summary


def test_the_load_cell_applies_its_gain_and_offset():
    robot = load_robot(None, ["load_cell.noise_N=0", "load_cell.gain=1.05", "load_cell.offset_N=-30"])
    sc = scaling_from_robot(robot)
    cell = LoadCell.from_robot(robot, sc, make_rng(0, 0))
    assert cell.read(10000.0) == sc.tension_to_units(1.05 * 10000.0 - 30.0)
    plain = LoadCell.from_robot(load_robot(None, ["load_cell.noise_N=0"]), sc, make_rng(0, 0))
    assert plain.read(10000.0) == sc.tension_to_units(10000.0)


def test_one_winchs_load_cell_has_its_own_gain_and_offset():
    robot = load_robot(None, ["load_cell.noise_N=0", "load_cell.gain=1.05", "winch.2.load_cell_gain=1.2",
                              "winch.3.load_cell_offset_N=40"])
    sc = scaling_from_robot(robot)
    cells = [LoadCell.from_robot(robot, sc, make_rng(0, i), i) for i in range(4)]
    reads = [c.read(10000.0) for c in cells]
    assert reads[0] == reads[3] == sc.tension_to_units(1.05 * 10000.0)
    assert reads[1] == sc.tension_to_units(1.2 * 10000.0)
    assert reads[2] == sc.tension_to_units(1.05 * 10000.0 + 40.0)
    for bad, msg in (("winch.2.load_cell_gain=0", "winch.2.load_cell_gain: must be > 0"),
                     ("winch.2.load_cell_offset_N=inf", "winch.2.load_cell_offset_N: must be finite"),
                     ("winch.2.load_cell_gains=1.1", "unknown key 'load_cell_gains' of a winch")):
        with pytest.raises(InputError, match=re.escape(msg)):
            load_robot(None, [bad])


def test_a_load_cell_gain_on_the_plant_reaches_the_controllers_readings(tmp_path, capsys):
    summary, run_dir = _run(tmp_path, capsys, "--plant", "static", "--plant-set", "load_cell.gain=1.1",
                            "--plant-set", "load_cell.noise_N=0")
    with open(run_dir / "cycles.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "1"]
    ratio = np.median([float(r["tension_meas_1"]) / float(r["tension_true_1"]) for r in rows])
    assert ratio == pytest.approx(1.1, abs=2e-3)


def test_one_drives_load_cell_gain_on_the_plant_reaches_that_drives_readings_only(tmp_path, capsys):
    summary, run_dir = _run(tmp_path, capsys, "--plant", "static", "--plant-set", "winch.2.load_cell_gain=1.1",
                            "--plant-set", "load_cell.noise_N=0")
    run = json.loads((run_dir / "run.json").read_text())
    assert run["plant_robot"]["winch"][1]["load_cell_gain"] == 1.1
    assert "load_cell_gain" not in run["robot"]["winch"][1]  # the controller's model does not know it
    with open(run_dir / "cycles.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "1"]
    ratio = [np.median([float(r[f"tension_meas_{i}"]) / float(r[f"tension_true_{i}"]) for r in rows])
             for i in range(1, 5)]
    assert ratio[1] == pytest.approx(1.1, abs=2e-3)
    for i in (0, 2, 3):
        assert ratio[i] == pytest.approx(1.0, abs=2e-3)


@pytest.mark.slow
def test_the_report_shows_the_plants_truth_beside_the_estimate(tmp_path, capsys):
    from controller.report import write_report

    sc = tmp_path / "payload.toml"
    sc.write_text('[[event]]\nat_s = 0.5\nkind = "payload"\nmass_kg = 50\nramp_s = 0.2\n')
    summary, run_dir = _run(tmp_path, capsys, "--plant", "static", "--plant-set", HEAVY, "--scenario", str(sc))
    result = write_report(run_dir)
    md = result.markdown.read_text()
    motion = md.split("## Motion", 1)[1].split("\n## ", 1)[0]
    assert "the static plant" in motion
    assert "differs from the controller's model" in motion
    assert "| effector.mass_kg | 258.6 | 358.6 |" in motion
    assert "true min, N" in motion and "measured - true rms, N" in motion
    assert "| 258.6 | 358.6 | 408.6 | 408.6 |" in motion  # model | true min | true max | true final
    assert "| 0.50 | payload | all | 50.0 kg over 0.20 s | 0.50 |" in motion  # ... and when it took effect
    assert "fig_mass.png" in result.figures and "](fig_mass.png)" in md
    assert result.problems == []


@pytest.mark.slow
def test_a_twin_plant_is_called_one_in_the_report(tmp_path, capsys):
    from controller.report import write_report

    _summary, run_dir = _run(tmp_path, capsys, "--plant", "static")
    motion = write_report(run_dir).markdown.read_text().split("## Motion", 1)[1]
    assert "a twin" in motion
