"""A deliberately failing test: ``run_suite.py --selftest-fail`` (CABLEBOT_HIL_SELFTEST_FAIL=1)
selects it to prove that a test failing inside the guest (or natively) makes the runner, and so
``.ci/run``, fail. Without that flag conftest.py deselects it (reported as deselected).
"""

import os

import pytest


@pytest.mark.vcan
def test_selftest_failure_reaches_exit_status(vcan0):
    assert os.environ.get("CABLEBOT_HIL_SELFTEST_FAIL") != "1", \
        "deliberate failure (--selftest-fail): the runner must exit non-zero"
