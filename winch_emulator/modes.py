"""Small-motion dynamics of the end-effector: stiffness, natural frequencies and mode shapes.

At a pose p (m, frame {A}) the cables are given the unstretched lengths at which the plant rests there
(:meth:`winch_emulator.plant.Plant.rest_lengths`, which agrees with the controller's consistent IPK to
1e-8 m; winch_emulator must not import controller). Holding those lengths fixed, the cables are
quasi-static elastic catenaries (Irvine), and the stiffness of their force on the end-effector is

    K = -dF/dp = sum_i  G_i^T C_i^-1 G_i + (H_i / s_i) P_i          (3 x 3, N/m, symmetric)

where C_i is cable i's flexibility matrix d(s, h)/d(H, V) at the solution, G_i maps a motion of the
end-effector to the change of the cable's span (s_i, h_i) (ds = -u_i . dp_xy, dh = -dp_z), and
P_i = I_xy - u_i u_i^T the horizontal projector normal to the cable's vertical plane (the horizontal
tension H_i turns with the cable: a geometric stiffness H_i / s_i). Gravity and a constant external
force add nothing to K. The natural frequencies are those of the effector's mass m on K:
omega^2 = eig(K / m); the ropes' own inertia is neglected here (the dynamic plant has it: with the
thesis' ropes, 2.5 kg/m, it lowers the vertical frequency: docs/figures.md, the plant).

Independent of the static plant's solver on purpose (its own catenary Newton): the test compares
both with mechanics.md's figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.robot import RobotDescription

# Irvine's span and flexibility of one cable: the static plant's own (one implementation in the emulator)
from .plant import _span


@dataclass
class Modes:
    """Small-motion dynamics at one pose. Units: m, N/m, Hz, kg; frame {A}.

    ``stiffness_N_m`` (3 x 3) = -dF/dp of the cables' force on the end-effector at fixed unstretched
    lengths ``lengths_m``; ``frequencies_hz`` ascending; ``mode_shapes`` (3 x 3) row k is the unit
    vector of mode k (sign: largest component positive); ``mass_kg`` the mass used; ``H_N``/``V_N``
    each cable's horizontal tension and vertical force on the end-effector at the pose.
    """

    pose_m: np.ndarray
    lengths_m: np.ndarray
    stiffness_N_m: np.ndarray
    frequencies_hz: np.ndarray
    mode_shapes: np.ndarray
    mass_kg: float
    H_N: np.ndarray
    V_N: np.ndarray


def cable_forces(s: float, h: float, L: float, w: float, c: float, H0: float, V0: float,
                 tol_m: float = 1e-11, max_iter: int = 60) -> tuple[float, float, np.ndarray]:
    """(H, V) of a cable of length L spanning (s, h), by Newton from (H0, V0) close to the solution.

    Returns H, V and the cable's stiffness d(H, V)/d(s, h) = C^-1 (2 x 2). Raises RuntimeError when
    the Newton iteration does not converge within ``max_iter`` (bounded: this runs offline only).
    """
    H, V = float(H0), float(V0)
    resid = math.inf
    for _ in range(max_iter):
        ss, hh, fhh, fhv, fvv, _, _ = _span(H, V, L, w, c)
        rs, rh = ss - s, hh - h
        resid = abs(rs) + abs(rh)
        if resid <= tol_m:
            break
        det = fhh * fvv - fhv * fhv
        dH = -(fvv * rs - fhv * rh) / det
        dV = -(-fhv * rs + fhh * rh) / det
        while H + dH <= 0.0:  # stay in the catenary's domain H > 0
            dH *= 0.5
        H += dH
        V += dV
        # For very light cables (H/w large) the span formula's rounding exceeds tol_m: stop when the
        # Newton step is at rounding level instead.
        if abs(dH) <= 1e-13 * H and abs(dV) <= 1e-13 * (H + abs(V)):
            break
    else:
        if not resid <= 1e-7:
            raise RuntimeError(f"cable_forces: no convergence at span ({s}, {h}) m, L = {L} m")
    _, _, fhh, fhv, fvv, _, _ = _span(H, V, L, w, c)
    det = fhh * fvv - fhv * fhv
    return H, V, np.array([[fvv, -fhv], [-fhv, fhh]]) / det


def stiffness(robot: RobotDescription, pose, lengths, H0, V0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """K = -dF/dp (3 x 3, N/m) of the cables at ``pose`` with unstretched ``lengths`` held fixed.

    ``H0``/``V0`` start each cable's Newton (the rest solution's forces). Returns (K, net cable force
    on the end-effector F (3, N), H (n), V (n)).
    """
    p = np.asarray(pose, dtype=float)
    w = robot.cable_weight
    ea = robot.axial_stiffness
    c = 0.0 if math.isinf(ea) else 1.0 / ea
    K = np.zeros((3, 3))
    F = np.zeros(3)
    n = robot.n_cables
    Hs, Vs = np.zeros(n), np.zeros(n)
    for i, a in enumerate(np.asarray(robot.anchors, dtype=float)):
        d = a - p
        s = math.hypot(d[0], d[1])
        h = d[2]
        u = np.array([d[0] / s, d[1] / s])
        H, V, kc = cable_forces(s, h, float(lengths[i]), w, c, H0[i], V0[i])
        Hs[i], Vs[i] = H, V
        F += (H * u[0], H * u[1], V)
        # span change per effector motion: ds = -u . dp_xy, dh = -dp_z
        G = np.zeros((2, 3))
        G[0, :2] = -u
        G[1, 2] = -1.0
        # force change dF = [u dH + H du ; dV]; du = -(P dp_xy)/s; d(H, V) = kc G dp
        B = np.zeros((3, 2))
        B[:2, 0] = u
        B[2, 1] = 1.0
        P = np.zeros((3, 3))
        P[:2, :2] = np.eye(2) - np.outer(u, u)
        dF = B @ kc @ G - (H / s) * P
        K -= dF
    return 0.5 * (K + K.T), F, Hs, Vs


def modes(robot: RobotDescription, pose, mass_kg: float | None = None, plant=None) -> Modes:
    """The end-effector's small-motion dynamics at ``pose`` (m, frame {A}).

    The lengths are the plant's rest lengths at the pose (``plant``: a
    :class:`winch_emulator.plant.Plant` of the same robot, built here if not given); ``mass_kg``
    defaults to the robot's effector mass.
    """
    from .plant import Plant

    p = np.asarray(pose, dtype=float).reshape(3)
    plant = Plant(robot) if plant is None else plant
    rest = plant.rest_solution(p)
    K, _, H, V = stiffness(robot, p, rest.lengths_m, rest.H_N, rest.V_N)
    m = robot.mass if mass_kg is None else float(mass_kg)
    lam, vec = np.linalg.eigh(K / m)
    order = np.argsort(lam)
    lam, vec = lam[order], vec[:, order]
    shapes = vec.T.copy()
    for k in range(3):
        j = int(np.argmax(np.abs(shapes[k])))
        if shapes[k, j] < 0:
            shapes[k] = -shapes[k]
    freqs = np.sqrt(np.maximum(lam, 0.0)) / (2.0 * math.pi)
    return Modes(p, np.asarray(rest.lengths_m, dtype=float), K, freqs, shapes, m, H, V)
