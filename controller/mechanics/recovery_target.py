"""The recovery target after a cable break: the nearest pose the remaining cables can hold, above the pond.

Issue 25's recovery mode brings the platform, after a break, to rest at a pose of the remaining cables'
static workspace (:mod:`controller.mechanics.remaining`: tensions inside the band with its margin, no
cable in the pond) at least ``h_min_m`` above the pond surface z = 0. :func:`recovery_target` chooses that
pose: the one nearest (Euclidean distance, m, frame {A}) to where the platform is, or is estimated to be.

Where it comes from, and what of it is here. Boumann and Bruckmann (CableCon 2019, and Actuators 11(2):56,
2022) study emergency strategies for a cable robot that loses a cable: the platform, now under-constrained,
is guided into the workspace of the remaining cables by motions that minimise its energy or follow a
potential field toward that workspace, shown in simulation. This module implements only the *choice of
the target* of such a motion, and by a simpler rule than an energy criterion: the nearest holdable pose
with a height floor (near = the least distance to travel while the platform swings; the floor keeps it
out of the water). The motion to it (online, within the drives' speed and acceleration limits, from the
estimated state) is not here.

The search is bounded and deterministic, over lattices of candidate poses, each tested with
:meth:`~controller.mechanics.remaining.RemainingWorkspace.hold` (about a millisecond each):

1. the pose itself, raised to ``h_min_m`` if it is lower: if that is holdable, it is the target;
2. a coarse lattice (``step_m``) anchored at the pose, inside the ball of ``radius_m`` and between
   ``h_min_m`` and ``z_max_m``, candidates outside the remaining towers' hull dropped at once (a cheap
   geometric test), the rest tried in order of distance until the first holdable one;
3. a fine lattice (``fine_step_m``) around that one, tried in order of distance, only what is nearer;
4. bisection on the segment from the pose to the best so far, to ``tol_m``.

The result is the nearest holdable pose of the lattices to within the fine step (for a workspace that
is convex at that scale, which the remaining towers' triangle shrunk by the tension band is); the
number of holds evaluated is bounded by ``max_evaluations``. No holdable candidate within the search:
status ``none within the search``, with the pose's own hold result as the evidence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.mechanics.remaining import HoldResult, RemainingWorkspace

FOUND = "found"
NONE_FOUND = "none within the search"


@dataclass
class RecoveryTarget:
    """The result of :func:`recovery_target`.

    ``start_m`` the platform's pose the search started from, ``target_m`` the target (NaN when none), m,
    {A}; ``distance_m`` between them; ``hold`` the target's :class:`HoldResult` (its tensions and lengths;
    when none was found, the start's, saying why it is not holdable); ``evaluations`` holds evaluated;
    ``resolution_m`` how far from the nearest holdable pose the target may be (the fine lattice's
    half-diagonal, or ``tol_m`` along the final segment); ``h_min_m`` the height floor used.
    """

    status: str
    found: bool
    start_m: np.ndarray
    target_m: np.ndarray
    distance_m: float
    hold: HoldResult
    evaluations: int
    resolution_m: float
    h_min_m: float
    detail: str = ""


def _lattice(center, step: float, radius: float, z_lo: float, z_hi: float) -> list[tuple[float, float, float]]:
    """Points center + step (i, j, k) within ``radius`` of center with z in [z_lo, z_hi] (m), sorted by
    their distance to center (ties in lattice order: deterministic)."""
    cx, cy, cz = center
    n = int(math.floor(radius / step))
    ks = [k for k in range(-n, n + 1) if z_lo - 1e-12 <= cz + k * step <= z_hi + 1e-12]
    out = []
    for i in range(-n, n + 1):
        for j in range(-n, n + 1):
            for k in ks:
                d2 = (i * i + j * j + k * k) * step * step
                if d2 <= radius * radius:
                    out.append((d2, (cx + i * step, cy + j * step, cz + k * step)))
    out.sort(key=lambda t: t[0])
    return [q for _, q in out]


def recovery_target(ws: RemainingWorkspace, pose, h_min_m: float = 0.5, radius_m: float = 60.0,
                    step_m: float = 2.0, fine_step_m: float = 0.25, tol_m: float = 0.02,
                    z_max_m: float | None = None, max_evaluations: int = 20000) -> RecoveryTarget:
    """The nearest pose to ``pose`` (m, {A}) that ``ws``'s remaining cables can hold, at z >= ``h_min_m``.

    ``radius_m`` bounds the search around the pose; ``step_m`` / ``fine_step_m`` the lattices' spacing,
    ``tol_m`` the final bisection's; ``z_max_m`` the highest target (default: the top of the robot's
    workspace box, else 1 m below its lowest tower top). See the module docstring for the strategy.
    """
    p = np.array([float(v) for v in pose])
    model = ws.model
    if z_max_m is None:
        top = float(model.anchors[:, 2].min()) - 1.0
        z_max_m = min(top, model.workspace[2][1]) if model.workspace is not None else top
    z_hi = float(z_max_m)
    evals = 0
    dist = lambda q: math.dist(q, p)  # noqa: E731

    def holdable(q) -> HoldResult | None:
        nonlocal evals
        if q[2] < h_min_m - 1e-12 or q[2] > z_hi + 1e-12 or ws.sub.pose_problem(q) is not None:
            return None  # (no hold evaluated: outside the hull, below the floor or above the box)
        evals += 1
        r = ws.hold(q)
        return r if r.holdable else None

    start = (float(p[0]), float(p[1]), min(max(float(p[2]), h_min_m), z_hi))
    r = holdable(start)
    if r is not None:
        return RecoveryTarget(FOUND, True, p, np.array(start), dist(start), r, evals, 0.0, h_min_m,
                              "the pose itself" if start[2] == p[2] else "straight up to the height floor")
    def first_holdable(candidates):
        """The first candidate the remaining cables hold, in the order given, within the evaluation budget."""
        for q in candidates:
            if evals >= max_evaluations:
                return None
            r = holdable(q)
            if r is not None:
                return q, r
        return None

    # The coarse lattice is anchored at the raised start, so that "straight up" is one of its lines.
    found = first_holdable(_lattice(start, step_m, radius_m, h_min_m, z_hi))
    if found is None:
        why = ws.hold(p)
        return RecoveryTarget(NONE_FOUND, False, p, np.full(3, math.nan), math.inf, why, evals + 1, math.nan, h_min_m,
                              f"no holdable pose within {radius_m:g} m at z in [{h_min_m:g}, {z_hi:g}] m "
                              f"({evals} holds evaluated, lattice {step_m:g} m)")
    best, best_r = found
    best_d = dist(best)
    # The fine lattice around it: whatever is nearer to the pose than the coarse find, nearest first.
    cands = [q for q in _lattice(best, fine_step_m, step_m * math.sqrt(3.0), h_min_m, z_hi)
             if dist(q) < best_d]
    cands.sort(key=dist)
    found = first_holdable(cands)
    if found is not None:
        best, best_r = found
        best_d = dist(best)
    # Bisection on the segment from the (raised) start toward the best: the start is not holdable.
    a, b = np.array(start), np.array(best)
    while np.linalg.norm(b - a) > tol_m and evals < max_evaluations:
        m = 0.5 * (a + b)
        r = holdable(tuple(m))
        if r is not None and dist(m) < best_d:
            b, best_r, best_d = m, r, dist(m)
        else:
            a = m
    target = tuple(float(v) for v in b)
    resolution = max(0.5 * math.sqrt(3.0) * fine_step_m, tol_m)
    return RecoveryTarget(FOUND, True, p, np.array(target), dist(target), best_r, evals, resolution, h_min_m,
                          f"nearest holdable pose of the lattices ({step_m:g} m, {fine_step_m:g} m), refined on "
                          f"the segment from the pose")
