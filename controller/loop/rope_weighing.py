"""The payload weighed in the loop from the load cells, with the ropes' ringing in a filter of its own.

``--weighing rope-modes`` (issue 29): the wrench's mass comes from here instead of the payload
estimator's. Every cycle, from the paid-out lengths and the load cells:

1. the static equilibrium for the lengths with the platform at the model's mass (the consistent FPK
   from the lengths alone, its own warm track, started from last cycle's solution extrapolated at
   constant rate): the towers' static tensions T_s (N) and the static pose p_s (m {A}); every
   ``dm_every`` cycles the same at the model's mass + ``dm_probe_kg``, whose difference is each
   tower's dT/dm at these lengths (N/kg);
2. p_s's acceleration, the least-squares quadratic through its last five values (a causal
   Savitzky-Golay second derivative: the same coefficients as the centred one, two cycles later);
3. one step of :class:`controller.loop.tension_modes.TensionModeFilter` with z = T_measured - T_s and
   the acceleration as its known input: the ringing goes into the modes' states, what the static
   equilibrium at the model's mass gets wrong into each load cell's slow bias;
4. the mass: the model's plus the biases' least-squares share along dT/dm
   (:func:`controller.loop.tension_modes.mass_from_biases`), bounded as the payload estimator's is.

A payload put on or taken off is a step of many newtons along dT/dm that the biases' random walk is
slow to follow (+50 kg on the pond's centre lane: within 2 kg 2.55 s after it is aboard without the
release, 1.21 s with it; tests/test_rope_weighing.py): when the innovation's share along dT/dm keeps its sign through
``release_window_s`` with a mean above ``release_kg``, or when the payload estimator's own gate releases
(:meth:`release`), the biases' covariance is raised along dT/dm (:meth:`TensionModeFilter.release_bias`).

The chain's modes (:mod:`controller.mechanics.rope_chain`) are rebuilt when p_s has moved
``rebuild_m`` from where they were built. A rebuild (an IPK, the chain's eigenproblem, the filter's
matrices: 60-90 ms on the development VM) runs on a helper thread and is applied on the cycle
(:meth:`TensionModeFilter.apply_modes`, the state projected onto the new modes). In lockstep
(``wait`` True) it is applied exactly ``due_cycles`` after it was asked for, the cycle waiting for it
there if need be, so that a lockstep run is reproducible; paced, at the first cycle it is ready.
While the helper holds the GIL the cycle's thread can wait for it: the interpreter's switch interval
is lowered to 0.5 ms while a weigher lives (Python's default, 5 ms, is half a 100 Hz period).

Measured in the loop along the whole sweep and with its gusts and payload: docs/rope-modes.md
("Weighing in the loop"). Units SI.
"""

from __future__ import annotations

import math
import sys
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.loop.tension_modes import (TensionModeFilter, TensionModeParams, mass_from_biases,
                                          static_tensions_into)
from controller.mechanics.model import RobotModel

#: The causal second derivative of the last five samples (oldest first), times 1/dt^2: the
#: least-squares quadratic's (Savitzky-Golay, window 5, order 2 or 3).
_D2 = np.array([2.0, -1.0, -2.0, -1.0, 2.0]) / 7.0

#: The fewest innovations the release's window holds, whatever the rate (WeighingParams.release_window_s).
RELEASE_MIN_SAMPLES = 10

#: The interpreter's switch interval while a weigher's helper thread lives, s (module docstring).
SWITCH_INTERVAL_S = 0.0005


@dataclass
class WeighingParams:
    """``modes``: the most modes carried; ``segments`` per rope in the chain; ``modal_force`` and
    ``bias_rate``: the filter's noise (TensionModeParams; measured on the recorded sweep: 0.02 and
    2 N/s^0.5 weigh best, 5: 1.90 kg rms, 1: 1.33 against 0.6); ``rebuild_m``: how far the static pose
    moves before the modes are rebuilt (m); ``due_cycles``: when a rebuild is applied after it was
    asked for (cycles); ``dm_every``: cycles between two dT/dm (one more FPK); ``dm_probe_kg``: its
    mass step (kg); ``fpk_max_iter``: the static FPK's cap per cycle; ``release_window_s``,
    ``release_kg``, ``release_hold_s``: the release. When the innovation's share along dT/dm has kept
    its sign through the window and its mean there is more than ``release_kg``, the platform has changed
    (a payload put on or taken off, which the biases' random walk is slow to follow):
    the biases' covariance is raised along dT/dm by twice that mean, and no other release follows for
    ``release_hold_s``. (The ropes' ringing the modes do not carry changes sign within the window: at
    a start from rest at the pond's west end it swings by +-20 kg at 2-5 Hz.)"""

    modes: int = 40
    segments: int = 20
    modal_force: float = 0.02
    bias_rate: float = 2.0
    rebuild_m: float = 0.5
    due_cycles: int = 20
    dm_every: int = 10
    dm_probe_kg: float = 10.0
    fpk_max_iter: int = 8
    release_window_s: float = 0.5
    release_kg: float = 5.0
    release_hold_s: float = 0.5


class _ModeBuilder:
    """The helper thread that builds the chain's modes at a pose and prepares them for the filter."""

    def __init__(self, model: RobotModel, segments: int, filt: TensionModeFilter) -> None:
        from controller.mechanics.ipk import ConsistentIPK

        self._model = model
        self._segments = int(segments)
        self._filt = filt
        self._ipk = ConsistentIPK(model, "exact")
        self.pose = np.zeros(3)          # the pose asked for (written before each request)
        self.result: Any = None
        self.error: str = ""
        self._go = threading.Event()
        self.done = threading.Event()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="cablebot-rope-modes", daemon=True)
        self._thread.start()

    def build(self, pose: np.ndarray) -> Any:
        """The prepared modes at ``pose`` (m {A}), on the caller's thread (construction)."""
        from controller.mechanics.rope_chain import chain_modes

        r = self._ipk.solve(pose)
        if not r.converged:
            raise ValueError(f"rope modes: the IPK at {tuple(float(v) for v in pose)} did not converge ({r.status})")
        return self._filt.prepare_modes(chain_modes(self._model, pose, r.lengths_m, r.H_N, r.V_N, self._segments))

    def request(self, pose: np.ndarray) -> None:
        self.pose[:] = pose
        self.done.clear()
        self._go.set()

    def _run(self) -> None:
        while True:
            self._go.wait()
            self._go.clear()
            if self._stop:
                return
            try:
                self.result, self.error = self.build(self.pose), ""
            except Exception as exc:  # noqa: BLE001 - reported to the cycle, which keeps the old modes
                self.result, self.error = None, f"{type(exc).__name__}: {exc}"
            self.done.set()

    def close(self) -> None:
        self._stop = True
        self._go.set()
        self._thread.join(timeout=5.0)


class RopeModeWeighing:
    """The mass weighed from the load cells' biases with the ropes' modes as states (module docstring).

    ``model`` the robot, ``dt`` the cycle (s), ``pose0`` where the modes are first built (m {A}),
    ``mass_bounds_kg`` (min, max) of the result, ``wait`` the lockstep rule for rebuilds. After each
    :meth:`step`: ``mass_kg`` (NaN until the first weighing), ``static_pose_m``, ``static_tension_N``,
    the filter's ``bias_N`` and ``innovation_N`` (through :attr:`filter`), and the counters
    ``fpk_failures``, ``rebuilds``, ``rebuild_failures``, ``rebuild_waits`` (lockstep cycles that
    waited for the helper)."""

    def __init__(self, model: RobotModel, dt: float, pose0: Any, mass_bounds_kg: tuple[float, float],
                 params: WeighingParams | None = None, wait: bool = True) -> None:
        from controller.mechanics.fpk import ConsistentFPK

        self.p = p = params or WeighingParams()
        self.model = model
        self.n = n = model.n
        self.dt = float(dt)
        self.wait = bool(wait)
        self.mass_min_kg, self.mass_max_kg = (float(v) for v in mass_bounds_kg)
        self.fpk = ConsistentFPK(model)
        self._track = self.fpk.new_track()
        self._track_dm = self.fpk.new_track()
        # The warm starts' predictors: the main track's state a cycle ago (a constant-rate extrapolation
        # makes its one warm step land: 1 Gauss-Newton step and ~14 us a cycle instead of 3 and ~50 along
        # the sweep's lanes), and the dT/dm track's offset from the main one at its last solve.
        self._z_prev = np.zeros_like(self._track.z)
        self._z_prev_ok = False
        self._dm_offset = np.zeros_like(self._track.z)
        self._dm_offset_ok = False
        self.filter = TensionModeFilter(n, p.modes, self.dt, TensionModeParams(modal_force=p.modal_force,
                                                                               bias_rate=p.bias_rate))
        self._builder = _ModeBuilder(model, p.segments, self.filter)
        self.filter.apply_modes(self._builder.build(np.asarray(pose0, dtype=float)))
        self._old_switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._old_switch, SWITCH_INTERVAL_S))
        self.mass_kg = math.nan
        self.static_pose_m = np.full(3, np.nan)
        self.static_tension_N = np.full(n, np.nan)
        self._T1 = np.zeros(n)
        self._dTdm = np.full(n, np.nan)
        self._dTdm_ok = False                  # _dTdm holds a finite, nonzero direction
        self._resid = np.zeros(n)
        self._acc = np.zeros(3)
        self._ring = np.full((5, 3), np.nan)   # the static pose's last five values, oldest first by _k
        self._k = 0                            # cycles stepped
        self._due = -1                         # the cycle a requested rebuild is applied at (-1: none asked)
        self.fpk_failures = 0
        self.rebuilds = 0
        self.rebuild_failures = 0
        self.rebuild_waits = 0
        self.last_rebuild_error = ""
        self.releases = 0
        self.innovation_kg = math.nan          # this cycle's innovation along dT/dm, kg
        # (at least RELEASE_MIN_SAMPLES: a sign kept through 2 samples says nothing; at a 4 Hz rate the
        # 0.5 s window released 71 times in 38 cycles)
        self._e_ring = np.zeros(max(RELEASE_MIN_SAMPLES, int(round(p.release_window_s / self.dt))))
        self._e_sum = 0.0                      # the window's sum, and its values > 0 and < 0
        self._e_pos = 0
        self._e_neg = 0
        self._hold_cycles = max(self._e_ring.shape[0], int(round(p.release_hold_s / self.dt)))
        self._e_count = 0                      # fresh values in the window since the last release
        self._hold_left = 0
        Fe = model.external_force
        self._Fe = (float(Fe[0]), float(Fe[1]), float(Fe[2]))

    def _static(self, lengths: np.ndarray, mass_kg: float, tr: Any, out: np.ndarray) -> bool:
        """The towers' tensions (N, into ``out``) of the static equilibrium for ``lengths`` at ``mass_kg``."""
        m = self.model
        try:
            return static_tensions_into(self.fpk, lengths, mass_kg, m.g, m.w, tr, self.p.fpk_max_iter, out, self._Fe)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            tr.valid = False
            return False

    def _rebuild(self) -> None:
        """Apply a finished rebuild (lockstep: at its due cycle, waiting for it), or ask for one."""
        b = self._builder
        if self._due >= 0:
            if self.wait:
                if self._k < self._due:
                    return
                if not b.done.is_set():
                    self.rebuild_waits += 1
                    b.done.wait(timeout=30.0)
            if not b.done.is_set():
                return
            self._due = -1
            if b.result is None:
                self.rebuild_failures += 1
                self.last_rebuild_error = b.error or "the helper did not answer"
                return
            self.filter.apply_modes(b.result)
            b.result = None
            self.rebuilds += 1
            return
        ps = self.static_pose_m
        pm = self.filter.pose_m
        if math.hypot(ps[0] - pm[0], ps[1] - pm[1], ps[2] - pm[2]) > self.p.rebuild_m:
            b.request(ps)
            self._due = self._k + self.p.due_cycles

    def release(self, sigma_kg: float) -> None:
        """The platform has changed (told from outside: the payload estimator's gate released): the
        biases' covariance raised along dT/dm by ``sigma_kg`` (kg), and the window started again."""
        if self._dTdm_ok:
            self._let_go(sigma_kg)

    def _release(self) -> None:
        """The innovation's share along dT/dm (kg) into the window; a release when it kept its sign
        there and its mean is past ``release_kg`` (WeighingParams)."""
        e = mass_from_biases(self.filter.innovation_N, self._dTdm, 0.0)
        if not math.isfinite(e):
            return
        self.innovation_kg = e
        ring = self._e_ring
        W = ring.shape[0]
        h = self._e_count % W
        if self._e_count >= W:                 # the value leaving the window
            old = ring[h]
            self._e_sum -= old
            self._e_pos -= old > 0.0
            self._e_neg -= old < 0.0
        ring[h] = e
        self._e_sum += e
        self._e_pos += e > 0.0
        self._e_neg += e < 0.0
        self._e_count += 1
        if self._hold_left > 0:
            self._hold_left -= 1
            return
        if self._e_count < W:
            return
        mean = self._e_sum / W
        if (self._e_pos == W or self._e_neg == W) and abs(mean) > self.p.release_kg:
            self._let_go(2.0 * abs(mean))

    def _let_go(self, sigma_kg: float) -> None:
        """The biases' covariance raised along dT/dm by ``sigma_kg``; the window emptied, the hold begun."""
        self.filter.release_bias(self._dTdm, sigma_kg)
        self.releases += 1
        self._e_count = 0
        self._e_sum = 0.0
        self._e_pos = self._e_neg = 0
        self._hold_left = self._hold_cycles

    def step(self, lengths: np.ndarray, tensions: np.ndarray, fresh: bool = True) -> float:
        """One cycle with the paid-out ``lengths`` (m) and the towers' load cells ``tensions`` (N; a
        cycle whose TPDOs did not all arrive, ``fresh`` False, predicts only). Returns ``mass_kg``."""
        k = self._k
        self._k = k + 1
        tr, zp = self._track, self._z_prev
        z = tr.z
        had = tr.valid                         # z holds last cycle's solution
        if had and self._z_prev_ok:
            for j in range(z.shape[0]):
                v = z[j]
                z[j] = 2.0 * v - zp[j]         # zp: the cycle's before
                zp[j] = v
        else:
            zp[:] = z
        ok = self._static(lengths, self.model.mass, tr, self.static_tension_N)
        self._z_prev_ok = ok and tr.valid and had
        ring = self._ring
        row = ring[k % 5]
        if not ok:
            self.fpk_failures += 1
            row[:] = np.nan
            return self.mass_kg
        p = self._track.pose_m
        self.static_pose_m[0], self.static_pose_m[1], self.static_pose_m[2] = p[0], p[1], p[2]
        row[0], row[1], row[2] = p[0], p[1], p[2]
        if k % self.p.dm_every == 0 or not self._dTdm_ok:
            td, off = self._track_dm, self._dm_offset
            if td.valid and self._dm_offset_ok:
                td.z[:] = tr.z
                td.z += off
            if self._static(lengths, self.model.mass + self.p.dm_probe_kg, td, self._T1):
                d = self._dTdm
                for i in range(self.n):
                    d[i] = (self._T1[i] - self.static_tension_N[i]) / self.p.dm_probe_kg
                ss = float(d @ d)
                self._dTdm_ok = ss > 0.0 and math.isfinite(ss)
                np.subtract(td.z, tr.z, out=off)
                self._dm_offset_ok = True
            else:
                self._dm_offset_ok = False
        self._rebuild()
        acc = None
        if k >= 4:
            a = self._acc
            s = 1.0 / (self.dt * self.dt)
            for j in range(3):
                v = 0.0
                for h in range(5):
                    v += _D2[h] * ring[(k - 4 + h) % 5, j]   # oldest first
                a[j] = v * s
            if math.isfinite(a[0] + a[1] + a[2]):
                acc = a
        z = self._resid
        for i in range(self.n):
            z[i] = tensions[i] - self.static_tension_N[i] if fresh else math.nan
        self.filter.step(z, acc)
        if self._dTdm_ok:
            if fresh:
                self._release()
            m = mass_from_biases(self.filter.bias_N, self._dTdm, self.model.mass)
            if math.isfinite(m):
                self.mass_kg = min(max(m, self.mass_min_kg), self.mass_max_kg)
        return self.mass_kg

    def close(self) -> None:
        """Stop the helper thread; the interpreter's switch interval back to what it was."""
        self._builder.close()
        sys.setswitchinterval(self._old_switch)
