"""rig_bench (the loop's cost on the paced embedded rig): its figures come from the run folders, its
bad input is one line and exit 2."""

import json

import pytest

from controller.commands import rig_bench


def test_bad_input_is_one_line_and_exit_2(capsys):
    assert rig_bench.main(["--runs", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--runs" in err[0]


@pytest.mark.slow
@pytest.mark.paced
def test_a_short_run_reports_the_cycle_and_its_stages_from_the_run_folder(tmp_path, capsys):
    rc = rig_bench.main(["--runs", "1", "--seconds", "1", "--plant", "static", "--log-dir", str(tmp_path), "--json"])
    out = json.loads(capsys.readouterr().out)
    (run,) = out["runs"]
    assert rc in (0, 1)  # (1: an overrun or a fault, which a shared machine may give a paced run)
    assert run["run_dir"].startswith(str(tmp_path)) and not run["plant_after_tpdo"]
    if run["t_cycle_us"] is not None:
        assert 0 < run["t_cycle_us"]["p50"] <= run["t_cycle_us"]["max"]
        assert set(run["stages_p50_us"]) == {"read", "estimate", "plan", "allocate", "ipk", "write", "safety"}
