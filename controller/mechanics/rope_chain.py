"""The ropes and the platform together: a lumped-mass chain per rope, linearised at rest, and its modes.

:mod:`controller.mechanics.rope_modes` gives each rope's own frequencies with both ends fixed; on the
robot the ropes hang from one platform and their modes couple with it and with each other (at the
thesis' start pose the load cells ring most at 1.12 Hz, then 1.26 and 1.18 Hz, where the ropes alone
would at 1.01-1.08 Hz and the platform on massless ropes at 0.81 Hz). This module is the coupled
linear model, issue 29's "reduced lumped-mass chain":

- each rope a chain of ``segments`` straight elastic segments (unstretched l = L / N, axial stiffness
  EA / l, tension T = EA (|d| - l) / l), its internal nodes carrying mu l (mu the mass per metre,
  ``w / g`` plus ``air_kg_m`` of displaced air, as the dynamic plant's MoorDyn lines), the tower's node
  fixed, the last node the platform's;
- the chain's static shape at the platform's pose (Newton on the last segment's force, marching from
  the platform to the tower in the rope's vertical plane: the dynamic plant's lumped statics,
  written apart from it);
- the stiffness of each segment about that shape, K_e = (EA / l) n n^T + (T / |d|) (I - n n^T) (its
  axial spring and the geometric stiffness of its tension turning with it), assembled over the nodes;
  the mass matrix diagonal (the platform: its mass plus half a segment of each rope);
- the modes: the generalised symmetric eigenproblem K phi = omega^2 M phi, M diagonal: the standard
  problem of M^-1/2 K M^-1/2 (NumPy's ``eigh``; phi = M^-1/2 psi is M-orthonormal, as SciPy's
  generalised ``eigh`` would give it), and
  for each mode the change of each tower's tension per unit of the mode (what a load cell sees of it:
  the axial stretch of the rope's first segment).

Drag, damping and the platform's own damping are not in it (they shift the frequencies by far less
than the 0.5 % the check holds them to). Built once per pose: a 4-rope, 20-segment chain has 231 degrees
of freedom, its eigenproblem a few milliseconds. Checked against the dynamic plant: tests/test_rope_chain.py.
Units SI, frame {A}.

Why NumPy's ``eigh`` and not SciPy's: the weighing rebuilds these modes on a helper thread beside the
control cycle (:mod:`controller.loop.rope_weighing`). NumPy's LAPACK calls release the GIL, SciPy's
f2py wrappers hold it for the whole ~10 ms decomposition: measured on the EPYC VM with a 231 x 231
pair, a Python thread beside it was blocked for 2.3 s of 3 s (SciPy's generalised ``eigh``) against
0.5 s (NumPy's on the scaled matrix).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.errors import InputError

from controller.mechanics.model import RobotModel


@dataclass
class ChainModes:
    """The coupled modes at one pose. ``frequencies_hz`` (ascending), ``shapes`` (dof x modes,
    mass-normalised: phi^T M phi = 1), ``tower_tension_N`` (cables x modes: each tower's tension change
    per unit modal coordinate, N), ``platform`` (3 x modes: the platform's motion, m per unit), the
    chains' static ``nodes_m`` (per rope, (N + 1) x 3 from the tower to the platform) and tensions of
    their segments ``segment_tension_N``; ``dof`` the number of degrees of freedom."""

    pose_m: np.ndarray
    frequencies_hz: np.ndarray
    shapes: np.ndarray
    tower_tension_N: np.ndarray
    platform: np.ndarray
    nodes_m: list
    segment_tension_N: list
    mass_matrix: np.ndarray
    dof: int
    cables: tuple[int, ...]
    first_node_dof: tuple[int, ...]

    def pluck_response(self, impulses_N_s) -> np.ndarray:
        """Each tower's tension amplitude (cables x modes, N) after an impulse of each rope's first
        segment: ``impulses_N_s`` (per cable of the robot, N s) of the pull it loses on its node 1 for a
        moment (a winch paying out and back in). Mode j's impulse response is
        q_j = (phi_j^T f) / omega_j sin(omega_j t); its tower tensions ``tower_tension_N[:, j] q_j``."""
        f = np.zeros(self.dof)
        for i, j0 in zip(self.cables, self.first_node_dof):
            nodes = self.nodes_m[i]
            d = nodes[1] - nodes[0]
            f[j0:j0 + 3] -= float(impulses_N_s[i]) * d / np.linalg.norm(d)
        q = (self.shapes.T @ f) / (2.0 * math.pi * np.maximum(self.frequencies_hz, 1e-12))
        return self.tower_tension_N * q[None, :]


def _chain_shape(anchor: np.ndarray, end: np.ndarray, L: float, N: int, w: float, EA: float,
                 S0: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (tower first, (N + 1) x 3) and segment tensions (N) of a lumped chain at rest from ``end``
    (the platform's node) to ``anchor``, by Newton on the last segment's force (S_h, S_z) in the vertical
    plane. Raises InputError when it does not close to 1e-9 m."""
    dxy = anchor[:2] - end[:2]
    s = float(np.hypot(*dxy))
    e_h = dxy / s if s > 0.0 else np.array([1.0, 0.0])
    h = float(anchor[2] - end[2])
    l = L / N

    def march(S):
        Sh, Sz = S
        x = z = 0.0
        T = np.zeros(N)
        pts = [(0.0, 0.0)]
        for k in range(N):          # segment k from the platform (k = 0) toward the tower
            t = math.hypot(Sh, Sz)
            T[N - 1 - k] = t
            stretch = l * (1.0 + t / EA)
            x += stretch * Sh / t
            z += stretch * Sz / t
            pts.append((x, z))
            Sz += w * l             # the next node's weight (MoorDyn's internal node: w l)
        return np.array([x - s, z - h]), pts, T

    S = np.array(S0, dtype=float)
    for _ in range(60):
        r, pts, T = march(S)
        if max(abs(r[0]), abs(r[1])) < 1e-9:
            break
        J = np.zeros((2, 2))
        for c in range(2):
            dS = np.zeros(2)
            dS[c] = 1e-6 * max(1.0, abs(S[c]))
            J[:, c] = (march(S + dS)[0] - r) / dS[c]
        step = np.linalg.solve(J, -r)
        S = S + step
    else:
        raise InputError(f"rope chain: its statics did not close (residual {max(abs(r[0]), abs(r[1])):.3g} m)")
    nodes = np.array([[end[0] + e_h[0] * x, end[1] + e_h[1] * x, end[2] + z] for x, z in pts])[::-1]
    return nodes, T


def chain_modes(model: RobotModel, pose, lengths_m, H_N, V_N, segments: int = 20,
                air_kg_m: float = 0.0, broken: int | None = None) -> ChainModes:
    """The coupled modes of ``model``'s ropes and platform at ``pose`` (m, {A}) with the unstretched
    ``lengths_m`` (m), the catenaries' platform-end forces ``H_N`` / ``V_N`` (N, the chains' Newton starts
    there), ``segments`` per rope, ``air_kg_m`` added to the rope's mass per metre (the plant's displaced
    air), ``broken`` (1-based) a cable left out."""
    if segments < 2:
        raise InputError(f"rope chain: {segments} segments per rope: at least 2")
    p = np.asarray(pose, dtype=float)
    n = model.n
    cables = [i for i in range(n) if broken is None or i != broken - 1]
    w, EA, g = float(model.w), float(model.EA), float(model.g)
    if not math.isfinite(EA):
        raise InputError("rope chain: an inextensible rope has no axial spring (EA = inf)")
    mu = w / g + float(air_kg_m)
    N = segments
    nint = N - 1
    dof = 3 * nint * len(cables) + 3
    K = np.zeros((dof, dof))
    m_diag = np.zeros(dof)
    ip = dof - 3                   # the platform's block
    m_diag[ip:] = model.mass
    nodes_m, T_m, first_axis = [None] * n, [None] * n, []   # (the broken cable's stay None)
    for c, i in enumerate(cables):
        a = np.asarray(model.anchors[i], dtype=float)
        nodes, T = _chain_shape(a, p, float(lengths_m[i]), N, w, EA, (float(H_N[i]), float(V_N[i])))
        nodes_m[i], T_m[i] = nodes, T
        l0 = float(lengths_m[i]) / N
        kax = EA / l0
        base = 3 * nint * c

        def idx(node: int) -> int | None:
            if node == 0:
                return None            # the tower: fixed
            if node == N:
                return ip
            return base + 3 * (node - 1)

        for k in range(N):             # segment k between node k (tower side) and k + 1
            d = nodes[k + 1] - nodes[k]
            ln = float(np.linalg.norm(d))
            e = d / ln
            Ke = kax * np.outer(e, e) + (T[k] / ln) * (np.eye(3) - np.outer(e, e))
            ja, jb = idx(k), idx(k + 1)
            for (r, sgn_r) in ((ja, 1.0), (jb, -1.0)):
                if r is None:
                    continue
                for (q, sgn_q) in ((ja, 1.0), (jb, -1.0)):
                    if q is None:
                        continue
                    K[r:r + 3, q:q + 3] += sgn_r * sgn_q * Ke
        for node in range(1, N):
            j = idx(node)
            m_diag[j:j + 3] = mu * l0
        m_diag[ip:] += 0.5 * mu * l0     # the platform carries half of each rope's last segment
        d0 = nodes[1] - nodes[0]
        first_axis.append((kax, d0 / np.linalg.norm(d0), idx(1)))
    M = np.diag(m_diag)
    s_inv = 1.0 / np.sqrt(m_diag)
    lam, psi = np.linalg.eigh(K * s_inv[:, None] * s_inv[None, :])
    phi = psi * s_inv[:, None]
    lam = np.clip(lam, 0.0, None)
    freqs = np.sqrt(lam) / (2.0 * math.pi)
    tt = np.zeros((n, dof))
    for c, i in enumerate(cables):
        kax, e, j = first_axis[c]
        tt[i] = kax * (e @ phi[j:j + 3, :])
    # (the broken cable's row stays 0: nothing on its load cell)
    return ChainModes(p, freqs, phi, tt, phi[ip:ip + 3, :], nodes_m, T_m, M, dof, tuple(cables),
                      tuple(first_axis[c][2] for c in range(len(cables))))
