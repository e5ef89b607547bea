"""The vcan suite's runner (tests/hil/run_suite.py) outside any guest: how long it lets the guest run."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "hil"))
import run_suite  # noqa: E402


@pytest.fixture
def env(monkeypatch):
    monkeypatch.delenv("CABLEBOT_HIL_VM_TIMEOUT", raising=False)
    monkeypatch.delenv("CABLEBOT_HIL_VM_DEADLINE", raising=False)
    return monkeypatch


def test_the_guest_gets_1500_s_by_default(env):
    assert run_suite.vm_timeout_s(now=0.0) == 1500.0


def test_a_deadline_gives_the_guest_what_is_left_of_it_when_it_boots(env):
    # CI's deadline: the guest's time is counted at boot, after the runner's own install, so a slow
    # install shortens the guest's time instead of pushing the whole run past the deadline.
    env.setenv("CABLEBOT_HIL_VM_DEADLINE", "10000")
    assert run_suite.vm_timeout_s(now=7000.0) == 3000.0
    assert run_suite.vm_timeout_s(now=7500.0) == 2500.0
    # a deadline nearly spent still lets the suite run (and fail loudly) rather than skip it
    assert run_suite.vm_timeout_s(now=9900.0) == 1500.0


def test_an_explicit_timeout_wins_over_the_deadline(env):
    env.setenv("CABLEBOT_HIL_VM_DEADLINE", "10000")
    env.setenv("CABLEBOT_HIL_VM_TIMEOUT", "2222")
    assert run_suite.vm_timeout_s(now=7000.0) == 2222.0
