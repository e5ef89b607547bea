"""`python -m winch_emulator settle L1 .. Ln [--robot FILE] [--set KEY=VALUE]... [--json]`.

The plant alone: where the end-effector comes to rest when the winches have paid out these
unstretched lengths (m). JSON keys (cli.md): ``pose_m``, ``tensions_tower_N``,
``tensions_effector_N``, plus ``status``, ``reason``, ``slack``, ``broken``, ``H_N``, ``V_N``,
``lowest_z_m``, ``iterations``, ``residual_N``, ``converged``. Non-finite numbers are written as null.

Exit codes: 0 an equilibrium was found; 2 bad input (wrong number of lengths, a non-number, a
non-positive length, an invalid robot description) or lengths for which the plant has no equilibrium
above the ground (the JSON, with ``status`` "no_equilibrium", is still printed with --json);
1 the solver did not converge.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from protocol.errors import InputError
from protocol.robot import load_robot


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, no usage dump
        raise InputError(f"settle: {message}")


def _finite_or_none(values) -> list[float | None]:
    return [float(v) if math.isfinite(float(v)) else None for v in values]


def _parse_lengths(texts: list[str], n: int) -> list[float]:
    if len(texts) != n:
        raise InputError(f"settle: expected {n} lengths (one per cable of the robot), got {len(texts)}")
    out = []
    for i, text in enumerate(texts, start=1):
        try:
            value = float(text)
        except ValueError:
            raise InputError(f"settle: length L{i} {text!r} is not a number") from None
        if not math.isfinite(value) or value <= 0.0:
            raise InputError(f"settle: length L{i} must be a finite number > 0 m, got {text}")
        out.append(value)
    return out


def to_json(state) -> dict:
    """The JSON object of one plant state (NaN and inf become null)."""
    return {
        "pose_m": _finite_or_none(state.pose_m),
        "tensions_tower_N": _finite_or_none(state.tensions_tower_N),
        "tensions_effector_N": _finite_or_none(state.tensions_effector_N),
        "H_N": _finite_or_none(state.H_N),
        "V_N": _finite_or_none(state.V_N),
        "slack": [bool(v) for v in state.slack],
        "broken": [bool(v) for v in state.broken],
        "lowest_z_m": _finite_or_none(state.lowest_z_m),
        "status": state.status,
        "reason": state.reason,
        "iterations": int(state.iterations),
        "residual_N": state.residual_N if math.isfinite(state.residual_N) else None,
        "converged": bool(state.converged),
    }


def _text(state) -> str:
    lines = [f"status: {state.status}" + (f" ({state.reason})" if state.reason else "")]
    if state.status != "no_equilibrium":
        x, y, z = state.pose_m
        lines.append(f"pose_m: {x:.6f} {y:.6f} {z:.6f}")
        for i in range(len(state.slack)):
            flag = " broken" if state.broken[i] else (" slack" if state.slack[i] else "")
            lines.append(
                f"cable {i + 1}: tower {state.tensions_tower_N[i]:.3f} N, effector "
                f"{state.tensions_effector_N[i]:.3f} N, H {state.H_N[i]:.3f} N, V {state.V_N[i]:.3f} N{flag}"
            )
        lines.append(f"iterations: {state.iterations}, residual: {state.residual_N:.3g} N")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = _Parser(prog="python -m winch_emulator settle", description=__doc__.splitlines()[2])
    # Lengths are taken as strings so that a bad one is named, and negative numbers are not options.
    parser.add_argument("lengths", nargs="*", help="paid-out unstretched cable lengths, m")
    parser.add_argument("--robot", default=None, help="robot description (TOML)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--json", action="store_true")
    try:
        args, extra = parser.parse_known_args(argv)
        # Negative numbers look like options to argparse: treat them as (invalid) lengths.
        lengths = list(args.lengths)
        for item in extra:
            try:
                float(item)
            except ValueError:
                raise InputError(f"settle: unrecognised argument {item}") from None
            lengths.append(item)
        robot = load_robot(args.robot, args.overrides)
        values = _parse_lengths(lengths, robot.n_cables)
        from winch_emulator.plant import Plant

        state = Plant(robot).settle(values)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(to_json(state), allow_nan=False))
    else:
        print(_text(state))
    if state.status == "no_equilibrium":
        print(f"error: settle: no equilibrium for lengths {values}: {state.reason}", file=sys.stderr)
        return 2
    if not state.converged:
        print(f"error: settle: the plant solver did not converge: {state.reason}", file=sys.stderr)
        return 1
    return 0
