"""`python -m winch_emulator modes X Y Z [--robot FILE] [--set KEY=VALUE]... [--json]`.

The end-effector's small-motion dynamics at a pose (m, frame {A}) with the cables at the lengths at
which the plant rests there (:mod:`winch_emulator.modes`). JSON keys (cli.md): ``pose_m``,
``lengths_m``, ``stiffness_N_m`` (3 rows, N/m), ``frequencies_hz`` (ascending), ``mode_shapes``
(unit vectors, one per frequency), plus ``mass_kg``.

Exit codes: 0 done; 2 bad input (not three numbers, an invalid robot description, a pose at which
the plant cannot rest, e.g. directly below an anchor or with a cable that cannot be taut).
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
        raise InputError(f"modes: {message}")


def _parse_pose(texts: list[str]) -> list[float]:
    if len(texts) != 3:
        raise InputError(f"modes: expected a pose X Y Z (m), got {len(texts)} values")
    out = []
    for name, text in zip("XYZ", texts):
        try:
            value = float(text)
        except ValueError:
            raise InputError(f"modes: {name} {text!r} is not a number") from None
        if not math.isfinite(value):
            raise InputError(f"modes: {name} must be finite, got {text}")
        out.append(value)
    return out


def to_json(m) -> dict:
    return {
        "pose_m": [float(v) for v in m.pose_m],
        "lengths_m": [float(v) for v in m.lengths_m],
        "stiffness_N_m": [[float(v) for v in row] for row in m.stiffness_N_m],
        "frequencies_hz": [float(v) for v in m.frequencies_hz],
        "mode_shapes": [[float(v) for v in row] for row in m.mode_shapes],
        "mass_kg": float(m.mass_kg),
    }


def _text(m) -> str:
    x, y, z = m.pose_m
    lines = [f"pose_m: {x:.6f} {y:.6f} {z:.6f}", "lengths_m: " + " ".join(f"{v:.6f}" for v in m.lengths_m),
             "stiffness_N_m (K = -dF/dp):"]
    lines += ["  " + " ".join(f"{v:13.6e}" for v in row) for row in m.stiffness_N_m]
    lines.append(f"mass_kg: {m.mass_kg:.3f}")
    for f, shape in zip(m.frequencies_hz, m.mode_shapes):
        lines.append(f"mode {f:8.4f} Hz  shape " + " ".join(f"{(v if abs(v) >= 5e-5 else 0.0):+.4f}" for v in shape))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = _Parser(prog="python -m winch_emulator modes", description=__doc__.splitlines()[2])
    parser.add_argument("pose", nargs="*", help="X Y Z, m, frame {A}")
    parser.add_argument("--robot", default=None, help="robot description (TOML)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--json", action="store_true")
    try:
        args, extra = parser.parse_known_args(argv)
        pose = list(args.pose)
        for item in extra:  # negative coordinates look like options to argparse
            try:
                float(item)
            except ValueError:
                raise InputError(f"modes: unrecognised argument {item}") from None
            pose.append(item)
        robot = load_robot(args.robot, args.overrides)
        p = _parse_pose(pose)
        from winch_emulator.modes import modes

        try:
            result = modes(robot, p)
        except (RuntimeError, ValueError, ZeroDivisionError, OverflowError) as exc:
            raise InputError(f"modes: the plant cannot rest at {p}: {exc}") from None
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(to_json(result), allow_nan=False))
    else:
        print(_text(result))
    return 0
