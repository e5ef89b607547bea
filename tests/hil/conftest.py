"""Fixtures of the vcan hardware-in-loop suite: every test here needs a real SocketCAN ``vcan0``.

Run through ``tests/hil/run_suite.py``, which provides ``vcan0`` natively or inside a virtme-ng
guest. Run by hand with ``pytest -m vcan tests/hil`` where ``vcan0`` is up.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from hil_support import CHANNEL, vcan_up

HERE = Path(__file__).resolve().parent


SELFTEST = HERE / "test_selftest_fail.py"


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    # Everything under tests/hil is a vcan test; the marker lets pyproject's default
    # `-m 'not vcan'` keep them out of the unit suite.
    for item in items:
        if Path(str(item.fspath)).resolve().is_relative_to(HERE):
            item.add_marker(pytest.mark.vcan)
    # The deliberately failing self-test runs only when asked for (run_suite.py --selftest-fail).
    if os.environ.get("CABLEBOT_HIL_SELFTEST_FAIL") != "1":
        dropped = [i for i in items if Path(str(i.fspath)).resolve() == SELFTEST]
        if dropped:
            config.hook.pytest_deselected(items=dropped)
            items[:] = [i for i in items if i not in dropped]


@pytest.fixture(scope="session")
def vcan0() -> str:
    """The SocketCAN channel, failing (not skipping) when it is absent: a missing vcan0 is a
    broken set-up, and the runner decides whether the suite may be skipped, not the tests."""
    ok, why = vcan_up(CHANNEL)
    if not ok:
        pytest.fail(f"{CHANNEL} is not available ({why}); run tests/hil/run_suite.py, which creates it "
                    f"natively or in a virtme-ng guest")
    return CHANNEL
