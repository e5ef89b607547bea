"""Scenario files (winch_emulator/scenario.py): every kind accepted, every bad file refused with exit 2
and one line naming what is wrong, on `cablebot run` and on `python -m winch_emulator`."""

import math

import pytest

from controller.cli import main as cablebot
from protocol import objects as obj
from protocol.errors import InputError
from protocol.robot import load_robot
from winch_emulator.run_cli import main as emulator
from winch_emulator.scenario import KINDS, load_scenario, parse_scenario

ROBOT = load_robot()

EVERY_KIND = """
[[event]]
at_s = 6.0
kind = "payload"
mass_kg = 100.0
ramp_s = 1.0

[[event]]
at_s = 4.0
kind = "force"
force_N = [300.0, 0.0, 0.0]
duration_s = 2.0

[[event]]
at_s = 10.0
kind = "break-cable"
node = 2

[[event]]
at_s = 1.0
kind = "freeze-encoder"
node = 3

[[event]]
at_s = 1.5
kind = "stop-heartbeat"

[[event]]
at_s = 2.0
kind = "raise-fault"
node = 1
code = 0x2310

[[event]]
at_s = 2.5
kind = "drop-tpdo"
share = 0.25

[[event]]
at_s = 3.0
kind = "delay-tpdo"
node = 4
cycles = 2
"""


def test_every_kind_of_cli_md_is_accepted():
    sc = parse_scenario(EVERY_KIND, ROBOT)
    assert sorted(e.kind for e in sc.events) == sorted(KINDS)
    by = {e.kind: e for e in sc.events}
    assert by["payload"].mass_kg == 100.0 and by["payload"].ramp_s == 1.0
    assert by["force"].force_N == (300.0, 0.0, 0.0) and by["force"].duration_s == 2.0
    assert by["break-cable"].node == 2 and by["break-cable"].value == 1
    assert by["stop-heartbeat"].node is None  # node omitted: every drive
    assert by["raise-fault"].value == 0x2310
    assert by["drop-tpdo"].value == 250  # per mille, the hook's unit
    assert by["delay-tpdo"].value == 2
    assert sc.needs_plant


def test_defaults_ramp_zero_force_forever():
    sc = parse_scenario('[[event]]\nat_s = 0\nkind = "payload"\nmass_kg = -10\n'
                        '[[event]]\nat_s = 1\nkind = "force"\nforce_N = [0, 0, -50]\n', ROBOT)
    assert sc.events[0].ramp_s == 0.0 and math.isinf(sc.events[1].duration_s)


BAD = [
    ("not toml [[[", "invalid TOML"),
    ("", "no [[event]]"),
    ("[meta]\nx = 1\n", "unknown key 'meta'"),
    ("event = 3\n", "event: expected [[event]] tables"),
    ('[[event]]\nat_s = 1\n', "kind is missing"),
    ('[[event]]\nat_s = 1\nkind = "wind"\n', "unknown kind 'wind'"),
    ('[[event]]\nkind = "stop-heartbeat"\n', "at_s is missing"),
    ('[[event]]\nat_s = -1\nkind = "stop-heartbeat"\n', "at_s = -1"),
    ('[[event]]\nat_s = "soon"\nkind = "stop-heartbeat"\n', "at_s = 'soon'"),
    ('[[event]]\nat_s = inf\nkind = "stop-heartbeat"\n', "must be finite"),
    ('[[event]]\nat_s = 1\nkind = "stop-heartbeat"\nnode = 9\n', "node 9 is not a drive"),
    ('[[event]]\nat_s = 1\nkind = "stop-heartbeat"\nnode = 2.0\n', "node = 2.0"),
    ('[[event]]\nat_s = 1\nkind = "stop-heartbeat"\nduration_s = 1\n', "unknown key 'duration_s'"),
    ('[[event]]\nat_s = 1\nkind = "break-cable"\n', "node is missing"),
    ('[[event]]\nat_s = 1\nkind = "payload"\n', "mass_kg is missing"),
    ('[[event]]\nat_s = 1\nkind = "payload"\nmass_kg = 10\nramp_s = -1\n', "ramp_s = -1"),
    ('[[event]]\nat_s = 1\nkind = "payload"\nmass_kg = -300\n', "would leave the end-effector"),
    ('[[event]]\nat_s = 1\nkind = "force"\nforce_N = [1, 2]\n', "force_N"),
    ('[[event]]\nat_s = 1\nkind = "force"\nforce_N = [1, 2, nan]\n', "must be finite"),
    ('[[event]]\nat_s = 1\nkind = "force"\nforce_N = [1, 2, 3]\nduration_s = 0\n', "duration_s = 0"),
    ('[[event]]\nat_s = 1\nkind = "raise-fault"\n', "code is missing"),
    ('[[event]]\nat_s = 1\nkind = "raise-fault"\ncode = 0\n', "code = 0x0"),
    ('[[event]]\nat_s = 1\nkind = "raise-fault"\ncode = 0x10000\n', "code = 0x10000"),
    ('[[event]]\nat_s = 1\nkind = "drop-tpdo"\nshare = 1.5\n', "share = 1.5"),
    ('[[event]]\nat_s = 1\nkind = "delay-tpdo"\ncycles = 17\n', "cycles = 17"),
    ('[[event]]\nat_s = 1\nkind = "delay-tpdo"\ncycles = 1.5\n', "cycles = 1.5"),
    ('[[event]]\nat_s = 1\nkind = "stop-heartbeat"\n[[event]]\nat_s = 2\nkind = "freeze"\n', "event 2"),
]


@pytest.mark.parametrize("text, says", BAD)
def test_a_bad_scenario_is_refused_naming_what_is_wrong(text, says):
    with pytest.raises(InputError) as e:
        parse_scenario(text, ROBOT, "bad.toml")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("--scenario bad.toml: ") and says in msg, msg


@pytest.mark.parametrize("text, says", BAD)
def test_cablebot_run_exits_2_on_a_bad_scenario_before_anything_runs(text, says, tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    logs = tmp_path / "logs"
    code = cablebot(["run", "--lockstep", "--plant", "static", "--scenario", str(f), "--log-dir", str(logs)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and says in err[0] and str(f) in err[0], err
    assert not logs.exists()  # nothing ran


@pytest.mark.parametrize("text, says", BAD[:12:3])
def test_the_emulator_exits_2_on_a_bad_scenario(text, says, tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    code = emulator(["--interface", "virtual", "--channel", "x", "--plant", "static", "--scenario", str(f)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and says in err[0], err


def test_a_missing_or_binary_scenario_file(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        load_scenario(tmp_path / "nope.toml", ROBOT)
    f = tmp_path / "bin.toml"
    f.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(InputError, match="bin.toml"):
        load_scenario(f, ROBOT)


def test_nodes_are_checked_against_the_plants_robot():
    robot = ROBOT.with_overrides(["winch.2.node_id=12"])
    text = '[[event]]\nat_s = 1\nkind = "break-cable"\nnode = 12\n'
    assert parse_scenario(text, robot).events[0].node == 12
    with pytest.raises(InputError, match="node 12 is not a drive"):
        parse_scenario(text, ROBOT)


def test_the_fault_kinds_write_the_hooks_of_0x2000():
    from winch_emulator.scenario import HOOK_OF_KIND

    assert HOOK_OF_KIND == {"break-cable": obj.HOOK_BREAK_CABLE, "freeze-encoder": obj.HOOK_FREEZE_ENCODER,
                            "stop-heartbeat": obj.HOOK_HEARTBEAT_STOP, "raise-fault": obj.HOOK_RAISE_FAULT,
                            "drop-tpdo": obj.HOOK_TPDO_DROP_PER_MILLE, "delay-tpdo": obj.HOOK_TPDO_DELAY_CYCLES}


def test_the_emulator_process_starts_with_a_scenario_and_a_plant(tmp_path):
    import os
    import subprocess
    import sys

    f = tmp_path / "every.toml"
    f.write_text(EVERY_KIND)
    out = subprocess.run([sys.executable, "-m", "winch_emulator", "--interface", "virtual", "--channel", "scn-proc",
                          "--plant", "static", "--plant-set", "effector.mass_kg=300", "--scenario", str(f),
                          "--duration", "0.3"], capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    assert out.returncode == 0 and out.stdout == "" and out.stderr == "", out.stderr
