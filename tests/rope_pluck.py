"""The rope-mode tests' shared measurement: the dynamic plant plucked, and its load cells' spectral peaks.

``pluck`` runs the dynamic plant at a pose, every winch paying out 5 mm and back in 40 ms, and records
each tower's load cell at 1 kHz; ``held_still`` the platform made 10^6 kg heavy and carried by an equal
upward force (its static load unchanged, its motion nil: both rope ends fixed). ``spectrum`` (Hann
window, 8x zero padding) and ``interpolated`` (a parabola through the log-magnitudes of a bin and its
neighbours) read the peaks.
"""

from __future__ import annotations

import numpy as np

DT_S = 0.001
HEAVY_KG = 1e6


def pluck(robot, pose, seconds: float, held_still: bool = False) -> np.ndarray:
    """Each tower's tension (N), samples x cables, DT_S apart, from the pluck on."""
    from winch_emulator.dynamic_plant import DynamicPlant

    plant = DynamicPlant(robot)
    if held_still:
        plant.payload_kg = HEAVY_KG
        plant.external_force_N = np.array([0.0, 0.0, HEAVY_KG * plant.g])
    L = plant.rest_lengths(np.asarray(pose, dtype=float))
    plant.start(L)
    n = int(round(seconds / DT_S))
    rec = np.zeros((n, len(L)))
    try:
        for k in range(n):
            t = k * DT_S
            v = 0.1 if t < 0.02 else (-0.1 if t < 0.04 else 0.0)
            d = 0.1 * t if t < 0.02 else (0.1 * (0.04 - t) if t < 0.04 else 0.0)
            plant.step(L + d, np.full(len(L), v), DT_S)
            rec[k] = plant.tower_tensions()
    finally:
        plant.close()
    return rec


def spectrum(x: np.ndarray, dt: float = DT_S) -> tuple[np.ndarray, np.ndarray]:
    """(frequencies Hz, magnitudes) of x less its mean: Hann window, 8x zero padding."""
    x = x - x.mean()
    n = 8 * x.size
    return np.fft.rfftfreq(n, dt), np.abs(np.fft.rfft(x * np.hanning(x.size), n=n))


def interpolated(f: np.ndarray, p: np.ndarray, j: int) -> float:
    """Bin j's peak frequency, Hz, by a parabola through the log-magnitudes of j and its neighbours."""
    a, b, c = np.log(p[j - 1:j + 2])
    return float(f[j] + 0.5 * (a - c) / (a - 2 * b + c) * (f[1] - f[0]))
