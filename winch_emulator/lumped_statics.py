"""Static equilibrium of the dynamic plant's lumped-mass cables (MoorDyn's discretisation), exactly.

The dynamic plant must start at rest: its lines and its end-effector in the equilibrium of *its own*
model, the lumped-mass chain MoorDyn integrates, not of the continuous catenary (at 20 segments the two
differ by about 0.5 mm at the effector). MoorDyn's own initial-condition solver (a pseudo-time
relaxation) leaves forces of a few newtons unbalanced unless it is given seconds of CPU; this module
solves the chain's statics directly and the plant loads the result into MoorDyn as its state.

The chain (MoorDyn's line model at rest): N segments of unstretched length l = L / N, axial force
EA (|r_k+1 - r_k| - l) / l (none in compression), node weights w l (internal) and w l / 2 (ends),
w the rope's weight per metre (N/m, buoyancy in air already netted out). In the vertical plane of the
cable, march from the end-effector's node N to the tower's node 0: S_k, the force of segment k on
node k+1 (pointing toward the tower), grows by the node weight at each internal node,
S_k-1 = S_k + (0, w l), and r_k = r_k+1 + l (1 + |S_k| / EA) S_k / |S_k|. Newton on (S_h, S_z) of the
last segment makes node 0 land on the tower's drawing point; the Jacobian is analytic
(sum over segments of l [(1 + T/EA)/T (I - n n^T) + n n^T / EA]). The line's force on the effector is
S_N-1 plus the end node's weight, which is what MoorDyn returns for a coupled point.

The effector's pose is then found by Newton on the net force (lines + weight + external force), with
the quasi-static catenary stiffness as the Jacobian (it differs from the chain's by ~1/N^2, so the
iteration contracts by orders of magnitude per step). Units SI, frame {A}.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_CHAIN_TOL_M = 1e-10
_CHAIN_MAX_IT = 50
_POSE_TOL_N = 1e-4  # the chains close to 1e-10 m, i.e. ~3e-5 N of their axial stiffness
_POSE_MAX_IT = 30
_POSE_STEP_TOL_M = 1e-11


def chord_defect(H: float, V: float, L: float, N: int, w: float) -> float:
    """How much shorter (m) a lumped line of N straight segments must be than the continuous rope of
    unstretched length L to hang like it: the chords between points l = L/N apart along a curve of
    curvature kappa are shorter than the arc by kappa^2 l^3 / 24, so the chain of straight segments of
    length l is too long by (l^2 / 24) * integral kappa^2 ds. For a catenary kappa = w H / T^2, and

        integral kappa^2 ds = (w / H) [F(u1) - F(u0)],   F(u) = u / (2 (1 + u^2)) + atan(u) / 2,

    u = (V + w s) / H from the end-effector (s = 0, V its vertical force, positive up) to the tower
    (s = L). Measured on the thesis robot: the lumped lines' rest pose at the snapshot poses moves from
    0.75-1.74 mm off the continuous rope's to 0.02 mm (20 segments), i.e. the O(1/N^2) error is removed.
    """
    if not (H > 0.0 and L > 0.0 and N > 0):
        return 0.0
    l = L / N
    u0, u1 = V / H, (V + w * L) / H

    def F(u: float) -> float:
        return u / (2.0 * (1.0 + u * u)) + 0.5 * math.atan(u)

    return l * l / 24.0 * (w / H) * (F(u1) - F(u0))


@dataclass
class ChainState:
    """One line at rest: its internal nodes (N-1, 3; frame {A}), its force on the effector (3, N)
    including the end node's weight, and its tension at the tower end (N, segment 0)."""

    nodes_m: np.ndarray
    force_on_effector_N: np.ndarray
    tension_tower_N: float
    iterations: int


def solve_chain(anchor, end, L: float, N: int, w: float, EA: float, S_guess: tuple[float, float]) -> ChainState:
    """The lumped chain of N segments hanging from ``anchor`` (node 0) to ``end`` (node N), at rest.

    ``S_guess`` = (horizontal, vertical) force of the last segment on the end node, N (the continuous
    catenary's H and V + w l / 2 is a good start). Raises RuntimeError when Newton does not converge
    within its bounded budget (a slack or over-stretched cable far from the guess).
    """
    a = np.asarray(anchor, dtype=float)
    p = np.asarray(end, dtype=float)
    d = a - p
    s = math.hypot(d[0], d[1])
    h = float(d[2])
    u = (d[0] / s, d[1] / s) if s > 1e-12 else (1.0, 0.0)
    l = L / N
    wl = w * l
    Sh, Sz = float(S_guess[0]), float(S_guess[1])
    for it in range(1, _CHAIN_MAX_IT + 1):
        x = z = 0.0
        j00 = j01 = j11 = 0.0
        sz = Sz
        for _ in range(N):
            T = math.hypot(Sh, sz)
            nx, nz = Sh / T, sz / T
            stretch = 1.0 + T / EA
            x += l * stretch * nx
            z += l * stretch * nz
            a1 = l * stretch / T
            a2 = l / EA
            j00 += a1 * (1.0 - nx * nx) + a2 * nx * nx
            j01 += -a1 * nx * nz + a2 * nx * nz
            j11 += a1 * (1.0 - nz * nz) + a2 * nz * nz
            sz += wl
        rx, rz = x - s, z - h
        if abs(rx) + abs(rz) <= _CHAIN_TOL_M:
            break
        det = j00 * j11 - j01 * j01
        dSh = -(j11 * rx - j01 * rz) / det
        dSz = -(-j01 * rx + j00 * rz) / det
        while Sh + dSh <= 0.0:  # keep the chain pulling toward the tower
            dSh *= 0.5
        Sh += dSh
        Sz += dSz
    else:
        raise RuntimeError(f"lumped chain: no static solution from {a.tolist()} to {p.tolist()} with L = {L} m")
    # the nodes, from the end-effector to the tower (node N-1 .. 1), in {A}
    nodes = np.empty((N - 1, 3))
    x = z = 0.0
    sz = Sz
    T_tower = 0.0
    for k in range(N - 1, -1, -1):
        T = math.hypot(Sh, sz)
        stretch = 1.0 + T / EA
        x += l * stretch * Sh / T
        z += l * stretch * sz / T
        if k >= 1:
            nodes[k - 1] = (p[0] + u[0] * x, p[1] + u[1] * x, p[2] + z)
        else:
            T_tower = T
        sz += wl
    force = np.array([Sh * u[0], Sh * u[1], Sz - 0.5 * wl])
    return ChainState(nodes, force, T_tower, it)


@dataclass
class LumpedRest:
    """The lumped-mass robot at rest: the effector's pose ({A}, m), every line's chain, the net
    force left on the effector (N) and the Newton iterations on the pose."""

    pose_m: np.ndarray
    chains: list[ChainState]
    residual_N: float
    iterations: int


def solve_rest(anchors, lengths, N: int, w: float, EA: float, load_N, pose_guess, stiffness_N_m,
               forces_guess: list[tuple[float, float]]) -> LumpedRest:
    """The pose at which the lumped lines of ``lengths`` (m) hold the effector's ``load_N`` (3, N:
    weight and external force), by Newton from ``pose_guess`` with the Jacobian -``stiffness_N_m``.

    ``forces_guess``: per line (H, V) of the continuous catenary at the guess (starts each chain).
    Raises RuntimeError when the pose does not converge within the budget.
    """
    p = np.array(pose_guess, dtype=float)
    Kinv = np.linalg.inv(np.asarray(stiffness_N_m, dtype=float))
    guess = [(float(H), float(V) + 0.5 * w * float(L) / N) for (H, V), L in zip(forces_guess, lengths)]
    load = np.asarray(load_N, dtype=float)
    chains: list[ChainState] = []
    resid = math.inf
    for it in range(1, _POSE_MAX_IT + 1):
        chains = [solve_chain(a, p, float(L), N, w, EA, g) for a, L, g in zip(anchors, lengths, guess)]
        net = load + sum(c.force_on_effector_N for c in chains)
        resid = float(np.linalg.norm(net))
        if resid <= _POSE_TOL_N:
            return LumpedRest(p, chains, resid, it)
        # F(p + dp) ~ F(p) - K dp = 0
        dp = Kinv @ net
        if float(np.linalg.norm(dp)) < _POSE_STEP_TOL_M:  # converged to the rounding of ~1e4 N tensions
            return LumpedRest(p, chains, resid, it)
        p = p + dp
        guess = []
        for c, L in zip(chains, lengths):
            f = c.force_on_effector_N
            guess.append((math.hypot(f[0], f[1]), f[2] + 0.5 * w * float(L) / N))
    raise RuntimeError(f"lumped statics: the pose did not converge (net force {resid:.3g} N)")
