"""What the plant really does at one instant: the truth every test and record measures against.

Both plants (the static :class:`winch_emulator.plant.Plant` and the MoorDyn
:class:`winch_emulator.dynamic_plant.DynamicPlant`) return one from ``truth()``. Frame {A} (origin at
the centre of the pond surface, z up), SI units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PlantTruth:
    """The plant's state now.

    ``pose_m`` (3): the end-effector's position, m, frame {A}.
    ``velocity_m_s`` (3): its velocity, m/s, frame {A} (the static plant reports the finite difference
    of its last two settled poses over the period between them, 0 before the second).
    ``tensions_tower_N`` (n): each cable's tension at its tower's drawing point (what the load cell
    sees before its gain, offset and noise), N, in the robot's cable order; 0 for a broken or slack cable.
    ``mass_kg``: the mass hanging at the end-effector, kg (the effector's plus the payload).
    """

    pose_m: np.ndarray
    velocity_m_s: np.ndarray
    tensions_tower_N: np.ndarray
    mass_kg: float
