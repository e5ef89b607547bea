"""`cablebot bench`'s floor (controller.offline.bench.stage_floors): each cycle stage's compiled code
alone, reported per stage and per call; with the JIT off there is no compiled code and it says why."""

import math

import numpy as np
import pytest

pytest.importorskip("numba")

from controller.loop.trajectories_data import THESIS_POSES_M  # noqa: E402
from controller.mechanics.model import RobotModel  # noqa: E402
from controller.offline.bench import sample_path, stage_floors  # noqa: E402
from protocol.robot import load_robot  # noqa: E402


@pytest.fixture(scope="module")
def model_path():
    return RobotModel.from_description(load_robot(None)), sample_path(THESIS_POSES_M, 0.5, 1e-3)[:50]


def test_floors_per_stage_and_per_call(model_path, monkeypatch):
    monkeypatch.delenv("CABLEBOT_NO_JIT", raising=False)
    monkeypatch.delenv("NUMBA_DISABLE_JIT", raising=False)
    model, path = model_path
    f = stage_floors(model, path, "quick")
    assert set(f) == {"estimate", "allocate", "ipk", "parts"}
    parts = f["parts"]
    assert set(parts) == {"fpk_track_step", "tension_consistency", "kalman", "loop_allocate", "piqp_update_solve",
                          "loop_finish"}
    assert all(isinstance(v, float) and v > 0 and math.isfinite(v) for v in parts.values())
    assert np.isclose(f["estimate"], parts["fpk_track_step"] + parts["tension_consistency"] + parts["kalman"],
                      atol=2e-3)
    assert np.isclose(f["allocate"], parts["loop_allocate"] + parts["piqp_update_solve"], atol=2e-3)
    assert f["ipk"] == parts["loop_finish"]


def test_floors_say_why_without_the_jit(model_path, monkeypatch):
    monkeypatch.setenv("CABLEBOT_NO_JIT", "1")
    model, path = model_path
    assert stage_floors(model, path, "quick") == {"reason": "CABLEBOT_NO_JIT=1"}
