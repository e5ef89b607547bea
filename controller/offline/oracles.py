"""Oracles for offline studies: the controller told the plant's truth instead of the estimator's.

An oracle is hung on :attr:`controller.loop.cycle.ControlCycle.oracle` (None in every normal run) and
is called around the cycle's estimate stage, with the plant's truth at this cycle's SYNC (an object
with ``pose_m`` (3, m, frame {A}), ``velocity_m_s`` (3, m/s, {A}) and ``mass_kg`` (kg: the effector's
plus the payload), e.g. the emulator's ``PlantTruth``) from a callable given by the command that
composed the embedded rig (``controller`` never imports ``winch_emulator``):

- ``mass``: the payload estimate replaced by the plant's true mass. Before the estimator's update its
  mass state is set to the truth (so its FPK's equilibrium rows and its Newton prediction use it),
  and after it again (the update may have moved it; the safety supervision and the records read it),
  and the allocation's wrench is given the truth directly (``ControlCycle.known_mass_kg``: no low-pass).
  The estimator's pose is its own.
- ``pose``: the estimator's pose and velocity replaced by the plant's true ones after its update:
  what the rest of the cycle (the dampers, the wrench's damping term, the records, the runner's start
  pose) reads of the estimate. The estimator's filter state is left alone (its next update starts from
  its own state), so its mass estimate is the same estimator's as without the oracle.
- ``both``: the two together (the estimate is perfect; what is left is the controller's).
- ``none``: nothing is replaced (the baseline, run through the same code path).

A cycle whose truth is not this SYNC's (the runner's own truth callable returns None then) is left
alone and counted in :attr:`TruthOracle.missed`.
"""

from __future__ import annotations

import math
from typing import Any, Callable

#: The study's oracles, in the order of its tables.
ORACLES: tuple[str, ...] = ("none", "mass", "pose", "both")


class TruthOracle:
    """Tell the cycle the plant's truth (module docstring). ``kind``: one of :data:`ORACLES`;
    ``truth()``: the plant's truth at this cycle's SYNC, or None when it is not known."""

    def __init__(self, kind: str, truth: Callable[[], Any]) -> None:
        if kind not in ORACLES:
            raise ValueError(f"oracle {kind!r}: expected one of {', '.join(ORACLES)}")
        self.kind = kind
        self.mass = kind in ("mass", "both")
        self.pose = kind in ("pose", "both")
        self.truth = truth
        self.told = 0      # estimate stages the truth was given to
        self.missed = 0    # estimate stages without this SYNC's truth (left alone)
        self._tr: Any = None

    def before_estimate(self, cycle: Any) -> None:
        tr = self._tr = self.truth() if (self.mass or self.pose) else None
        if tr is None:
            if self.mass or self.pose:
                self.missed += 1
            return
        self.told += 1
        if self.mass:
            m = float(tr.mass_kg)
            if math.isfinite(m) and m > 0.0:
                cycle.known_mass_kg = m
                set_mass = getattr(cycle.estimator, "set_mass", None)
                if set_mass is not None:  # (the payload estimator; the pose estimator's mass is the model's)
                    set_mass(m)

    def after_estimate(self, cycle: Any) -> None:
        tr = self._tr
        if tr is None:
            return
        est = cycle.estimator
        if self.mass:
            set_mass = getattr(est, "set_mass", None)
            if set_mass is not None and cycle.known_mass_kg == cycle.known_mass_kg:
                set_mass(cycle.known_mass_kg)
        if self.pose:
            p = getattr(tr, "pose_m", tr)
            est.pose[0], est.pose[1], est.pose[2] = float(p[0]), float(p[1]), float(p[2])
            v = getattr(tr, "velocity_m_s", None)
            if v is not None:
                est.velocity[0], est.velocity[1], est.velocity[2] = float(v[0]), float(v[1]), float(v[2])
        self._tr = None

    def summary(self) -> dict[str, Any]:
        return {"oracle": self.kind, "told": self.told, "missed": self.missed}
