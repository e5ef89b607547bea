"""Bad robot descriptions and --set values, through the CLI: exit 2, one line naming the key."""

import pytest

from controller.cli import main
from protocol.robot import DEFAULT_ROBOT
from importlib import resources

THESIS = resources.files("protocol.robots").joinpath(DEFAULT_ROBOT).read_text()


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def check(capsys, argv, what):
    code, out, err = run(capsys, *argv)
    assert code == 2, err
    assert out == ""
    assert err.count("\n") == 1 and "Traceback" not in err
    assert what in err, err


@pytest.mark.parametrize("setting,what", [
    ("cable.bogus=1", "cable.bogus"),
    ("nonsense=1", "nonsense"),
    ("effector.mass_kg=0", "effector.mass_kg"),
    ("effector.mass_kg=-3", "effector.mass_kg"),
    ("effector.mass_kg=nan", "effector.mass_kg"),
    ("cable.diameter_m=inf", "cable.diameter_m"),
    ("cable.axial_stiffness_N=-1", "cable.axial_stiffness_N"),
    ("tension.min_N=5000", "tension.min_N"),  # with max 3000 below
    ("gravity_m_s2=abc", "gravity_m_s2"),
    ("winch.2.anchor_m=[-46.55, -31.1, 7.6]", "winch.2.anchor_m"),  # coincides with winch 1
    ("winch.9.node_id=3", "winch.9"),
    ("mass", "expected KEY=VALUE"),
])
def test_bad_set_values(capsys, setting, what):
    extra = ["--set", "tension.max_N=3000"] if setting.startswith("tension.min_N") else []
    check(capsys, ["ipk", "0", "0", "0", "--set", setting, *extra], what)


def test_fewer_than_four_winches(tmp_path, capsys):
    text = THESIS.rsplit("[[winch]]", 1)[0]
    f = tmp_path / "three.toml"
    f.write_text(text)
    check(capsys, ["ipk", "0", "0", "0", "--robot", str(f)], "at least 4 winches")


def test_invalid_toml_and_unreadable_file(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text("this is = = not toml")
    check(capsys, ["fpk", "56", "56", "56", "56", "--robot", str(f)], "invalid TOML")
    check(capsys, ["ipk", "0", "0", "0", "--robot", str(tmp_path / "missing.toml")], "cannot read")


def test_unknown_key_in_file(tmp_path, capsys):
    f = tmp_path / "extra.toml"
    f.write_text(THESIS.replace("[cable]\n", "[cable]\ncolour = 1\n"))
    check(capsys, ["ipk", "0", "0", "0", "--robot", str(f)], "cable.colour")


def test_a_valid_override_changes_the_result(capsys):
    import json

    c1, o1, _ = run(capsys, "ipk", "0", "0", "0", "--json")
    c2, o2, _ = run(capsys, "ipk", "0", "0", "0", "--json", "--set", "effector.mass_kg=300")
    assert c1 == c2 == 0
    assert json.loads(o2)["tensions_N"][0] > json.loads(o1)["tensions_N"][0]
