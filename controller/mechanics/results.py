"""Results of the inverse and forward kinematics: values with their status, iterations and residuals."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class IPKResult:
    """Inverse kinematics at one pose (frame {A}, SI units), per cable in the thesis' order.

    lengths_m: commanded unstretched cable lengths (for ``straight``: the chords).
    straight_lengths_m: chords |P_i - p|.
    tensions_N: for ``consistent`` the largest tension along each cable; for ``thesis`` and
      ``straight`` the allocated magnitude.
    tensions_effector_N / tensions_tower_N: tension at each end of the cable.
    H_N, V_N: horizontal tension and vertical force at the end-effector end (positive = up).
    iterations: per cable, of the length solve. equilibrium_residual_N: |net force on the
    end-effector| implied by the result (large for the thesis method, which ignores equilibrium).
    allocation: the tension allocation's Solution (of the last outer iteration).
    """

    pose_m: np.ndarray
    lengths_m: np.ndarray
    straight_lengths_m: np.ndarray
    tensions_N: np.ndarray
    tensions_effector_N: np.ndarray
    tensions_tower_N: np.ndarray
    H_N: np.ndarray
    V_N: np.ndarray
    iterations: np.ndarray
    equilibrium_residual_N: float
    status: str
    converged: bool
    allocation: Any = None
    method: str = ""
    outer_iterations: int = 0
    span_residual_m: float = 0.0
    extra: dict = field(default_factory=dict)


@dataclass
class FPKResult:
    """Forward kinematics: the pose (m, {A}) and the cables' end forces that explain the lengths.

    residual: 2-norm of the solved equations' residual (spans in m and forces in N are combined
    after scaling; see the solver). iterations: Newton/Gauss-Newton iterations.
    """

    pose_m: np.ndarray
    H_N: np.ndarray
    V_N: np.ndarray
    iterations: int
    residual: float
    status: str
    converged: bool
    method: str = ""
    lengths_m: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
