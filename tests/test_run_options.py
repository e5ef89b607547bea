"""`cablebot run` refuses option combinations that could not work, before anything is sent."""

from controller.cli import main


def test_a_rate_too_low_for_the_master_heartbeat_timeout_is_refused(capsys, tmp_path):
    # At 4 Hz the master's heartbeat (sent at most once per cycle) is 250 ms apart: the drives'
    # 250 ms consumer timeout would declare a healthy master lost.
    code = main(["run", "--rate", "4", "--lockstep", "--duration", "1", "--log-dir", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "bus.master_heartbeat_timeout_ms" in err[0]
    assert not any(tmp_path.iterdir())  # no run folder: nothing ran


def test_the_same_rate_runs_with_a_longer_timeout(capsys, tmp_path):
    # --plant static: this is about the options; at 4 Hz a lockstep SYNC of the dynamic plant is 250
    # sub-steps (13 ms idle, far more on a loaded machine), which this test does not need to wait for.
    code = main(["run", "--rate", "4", "--lockstep", "--duration", "1", "--log-dir", str(tmp_path),
                 "--set", "bus.master_heartbeat_timeout_ms=1000", "--json", "--plant", "static", "--no-report"])
    assert code == 0


def test_a_non_positive_rate_or_duration_is_bad_input(capsys, tmp_path):
    for argv in (["--rate", "0"], ["--rate", "nan"], ["--rate", "2000"], ["--duration", "-1"]):
        code = main(["run", "--lockstep", "--log-dir", str(tmp_path), *argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and argv[0] in err[0], (argv, err)
