"""ruckig's ``calculate``, its result always a value and never an exception.

ruckig's Python binding (0.19) names only some of the C++ library's results in its ``Result`` enum: a
result it has no name for (``-101``, ErrorTrajectoryDuration: the profile would exceed ruckig's
duration limits, e.g. a ``minimum_duration`` of hours; ``-102`` positional limits, ...) comes out of
``calculate`` as ``ValueError: -101 is not a valid Result``. On the cycle (the recovery, the service's
motions) that would be an exception out of the loop instead of a failed profile with its fallback.
"""

from __future__ import annotations

import re
from typing import Any

_UNNAMED = re.compile(r"^\s*(-?\d+) is not a valid Result")


def calculate(otg: Any, inp: Any, traj: Any) -> Any:
    """``otg.calculate(inp, traj)``: its ``Result``, or the result's integer code when the binding has
    no name for it (callers compare with ``Result.Working`` / ``Result.Finished``: a code is neither)."""
    try:
        return otg.calculate(inp, traj)
    except ValueError as exc:
        m = _UNNAMED.match(str(exc))
        if m is None:
            raise
        return int(m.group(1))
