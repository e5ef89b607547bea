"""`cablebot ctl` (controller/commands/ctl.py): verbs to requests, human output, exit codes."""

from __future__ import annotations

import pytest

from controller.cli import main
from controller.commands.ctl import human_state, request_of
from protocol.errors import InputError

from test_service_server import robot, server  # noqa: F401 - the fixtures


def test_verbs_become_the_contracts_requests(tmp_path):
    assert request_of("goto", ["1", "2", "3", "--speed", "0.2"]) == ("goto", {"pose_m": [1.0, 2.0, 3.0], "speed_m_s": 0.2}, None)
    assert request_of("jog", ["0.1", "0", "0", "--for", "2"]) == ("jog", {"velocity_m_s": [0.1, 0.0, 0.0]}, 2.0)
    assert request_of("path", ["thesis"]) == ("path", {"name": "thesis"}, None)
    f = tmp_path / "p.csv"
    f.write_text("x,y,z\n0,0,1\n1,0,1\n")
    assert request_of("path", [str(f)])[1] == {"waypoints_m": [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]}
    assert request_of("reference", ["-3", "-4", "1"])[1] == {"pose_m": [-3.0, -4.0, 1.0]}
    for verb, words in (("goto", ["1", "2"]), ("goto", ["1", "2", "x"]), ("goto", ["1", "2", "nan"]),
                        ("jog", ["1", "0", "0", "--for"]), ("stop", ["now"]), ("path", [])):
        with pytest.raises(InputError):
            request_of(verb, words)


def test_the_human_status_is_one_rounded_line_per_fact():
    s = {"state": "idle", "job": None, "queue": 0, "pose_m": [1.23456, 2.0, 3.0], "velocity_m_s": [0.0, 0.0, 0.0],
         "target_m": [1.2, 2.0, 3.0], "tensions_N": [12345.678, 1.0, 2.0, 3.0], "mass_kg": 258.61,
         "faults": [{"kind": "estop", "reason": "estop by the operator"}], "causes": ["the drives are still stopping"],
         "reference": {"source": "persisted", "pose_m": [1.0, 2.0, 3.0]}, "cycle": 5,
         "cycle_time_us": {"p50": 500.4, "p99": 900.6, "max": 1000.0}, "overruns": 0}
    out = human_state(s)
    assert "pose 1.235 2.000 3.000 m" in out and "tensions 12346 1 2 3 N" in out and "mass 258.6 kg" in out
    assert "reference persisted at 1.000 2.000 3.000 m" in out and "fault estop: estop by the operator" in out
    assert "cause the drives are still stopping" in out


def test_exit_codes(server, capsys):  # noqa: F811
    sock = str(server.path)
    assert main(["ctl", "--socket", sock, "status"]) == 0
    assert "state starting" in capsys.readouterr().out
    assert main(["ctl", "--socket", sock, "goto", "0", "0", "1"]) == 3          # refused: starting
    assert "refused" in capsys.readouterr().err
    assert main(["ctl", "--socket", sock, "goto", "0", "0"]) == 2               # bad input
    assert main(["ctl", "--socket", sock + ".none", "status"]) == 1             # no controller
    assert "no controller" in capsys.readouterr().err
    assert main(["ctl", "--socket", sock, "--json", "status"]) == 0
    assert '"state": "starting"' in capsys.readouterr().out
