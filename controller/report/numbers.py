"""Figures as a person reads them: the one place that rounds numbers for people.

``human`` (significant figures) for the terminal summaries and the report's free-standing figures,
``fmt`` (fixed decimals) for table columns that share one resolution (times in us to 0.1 us).
Machine-read outputs (``--json``, run.json, the CSVs) never go through here: they keep full precision.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def _special(v: Any) -> str | None:
    """The text of what is not a finite float (None, bools, ints, NaN, infinities, non-numbers),
    or None for a finite float."""
    if v is None:
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    if math.isnan(x):
        return "-"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return None


def human(v: Any, sig: int = 3) -> str:
    """``v`` to ``sig`` significant figures, keeping every digit of the integer part, trailing zeros
    dropped: 1125.6822 -> '1126', 39.62 -> '39.6', 0.15736 -> '0.157', 0.0361 -> '0.0361',
    2.0 -> '2'; below 1e-4 in exponent form (4.2e-05). Ints as they are, '-' for None and NaN."""
    s = _special(v)
    if s is not None:
        return s
    x = float(v)
    if x == 0.0:
        return "0"
    mag = math.floor(math.log10(abs(x)))
    if mag < -4:
        mant, _, exp = f"{x:.{sig - 1}e}".partition("e")
        return (mant.rstrip("0").rstrip(".") if "." in mant else mant) + "e" + exp
    text = f"{x:.{max(0, sig - 1 - mag)}f}"
    if "." in text:
        text = text.rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def fmt(v: Any, digits: int = 1) -> str:
    """``v`` with ``digits`` decimals; '-' for None and NaN, 'inf' for infinity, ints as they are."""
    s = _special(v)
    return s if s is not None else f"{float(v):.{digits}f}"


def human_json(obj: Any, sig: int = 3) -> str:
    """JSON-like text of ``obj`` (dicts, lists, strings, numbers) with every number through
    :func:`human`: for event details and summary values shown to people."""
    if isinstance(obj, dict):
        return "{" + ", ".join(f"{_json_str(k)}: {human_json(v, sig)}" for k, v in obj.items()) + "}"
    if isinstance(obj, (list, tuple)):
        return "[" + ", ".join(human_json(v, sig) for v in obj) + "]"
    if isinstance(obj, str):
        return _json_str(obj)
    if obj is None or isinstance(obj, (bool, np.bool_)):
        return "null" if obj is None else ("true" if obj else "false")
    return human(obj, sig)


def _json_str(s: Any) -> str:
    return json.dumps(str(s))
