"""Straight-line (massless, inextensible cable) kinematics and statics.

Le_i = |P_i - p|; the wrench matrix A (3 x n) has columns (P_i - p)/Le_i, so that the cables'
forces on the end-effector are A T. Frame {A}, SI units.
"""

from __future__ import annotations


import numpy as np

from controller.mechanics.model import RobotModel


def straight_lengths(model: RobotModel, pose, out: np.ndarray | None = None) -> np.ndarray:
    """Chord lengths |P_i - p|, m."""
    d = model.anchors - np.asarray(pose, dtype=float)
    if out is None:
        out = np.empty(model.n)
    np.sqrt(np.einsum("ij,ij->i", d, d), out=out)
    return out


def wrench_matrix(model: RobotModel, pose, out: np.ndarray | None = None) -> np.ndarray:
    """The 3 x n straight-line wrench matrix: column i is the unit vector from p toward P_i."""
    d = model.anchors - np.asarray(pose, dtype=float)
    le = np.sqrt(np.einsum("ij,ij->i", d, d))
    if out is None:
        out = np.empty((3, model.n), order="F")
    out[:, :] = (d / le[:, None]).T
    return out


class StraightFPK:
    """Forward kinematics of the straight-line model: Gauss-Newton least squares on n lengths."""

    def __init__(self, model: RobotModel, tol: float = 1e-12, max_iter: int = 50):
        self.model = model
        self.tol = tol
        self.max_iter = max_iter

    def solve(self, lengths, warm=None):
        """Return (pose ndarray(3), iterations, residual norm m, converged)."""
        P = self.model.anchors
        L = np.asarray(lengths, dtype=float)
        if warm is not None:
            p = np.array(warm, dtype=float)
        else:
            p = P.mean(axis=0)
            p[2] = P[:, 2].min() - max(1.0, 0.1 * float(np.mean(L)))
        it = 0
        converged = False
        for it in range(1, self.max_iter + 1):
            d = p - P
            le = np.sqrt(np.einsum("ij,ij->i", d, d))
            r = le - L
            J = d / le[:, None]
            step, *_ = np.linalg.lstsq(J, -r, rcond=None)
            p = p + step
            if float(np.linalg.norm(step)) < self.tol * (1.0 + float(np.linalg.norm(p))):
                converged = True
                break
        d = p - P
        r = np.sqrt(np.einsum("ij,ij->i", d, d)) - L
        return p, it, float(np.linalg.norm(r)), converged
