"""Online identification of the ropes' compliance (1/EA) and weight per metre from lengths and tensions.

Why: the controller's IPK computes unstretched lengths with the model's EA and w. A rope softer than
the model (EA 20 % low) stretches T L (1/EA_true - 1/EA_model) more (tens of mm over the thesis'
56 m at 10 kN) and the platform hangs low by that; the FPK with the same wrong EA is biased the same
way, so the pose estimate cannot see it. A heavier rope (w 10 % high) sags differently, and the
payload estimate takes part of its extra weight as payload, which does not put the lengths right.
What can see both: each cycle the controller measures 4 unstretched lengths (encoders) and 4 tower
tensions (load cells) for 3 coordinates and one mass; a wrong EA or w makes the 8 readings
inconsistent with any one pose and mass, in a pattern that changes along a path.

Parameters (frame-free scales of the model's values):

    c     = inv_EA_est / inv_EA_model   (compliance scale; ``ea_scale`` = 1/c is what is recorded)
    omega = w_est / w_model             (``rope_weight_scale``)

Measurement model, per cycle k (quasi-static catenaries; mechanics.md, "Consistent catenary model"),
after eliminating each cable's (H_i, V_i) through its two span equations at the pose p and the
length L_i:

    tension rows (4):      e_T,i = (T_tower,i(p, L_i; theta) - T_meas,i) / sigma_T
    equilibrium rows (3):  e_F   = (sum_i f_i(p, L_i; theta) + F - m (g e_z + a)) / sigma_F

with L_i = L0_i(theta) + (counts_i - counts0_i) mpc: the encoder reference itself depends on theta
(at rest at the start pose p0 each rope carries the tower tension T0_i it was referenced with, and
the length that makes a rope of parameters theta reach its tower with T0_i is L0_i(theta): a
quadratic fit of that per-cable solve, made once when the motion starts). a is the planned
acceleration, F the known external force, m the mass. p (3) and m (1) are this cycle's nuisance
unknowns: the 7 rows are projected on the orthogonal complement of their 4 columns (Schur
complement, as in bundle adjustment), which leaves 3 rows per cycle that no pose and no mass can
explain: a payload or an acceleration error does not move theta. Linearised at this cycle's theta_k,
each cycle gives a pseudo-measurement of theta,

    Bp_k theta = Bp_k theta_k - rp_k       (Bp = P B, rp = P r, P the projector, B = de/dtheta),

accumulated by exponentially weighted least squares (information form, time constant ``window_s``)
with a weak prior at the model's values (``prior_sigma``):

    Lambda = lambda Lambda + Bp'Bp + (1 - lambda) Lambda_0,   g = lambda g + Bp'(Bp theta_k - rp_k) + (1 - lambda) Lambda_0 theta_0

and the target theta* = Lambda^-1 g. The applied theta (what the IPK, the FPKs and the encoder
reference use) follows the target at most ``rate_per_s`` per second, within the bounds
[``ea_scale_min``, ``ea_scale_max``] and [``weight_scale_min``, ``weight_scale_max``], each only while its
target's standard deviation (from Lambda^-1) is below ``apply_sigma_ea`` / ``apply_sigma_weight``. The target is kept apart
from the applied value so that the rate limit does not bias the least squares.

The pretension calibration (``cablebot run --rope-calibration on``; cycle.py runs it, ``pretension_N``
over ``pretension_s``): before the path, at rest at the start pose, the allocation's reference tension
is +-pretension_N (cables 1 and 3 up, 2 and 4 down: at a fixed pose the 4 tensions have one free
combination, the internal force, and with the towers above the platform it alternates), raised and
lowered with raised cosines between two rests. The first rest has the load cells' gate on (a bad
cell shows there, a wrong rope does not: the reference was taken there); from then on the payload
estimator holds the mass and does not gate the cells (the disagreement is the signal), and this
identification collects every cycle's rows, never forgotten and linearised at the model's rope, into
Lam_cal, applying nothing. At one pose the internal force shows the ropes' tension-to-length ratio,
stretch and sag together, i.e. one combination of (c, omega): measured v = (0.22, 0.976) with the
mismatch below, (0.185, 0.983) without, passing within 0.02 of the truth; along the other direction
its estimate was 30 of its standard deviations off (c 3.9, omega 0.48 for the plant's 1.25, 1.10), so
only the best-determined combination is kept (Lam_cal's larger eigenvalue). On the path the weight
comes from the path's rows as without the calibration, and the compliance is the conditional on the
weight that is applied (c = (h0 - l01 omega) / l00 of the path's and the calibration's information),
within ``ea_deadband`` of 1 held at 1, at most ``ea_rate_per_s``.

With the end-effector's mass known during the calibration (``calibration_mass_kg``; by default the
description's: the platform empty at start-up) the weight no longer needs the path. The calibration's
rows are then projected off the pose alone (``reduced_rows``' nn = 3, 4 rows per cycle, the mass the
known one): at rest the vertical balance shows the ropes' weight (0.1 of omega is the weight of 28 kg
there) and the pretension their compliance, so both scales are determined at rest. They are
accumulated (never forgotten) with the rows linearised at the applied scales, applied during the
calibration as each target's standard deviation falls below its ``apply_sigma_*``, and fixed for the
run when it ends (the path's rows are not used then). While the scales move the platform stays at
rest: the estimator's held mass is set every cycle to what the readings at rest weigh with the
applied rope, the mass weighed before plus ``weighed_shift`` (the change of the ropes' vertical pulls
at the tower tensions measured there, a quadratic model per cable as the reference's), which is the
known mass once the rope is right. A payload on the platform at start-up would then be taken for rope
weight: set ``calibration_mass_kg`` to the real mass, or 0 (not known: the behaviour above).

Guards: a cycle is used only while moving, with a converged FPK on the load cells, when the
estimator's load-cell consistency gate passes (a bad load cell: ``load_cells_consistent`` False or
latched out) and its reduced innovation (chi-square, 3 dof in units of the sigmas) is below
``gate``. On a rejected load cell the identification holds, and what the applied theta moved since
the load cells last agreed well is rolled back (as the estimator rolls back the mass); a latched-out
load cell holds it for the rest of the run. The per-cable arithmetic (span Jacobians, the 7 x 4
projection by Cholesky) is one compiled call (numba, unless the JIT is off: kernels.jit_off_reason).

The rope's own dynamics (MoorDyn's waves, drag) are not in the model; on the dynamic plant they are
noise of tens of N on the tension rows, averaged over the window, and not only noise (below).

Measured (embedded rig, lockstep, dynamic plant of 20 segments, thesis path at 100 Hz, feed-forward
and mass estimation on; cycles.csv of each run):

- plant EA -20 % and density +10 %: tracking 31.0 / 38.6 mm rms / max without, 14.0 / 19.9 mm with
  (weight scale 1.086 for the plant's 1.10, EA held at 1); the mass estimate, 287 kg at rest (the
  heavier ropes' weight taken as payload), back to 263 kg (258.6 true) once the weight is identified;
- density +10 % alone: 4.3 / 11.5 mm (33 / 44 without: the error before the path has shown the
  weight, ~8 s); EA -20 % alone: 12.4 / 16.6 mm (as without: EA is held);
- no mismatch: 0.81 / 2.67 mm, both scales 1 (the weight target 1.006, inside the deadband).

With the pretension calibration (``--rope-calibration on``, 2000 N over 20 s; the figures over the
whole run, calibration included, then the path alone):

- plant EA -20 % and density +10 %: 4.63 / 16.5 mm (path 5.48 / 16.5; at rest during the calibration
  2.13 / 4.30), EA 0.822 for 0.80, weight 1.086 for 1.10, mass estimate 262.6 kg at the end;
- no mismatch: 0.73 / 2.87 mm, both scales 1 (targets: EA 1.036 inside its deadband, weight 1.009).

With the mass known (the default since; the same mismatch, and the runs above with
``calibration_mass_kg = 0``): 1.10 / 3.98 mm over the whole run, calibration included (the path after
it 0.52-3.98 mm), EA 0.823 for 0.80 and weight 1.108 for 1.10 at the path's start, the mass estimate
256 kg on the path; with no mismatch 0.75 / 2.43 mm, EA 0.979, weight 0.999.

What limits it with the mass unknown: (1) the weight, which the start pose cannot show: at rest the rope's weight and
the payload differ only in the horizontal balance, 2-4 N per 0.1 of omega (the vertical: 28 kg of
payload per 0.1), so it is found on the path's vertical leg as without the calibration (its standard
deviation below apply_sigma_weight ~4 s into the path) and the first leg builds 12-16 mm before;
(2) the compliance follows the weight through the calibration's combination, c = (d - 0.976 omega) /
0.22, so the weight's systematic error on the dynamic plant (1.083-1.089 for 1.10) comes back 4.4
times in c (EA 0.82-0.84 for 0.80), and the steady error on the path's last 20 s is 4.7-5.1 mm.

What limits it: the EA. Its target wanders 0.3-4 (no mismatch: 0.43-1.19; mismatch: 0.55-0.9 for
the true 0.8) with standard deviations 0.04-0.3 along the path: its signature (each rope's stretch
change T L - T0 L0 times the compliance error, mostly taken up by the pose) is a few N in the one
tension combination no pose explains, the size of the quasi-static model's error on the dynamic
plant (the ropes' waves; the lumped plant's tower tensions are also 5.5-6.7 N below the continuous
rope's, half a segment's weight). Applied even once well determined (sigma < 0.1, after the weight)
it made the no-mismatch run 1.4-1.7 / 4.7-5.6 mm. A weight error of 0.01 costs ~3 mm (0.3 m of pose
per unit of the scale), which the deadband and the freeze keep from the no-mismatch case.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.mechanics import kernels
from controller.mechanics.kernels import solve_given_H, span_jac

NROWS = 7  # 4 tower tensions + 3 equilibrium rows (4 cables)


@dataclass
class RopeIdParams:
    """The robot description's ``[rope_identification]`` table (every key optional).

    window_s: time constant of the forgetting of old cycles, s.
    sigma_tension_N: standard deviation of a tower tension against the quasi-static model, N (the
        load cell's noise and, mostly, the ropes' dynamics).
    sigma_force_N: standard deviation of the end-effector's quasi-static balance, N.
    prior_sigma: standard deviation of the prior of each scale at 1 (the model's value).
    apply_sigma_weight / apply_sigma_ea: each scale follows its target only while the target's
        standard deviation is below this (otherwise it holds).
    freeze_sigma_weight: the weight scale's target is frozen once its standard deviation is below this.
    weight_deadband: a weight-scale target within this of 1 is not applied (the scale holds at 1).
    rate_per_s: the most each scale moves per second.
    ea_scale_min / ea_scale_max, weight_scale_min / weight_scale_max: bounds of the scales.
    gate: a cycle whose reduced residual (chi-square, 3 dof, in sigmas) exceeds this is not used
        (on the path; the calibration's rows are all used: its residual is the signal).
    pretension_N, pretension_s: the pretension calibration's amplitude (N, each tower tension's
        reference) and duration (s); pretension_N = 0: none.
    ea_rate_per_s: the most the compliance scale moves per second (rate_per_s: the weight's).
    ea_deadband: a compliance-scale target within this of 1 is not applied (c holds at 1).
    """

    window_s: float = 10.0
    sigma_tension_N: float = 20.0
    sigma_force_N: float = 200.0
    prior_sigma: float = 0.3
    # Measured on the dynamic plant (thesis path): the weight scale's standard deviation falls below
    # 0.01 within ~8 s of motion and its target stays within 0.02 of the truth; the EA's stays
    # 0.05-0.3 and its target wanders 0.3-4 (the ropes' dynamics in the tension rows), so it is
    # applied only when it is well determined.
    apply_sigma_weight: float = 0.02
    apply_sigma_ea: float = 0.03
    # A constant once determined: below this standard deviation the weight scale's target is frozen
    # (fed back without end the identification drifted in the thesis path's last legs, 0.89 with no
    # mismatch, chi-square 15-80: a loop through the ropes, as the mass estimate's without its low-pass).
    freeze_sigma_weight: float = 0.003
    # The identification's systematic error on the dynamic plant (MoorDyn's lumped masses and the
    # ropes' dynamics against the quasi-static model): with no mismatch the weight scale's target
    # reached 1.023 and settled at 1.002-1.008, and fed back those 1-2 % cost 6-10 mm of tracking
    # (0.3 m of pose per unit of the scale). A target closer to 1 than this is not distinguished
    # from that error: the scale holds at 1 (the description's rope).
    weight_deadband: float = 0.03
    rate_per_s: float = 0.02
    ea_scale_min: float = 0.5
    ea_scale_max: float = 2.0
    weight_scale_min: float = 0.7
    weight_scale_max: float = 1.5
    gate: float = 400.0
    # The pretension calibration (`cablebot run --rope-calibration on`, controller/loop/cycle.py): before
    # the path, at rest at the start pose,
    # the internal force (the allocation's reference tension +-pretension_N, cables 1 and 3 up, 2 and 4
    # down) is raised and lowered again over ``pretension_s`` (fifths: at rest with the load cells'
    # gate on, up, held, down, at rest). It is the one tension combination no pose explains, and at rest the
    # ropes' waves have died down: there a wrong rope shows hundreds of N (the thesis path gives the
    # compliance a few N, the size of the waves' errors). 0: no calibration (module docstring).
    pretension_N: float = 2000.0
    pretension_s: float = 20.0
    # The most the compliance scale c moves per second (rate_per_s is the weight's).
    ea_rate_per_s: float = 0.1
    # The calibration's systematic error (the dynamic plant's lumped masses against the continuous
    # model): with no mismatch its combination put c at 1.032 (EA 0.969), and applied that cost
    # 2.1 / 6.9 mm of tracking (0.8 / 2.7 without). A compliance target closer to 1 than this is
    # not distinguished from that error: c holds at 1 (the description's EA).
    ea_deadband: float = 0.05
    # The end-effector's mass during the pretension calibration, kg: NaN (the default) the
    # description's (the platform empty at start-up), 0 not known. Known, the calibration's rows keep
    # the end-effector's balance (only the pose is projected off), so at rest the ropes' weight shows
    # in it instead of reading as payload, and both scales are identified before the path and kept
    # for the run (module docstring). Not known: the weight from the path's rows, as without it.
    calibration_mass_kg: float = math.nan

    @classmethod
    def from_robot(cls, robot: Any) -> "RopeIdParams":
        raw = getattr(robot, "raw", {}) or {}
        tab = raw.get("rope_identification", {}) or {}
        return cls(**{k: float(v) for k, v in tab.items() if k in cls.__dataclass_fields__})


def reduced_rows(px, py, pz, H, V, L, T, AX, AY, AZ, w, ie, w_m, ie_m, D, m, acx, acy, acz, Fx, Fy, Fz,
                 sT, sF, mscale, A, B, r, N, th0, th1, nn):
    """This cycle's 7 rows (module docstring) projected off the pose and the mass: B (7 x 2) and r (7)
    are left holding Bp = P B and rp = P r. Returns (chi, b00, b01, b11, g0, g1): the reduced
    chi-square rp'rp (3 dof, in sigmas; NaN when the rows are not finite or the 4 x 4 system is
    singular), Bp'Bp and Bp'(Bp theta_k - rp) with theta_k = (th0, th1), this cycle's parameters.

    px, py, pz: the pose (m, {A}); H, V: the FPK's end forces (N, 4), L: lengths (m), T: measured
    tower tensions (N); AX, AY, AZ: anchors (m); w, ie: this cycle's weight (N/m) and compliance
    (1/N); w_m, ie_m: the model's; D (4 x 2): dL_i/d(c, omega) of the encoder reference (m);
    m (kg), (acx, acy, acz) = g e_z + a (m/s^2), F (N); sT, sF (N); mscale: the mass column's unit
    (kg). A (7 x 4) and N (4 x 4) are scratch. nn: the nuisance columns projected off, 4 (the pose
    and the mass) or 3 (the pose alone: the mass m is known, and the balance's rows then show the
    ropes' weight, which at rest otherwise reads as payload)."""
    fx = fy = fz = 0.0
    for k in range(NROWS):
        for j in range(4):
            A[k, j] = 0.0
        B[k, 0] = 0.0
        B[k, 1] = 0.0
    exx = exy = eyy = 0.0
    for i in range(4):
        Li = L[i]
        Hi = H[i]
        Vi = V[i]
        dx = AX[i] - px
        dy = AY[i] - py
        s = math.hypot(dx, dy)
        ux = dx / s
        uy = dy / s
        hg = AZ[i] - pz
        ss, hh, sH, sV, sL, hH, hV, hL = span_jac(Hi, Vi, Li, w, ie)
        det = sH * hV - sV * hH
        i11 = hV / det
        i12 = -sV / det
        i21 = -hH / det
        i22 = sH / det
        # One Newton step on (H, V): the spans through p with this L (the FPK's are least squares)
        es = ss - s
        eh = hh - hg
        Hi -= i11 * es + i12 * eh
        Vi -= i21 * es + i22 * eh
        ss, hh, sH, sV, sL, hH, hV, hL = span_jac(Hi, Vi, Li, w, ie)
        det = sH * hV - sV * hH
        i11 = hV / det
        i12 = -sV / det
        i21 = -hH / det
        i22 = sH / det
        vt = Vi + w * Li
        tt = math.hypot(Hi, vt)
        tH = Hi / tt
        tV = vt / tt
        # d(H, V)/dp = J^-1 d(s_geo, h_geo)/dp with d s_geo = -(ux, uy, 0) dp, d h_geo = -dp_z
        Hpx = -i11 * ux
        Vpx = -i21 * ux
        Hpy = -i11 * uy
        Vpy = -i21 * uy
        Hpz = -i12
        Vpz = -i22
        A[i, 0] = (tH * Hpx + tV * Vpx) / sT
        A[i, 1] = (tH * Hpy + tV * Vpy) / sT
        A[i, 2] = (tH * Hpz + tV * Vpz) / sT
        # the spans' derivatives in the parameters at fixed (H, V): directly and through L = L0(theta) + ...
        ra = tt / Hi
        sc = ss - Hi * Li * ie
        hc = hh - (Vi * Li + 0.5 * w * Li * Li) * ie
        s_w = -sc / w + Li / (w * ra)
        h_w = -hc / w + Li * vt / (w * tt) + 0.5 * Li * Li * ie
        for q in range(2):
            dL = D[i, q]
            if q == 0:
                fs = ie_m * Hi * Li + sL * dL
                fh = ie_m * (Vi * Li + 0.5 * w * Li * Li) + hL * dL
                dw = 0.0
            else:
                fs = w_m * s_w + sL * dL
                fh = w_m * h_w + hL * dL
                dw = w_m
            dH = -(i11 * fs + i12 * fh)
            dV = -(i21 * fs + i22 * fh)
            B[i, q] = (tH * dH + tV * (dV + w * dL + Li * dw)) / sT
            B[4, q] += dH * ux / sF
            B[5, q] += dH * uy / sF
            B[6, q] += dV / sF
        r[i] = (tt - T[i]) / sT
        fx += Hi * ux
        fy += Hi * uy
        fz += Vi
        A[4, 0] += Hpx * ux / sF
        A[4, 1] += Hpy * ux / sF
        A[4, 2] += Hpz * ux / sF
        A[5, 0] += Hpx * uy / sF
        A[5, 1] += Hpy * uy / sF
        A[5, 2] += Hpz * uy / sF
        A[6, 0] += Vpx / sF
        A[6, 1] += Vpy / sF
        A[6, 2] += Vpz / sF
        q_ = Hi / s
        exx -= q_ * uy * uy
        exy += q_ * ux * uy
        eyy -= q_ * ux * ux
    A[4, 0] += exx / sF
    A[4, 1] += exy / sF
    A[5, 0] += exy / sF
    A[5, 1] += eyy / sF
    A[4, 3] = -acx * mscale / sF
    A[5, 3] = -acy * mscale / sF
    A[6, 3] = -acz * mscale / sF
    r[4] = (fx + Fx - m * acx) / sF
    r[5] = (fy + Fy - m * acy) / sF
    r[6] = (fz + Fz - m * acz) / sF
    # Normal equations of the nuisance columns with 3 right-hand sides (B's 2 and r): N = [A'A | A'B A'r]
    # scaled by the diagonal (Jacobi) so that the Cholesky sees O(1) numbers.
    for a in range(nn):
        for b in range(nn):
            acc = 0.0
            for k in range(NROWS):
                acc += A[k, a] * A[k, b]
            N[a, b] = acc
    nan = math.nan
    for a in range(nn):
        if not N[a, a] > 0.0:
            return nan, nan, nan, nan, nan, nan
    scl = (math.sqrt(N[0, 0]), math.sqrt(N[1, 1]), math.sqrt(N[2, 2]), math.sqrt(N[3, 3]) if nn == 4 else 1.0)
    for a in range(nn):
        for b in range(nn):
            N[a, b] /= scl[a] * scl[b]
    # Cholesky N = R'R in place (upper), then the projections of B's columns and r: x = P v = v - A N^-1 A' v
    for a in range(nn):
        acc = N[a, a]
        for k in range(a):
            acc -= N[k, a] * N[k, a]
        if not acc > 1e-12:
            return nan, nan, nan, nan, nan, nan
        d = math.sqrt(acc)
        N[a, a] = d
        for b in range(a + 1, nn):
            acc = N[a, b]
            for k in range(a):
                acc -= N[k, a] * N[k, b]
            N[a, b] = acc / d
    chi = 0.0
    for col in range(3):
        # v = B[:, col] or r
        y = [0.0, 0.0, 0.0, 0.0]
        for a in range(nn):
            acc = 0.0
            for k in range(NROWS):
                v = B[k, col] if col < 2 else r[k]
                acc += A[k, a] * v
            y[a] = acc / scl[a]
        # solve R'R x = y
        for a in range(nn):
            acc = y[a]
            for k in range(a):
                acc -= N[k, a] * y[k]
            y[a] = acc / N[a, a]
        for a in range(nn - 1, -1, -1):
            acc = y[a]
            for k in range(a + 1, nn):
                acc -= N[a, k] * y[k]
            y[a] = acc / N[a, a]
        for a in range(nn):
            y[a] /= scl[a]
        # the projected column, into the scratch column N[:, 4] is too short: write it back in place
        for k in range(NROWS):
            acc = 0.0
            for a in range(nn):
                acc += A[k, a] * y[a]
            if col < 2:
                B[k, col] -= acc
            else:
                r[k] -= acc
    b00 = b01 = b11 = g0 = g1 = 0.0
    for k in range(NROWS):
        chi += r[k] * r[k]
        u = B[k, 0]
        v = B[k, 1]
        b00 += u * u
        b01 += u * v
        b11 += v * v
        y = u * th0 + v * th1 - r[k]
        g0 += u * y
        g1 += v * y
    return chi, b00, b01, b11, g0, g1


_COMPILED: list = []


def _kernel():
    """reduced_rows compiled by numba (kernels' policy: None when the JIT is off), once per process."""
    if kernels.compiled() is None:  # (also registers span_jac as jitable for the compiled call)
        return None
    if not _COMPILED:
        import numba

        k = numba.njit(cache=True, fastmath=False, nogil=True)(reduced_rows)
        # compiled (or loaded from the cache) here, with the loop's argument types, never on a cycle
        v4 = np.full(4, 10.0)
        k(0.0, 0.0, 0.0, v4 * 1000.0, v4, v4 * 5.0, v4 * 1000.0, np.arange(4.0) + 20.0, np.arange(4.0) + 30.0,
          v4, 24.0, 5e-8, 24.0, 5e-8, np.zeros((4, 2)), 100.0, 0.0, 0.0, 9.81, 0.0, 0.0, 0.0, 20.0, 20.0,
          100.0, np.zeros((NROWS, 4)), np.zeros((NROWS, 2)), np.zeros(NROWS), np.zeros((4, 4)), 1.0, 1.0, 4)
        _COMPILED.append(k)
    return _COMPILED[0]


def reference_length(s: float, h: float, T0: float, w: float, ie: float, H0: float,
                     max_iter: int = 30) -> float:
    """The unstretched length (m) of a rope of weight w (N/m) and compliance ie (1/N) that spans
    (s, h) (m) with tension T0 (N) at its tower end: Newton on H (start H0) with each H's catenary."""
    return reference_span(s, h, T0, w, ie, H0, max_iter)[0]


def reference_span(s: float, h: float, T0: float, w: float, ie: float, H0: float,
                   max_iter: int = 30) -> tuple[float, float, float]:
    """:func:`reference_length`'s rope: (L, H, V), its unstretched length (m) and the force it pulls
    the end-effector with, horizontal towards the tower and vertical (N, up)."""
    H = H0
    V = L = math.nan
    for _ in range(max_iter):
        V, L, dV, dLdH, *_ = solve_given_H(H, s, h, w, ie, V, L, 1e-12, 20)
        vt = V + w * L
        tt = math.hypot(H, vt)
        f = tt - T0
        dT = (H + vt * (dV + w * dLdH)) / tt
        step = f / dT
        H -= step
        if abs(step) < 1e-9 * H:
            break
    V, L, *_ = solve_given_H(H, s, h, w, ie, V, L, 1e-12, 20)
    return L, H, V


def _solve_info(l00: float, l01: float, l11: float, h0: float, h1: float) -> tuple[float, float, float, float] | None:
    """The scales (c, omega) of a 2 x 2 symmetric information system Lam theta = h, and their standard
    deviations sqrt(diag(Lam^-1)): (t0, t1, s0, s1); None when Lam is not positive definite."""
    det = l00 * l11 - l01 * l01
    if not det > 0.0:
        return None
    return ((l11 * h0 - l01 * h1) / det, (l00 * h1 - l01 * h0) / det, math.sqrt(l11 / det), math.sqrt(l00 / det))


class RopeIdentifier:
    """The online identification of (c, omega) (module docstring). Build once; all buffers here."""

    def __init__(self, model: Any, dt: float, params: RopeIdParams | None = None,
                 hold_s: float = 1.0) -> None:
        self.p = pp = params or RopeIdParams()
        self.model = model
        self.n = n = model.n
        if n != 4:
            raise ValueError("rope identification is written for 4 cables")
        self.dt = float(dt)
        self.w_m = float(model.w)
        self.ie_m = 0.0 if math.isinf(model.EA) else 1.0 / float(model.EA)
        self.lam = math.exp(-self.dt / max(pp.window_s, self.dt))
        self.AX = np.array([float(a[0]) for a in model.anchors])
        self.AY = np.array([float(a[1]) for a in model.anchors])
        self.AZ = np.array([float(a[2]) for a in model.anchors])
        self._A = np.zeros((NROWS, 4))
        self._B = np.zeros((NROWS, 2))
        self._r = np.zeros(NROWS)
        self._N = np.zeros((4, 4))
        self._D = np.zeros((n, 2))
        self._L = np.zeros(n)
        self._T = np.zeros(n)
        self._H = np.zeros(n)
        self._V = np.zeros(n)
        self.Lam = np.zeros((2, 2))
        self.g = np.zeros(2)
        self._lam0 = 1.0 / pp.prior_sigma**2
        # c bounds from the EA scale's: c = 1 / ea_scale
        self.c_min, self.c_max = 1.0 / pp.ea_scale_max, 1.0 / pp.ea_scale_min
        self.rate = pp.rate_per_s * self.dt
        self.rate_c = pp.ea_rate_per_s * self.dt
        self.Lam_cal = np.zeros((2, 2))   # the pretension calibration's information (never forgotten)
        self.g_cal = np.zeros(2)
        # the end-effector's mass the calibration may assume, kg (NaN: not known; RopeIdParams)
        mk = float(pp.calibration_mass_kg)
        self.mass_known = float(model.mass) if mk != mk else (mk if mk > 0.0 else math.nan)
        self._hold_cycles = max(1, int(round(hold_s / self.dt)))
        k = _kernel()
        self._k = k if k is not None else reduced_rows
        self._jit = k is not None
        # the quadratic model of the reference lengths in (c, omega): dL0 = b.d + d'Q d/2 per cable
        self._b = np.zeros((n, 2))
        self._Q = np.zeros((n, 3))   # (qcc, qww, qcw)
        self._bV = np.zeros((n, 2))  # the same of each rope's vertical pull on the end-effector, N
        self._QV = np.zeros((n, 3))
        self.reset()

    def reset(self) -> None:
        """Back to the model's parameters, no information (a new run)."""
        self.c = 1.0
        self.omega = 1.0
        self.target = [1.0, 1.0]
        self.sigma = [math.inf, math.inf]
        self.Lam[:] = 0.0
        self.Lam[0, 0] = self.Lam[1, 1] = self._lam0
        self.g[0] = self.g[1] = self._lam0
        self.chi2 = math.nan
        self.used = 0
        self.rejected = 0
        self.started = False
        self._trusted = (1.0, 1.0)
        self._hold = 0
        self.latched = False
        self.weight_frozen = False
        # the pretension calibration runs (cycle.py sets it): rows into Lam_cal, nothing applied
        self.calibrating = False
        self.Lam_cal[:] = 0.0
        self.g_cal[:] = 0.0
        self._cal_info = False
        # the calibration with the known mass is over: both scales fixed at its targets for the run
        self.calibrated = False
        self.offset_ref: list[float] = [0.0] * self.n

    def preset(self, ea_scale: float, weight_scale: float, sigma=(math.nan, math.nan)) -> None:
        """A calibration kept from an earlier run (cablebot serve's state directory): both scales
        fixed there for this run, as after the calibration with the known mass (call after
        :meth:`start`; the caller applies them, cycle.py ``_apply_rope``)."""
        c = min(max(1.0 / float(ea_scale), self.c_min), self.c_max)
        om = min(max(float(weight_scale), self.p.weight_scale_min), self.p.weight_scale_max)
        self.c, self.omega = c, om
        self.target = [c, om]
        self.sigma = [float(sigma[0]), float(sigma[1])]
        self._trusted = (c, om)
        self.calibrated = True
        self._update_D()

    # ---- the reference -------------------------------------------------------------------------
    def start(self, pose0, tensions0, offsets, H0) -> None:
        """Motion starts: the encoder reference (``offsets``, m, at rest at ``pose0`` with tower
        tensions ``tensions0``, N) is taken as the model's; fit L0_i(c, omega) (module docstring).
        H0: a horizontal tension per cable to start the per-cable solves from (N)."""
        self.offset_ref = [float(v) for v in offsets]
        self.bracket = [0.0] * self.n
        hc, hw = 0.1, 0.05
        px, py, pz = (float(v) for v in pose0)
        for i in range(self.n):
            s = math.hypot(self.AX[i] - px, self.AY[i] - py)
            h = self.AZ[i] - pz
            T0 = float(tensions0[i])
            Hs = float(H0[i])

            def span(c, om):
                return reference_span(s, h, T0, self.w_m * om, self.ie_m * c, Hs)

            # L0_i and V_i at the centre and at the stencil's points: their quadratic models
            pts = [span(1.0, 1.0), span(1.0 + hc, 1.0), span(1.0 - hc, 1.0), span(1.0, 1.0 + hw),
                   span(1.0, 1.0 - hw), span(1.0 + hc, 1.0 + hw)]
            for q, (b, Q) in enumerate(((self._b, self._Q), (self._bV, self._QV))):
                f0, fcp, fcm, fwp, fwm, fcw = (pt[2 * q] for pt in pts)  # (L: index 0, V: index 2)
                b[i, 0] = (fcp - fcm) / (2 * hc)
                b[i, 1] = (fwp - fwm) / (2 * hw)
                Q[i, 0] = (fcp - 2 * f0 + fcm) / hc**2
                Q[i, 1] = (fwp - 2 * f0 + fwm) / hw**2
                Q[i, 2] = (fcw - fcp - fwp + f0) / (hc * hw)
            self.bracket[i] = pts[0][0]
        self.started = True
        self._update_D()

    def reference_shift(self, i: int) -> float:
        """L0_i(c, omega) - L0_i(1, 1), m (the quadratic model)."""
        return self._quad(self._b[i], self._Q[i])

    def weighed_shift(self, g: float) -> float:
        """What the applied rope changes the end-effector's weighed mass at the start pose by, kg:
        sum_i (V_i(c, omega) - V_i(1, 1)) / g, V_i the vertical pull of the rope that reaches its
        tower with the tension measured at rest there (quadratic models, as the reference's). A
        heavier rope than the model carries more of the tower's tension itself: the same readings
        weigh the end-effector lighter. (The mass the allocation needs at rest there with this rope.)"""
        return sum(self._quad(self._bV[i], self._QV[i]) for i in range(self.n)) / g

    def _quad(self, b, Q) -> float:
        dc, dw = self.c - 1.0, self.omega - 1.0
        return b[0] * dc + b[1] * dw + 0.5 * Q[0] * dc * dc + 0.5 * Q[1] * dw * dw + Q[2] * dc * dw

    def _update_D(self) -> None:
        dc, dw = self.c - 1.0, self.omega - 1.0
        for i in range(self.n):
            b, Q = self._b[i], self._Q[i]
            self._D[i, 0] = b[0] + Q[0] * dc + Q[2] * dw
            self._D[i, 1] = b[1] + Q[1] * dw + Q[2] * dc

    @property
    def w(self) -> float:
        return self.w_m * self.omega

    @property
    def inv_EA(self) -> float:
        return self.ie_m * self.c

    @property
    def ea_scale(self) -> float:
        return 1.0 / self.c

    # ---- one cycle -----------------------------------------------------------------------------
    def step(self, est: Any, lengths, tensions, accel, g: float, F_ext, moving: bool) -> bool:
        """One cycle after the estimator's update: accumulate this cycle's rows when usable, move the
        applied parameters toward the target. Returns whether the applied parameters changed."""
        if not self.started or self.latched:
            return False
        if self.calibrated:
            # (identified at rest with the known mass: a rope does not change along a run; what is
            # left is to reach the targets at the rate limits, then nothing)
            return self._move(self.target[0], self.target[1])
        cal = self.calibrating
        # with the known mass the calibration keeps the balance's rows (only the pose projected off)
        known = cal and self.mass_known == self.mass_known
        if getattr(est, "load_cells_latched", False):
            self.latched = True
            return self._rollback()
        if not cal and not getattr(est, "load_cells_consistent", True):
            # a load cell disagrees: hold, and undo what the parameters moved while it built up
            self._hold = self._hold_cycles
            self.rejected += 1
            return self._rollback()
        if self._hold > 0:
            self._hold -= 1
            return False
        tr = getattr(est, "_track", None)
        if not (moving and getattr(est, "measured", False) and tr is not None and tr.converged):
            return False
        p = tr.pose_m
        Lb, Tb, Hb, Vb = self._L, self._T, self._H, self._V
        Lb[:] = lengths
        Tb[:] = tensions
        Hb[:] = tr.H_N
        Vb[:] = tr.V_N
        ax, ay, az = (float(v) for v in accel) if accel is not None else (0.0, 0.0, 0.0)
        m = self.mass_known if known else float(est.mass_estimate)
        pp = self.p
        c, om = self.c, self.omega
        chi, b00, b01, b11, g0, g1 = self._k(float(p[0]), float(p[1]), float(p[2]), Hb, Vb, Lb, Tb, self.AX, self.AY, self.AZ,
                      self.w_m * om, self.ie_m * c, self.w_m, self.ie_m, self._D, m, ax, ay, g + az,
                      float(F_ext[0]), float(F_ext[1]), float(F_ext[2]), pp.sigma_tension_N, pp.sigma_force_N,
                      100.0, self._A, self._B, self._r, self._N, c, om, 3 if known else 4)
        self.chi2 = chi
        if not (chi == chi and b00 + b11 + g0 + g1 == b00 + b11 + g0 + g1) or (chi > pp.gate and not cal):
            self.rejected += 1
            return False
        # accumulate the pseudo-measurement Bp theta = Bp theta_k - rp (module docstring)
        if cal:
            # The calibration's rows (at rest, the pretension's): kept apart and never forgotten (its
            # excitation is not repeated on the path), added to the path's window below.
            Lc, gc = self.Lam_cal, self.g_cal
            Lc[0, 0] += b00
            Lc[0, 1] += b01
            Lc[1, 0] += b01
            Lc[1, 1] += b11
            gc[0] += g0
            gc[1] += g1
        else:
            lam = self.lam
            L0 = self._lam0 * (1.0 - lam)
            Lw, gw = self.Lam, self.g
            Lw[0, 0] = lam * Lw[0, 0] + b00 + L0
            Lw[0, 1] = Lw[1, 0] = lam * Lw[0, 1] + b01
            Lw[1, 1] = lam * Lw[1, 1] + b11 + L0
            gw[0] = lam * gw[0] + g0 + L0
            gw[1] = lam * gw[1] + g1 + L0
        self.used += 1
        if known:
            return self._calibration_step(est)
        # The targets from the path's window (the weight's always: what it was without the calibration)
        Lw, gw, Lc, gc = self.Lam, self.g, self.Lam_cal, self.g_cal
        sol = _solve_info(Lw[0, 0], Lw[0, 1], Lw[1, 1], gw[0], gw[1])
        if sol is None:
            return False
        t0, t1, s0, s1 = sol
        if self.weight_frozen:
            t1, s1 = self.target[1], self.sigma[1]
        elif s1 <= pp.freeze_sigma_weight and not cal:
            self.weight_frozen = True
        # With the calibration's combination the compliance is taken given the weight (its
        # conditional on the weight's target, from the path's rows and the calibration's): the
        # calibration ties c to omega, and the path shows omega.
        cal_info = self._cal_info
        if cal_info:
            l00, l01, h0 = Lw[0, 0] + Lc[0, 0], Lw[0, 1] + Lc[0, 1], gw[0] + gc[0]
            t0 = (h0 - l01 * t1) / l00
            s0 = 1.0 / math.sqrt(l00)
        self.target[0], self.target[1] = t0, t1
        self.sigma[0], self.sigma[1] = s0, s1
        if est.load_cell_stat <= 0.25 * getattr(getattr(est, "params", None), "load_cell_gate", math.inf):
            self._trusted = (c, om)
        if cal:
            return False  # (nothing applied at rest: the rows stay linearised at the model's rope)
        if self.sigma[1] > pp.apply_sigma_weight:
            t1 = self.omega
        elif abs(t1 - 1.0) <= pp.weight_deadband:
            t1 = 1.0
        if self.sigma[0] > pp.apply_sigma_ea or not (self.weight_frozen or cal_info and s1 <= pp.apply_sigma_weight):
            # (the EA's target is biased while the weight's is not yet right: it follows only after,
            # or, with the calibration's combination, once the weight's target is well determined)
            t0 = self.c
        elif cal_info:
            # the compliance given the weight that is applied (with the weight held at 1 by its
            # deadband, the conditional on its target would put the target's error into c)
            t0 = (h0 - l01 * t1) / l00
            if abs(t0 - 1.0) <= pp.ea_deadband:
                t0 = 1.0
        return self._move(t0, t1)

    def _calibration_step(self, est: Any) -> bool:
        """The calibration with the known mass, after this cycle's rows: the targets from all of its
        information (and the path's window: the prior, the first fifth at rest), each scale applied
        once its standard deviation is below its ``apply_sigma_*``. The rows are linearised at the
        applied scales (as on the path): each cycle's pseudo-measurement is taken nearer the truth."""
        pp = self.p
        sol = self._solve_with_calibration()
        if sol is None:
            return False
        t0, t1, self.sigma[0], self.sigma[1] = sol
        self.target[0], self.target[1] = t0, t1
        if self.sigma[1] > pp.apply_sigma_weight:
            t1 = self.omega
        if self.sigma[0] > pp.apply_sigma_ea:
            t0 = self.c
        return self._move(t0, t1)

    def end_calibration(self) -> None:
        """The pretension calibration is over (cycle.py): from now on the path's rows.

        Of its information only the best-determined combination of (c, omega) is kept (the
        eigenvector of the larger eigenvalue of Lam_cal, at the value the calibration with the prior
        gives it). Why: at one pose the internal force shows the ropes' tension-to-length ratio,
        axial stretch and sag together, i.e. one combination (measured: omega + ~0.23 c, through the
        truth); along the other the rows linearised at the model's rope put the estimate 30 of its
        own standard deviations off (c 3.9 for the true 1.25), so that one is left to the path."""
        self.calibrating = False
        Lc, gc = self.Lam_cal, self.g_cal
        if self.mass_known == self.mass_known and Lc[0, 0] + Lc[1, 1] > 0.0:
            # with the known mass both scales were identified at rest: fixed at their targets
            self.calibrated = True
            return
        ev, V = np.linalg.eigh(Lc)
        lam_max = float(ev[1])
        if not lam_max > 0.0:
            Lc[:] = 0.0
            gc[:] = 0.0
            return
        v = V[:, 1]
        # (the path window's prior keeps Lam + Lam_cal positive definite: the solve always has a value)
        t0, t1, _, _ = self._solve_with_calibration()
        d = float(v[0] * t0 + v[1] * t1)
        self._cal_info = True
        Lc[:] = lam_max * np.outer(v, v)
        gc[:] = lam_max * d * v

    def _solve_with_calibration(self) -> tuple[float, float, float, float] | None:
        """The scales from the path's window and the calibration's information together (Lam + Lam_cal)
        and their standard deviations: :func:`_solve_info` of their sums."""
        Lw, gw, Lc, gc = self.Lam, self.g, self.Lam_cal, self.g_cal
        return _solve_info(Lw[0, 0] + Lc[0, 0], Lw[0, 1] + Lc[0, 1], Lw[1, 1] + Lc[1, 1], gw[0] + gc[0], gw[1] + gc[1])

    def _move(self, t0: float, t1: float) -> bool:
        lim = self.rate
        # (the compliance's own rate: 1/EA moves the lengths by T L d(1/EA), a few mm for the whole
        # 25 %, where the weight's sag moves them by tens: the weight's rate would take 12 s for it)
        c = self.c + min(max(t0 - self.c, -self.rate_c), self.rate_c)
        om = self.omega + min(max(t1 - self.omega, -lim), lim)
        c = min(max(c, self.c_min), self.c_max)
        om = min(max(om, self.p.weight_scale_min), self.p.weight_scale_max)
        if not (math.isfinite(c) and math.isfinite(om)) or (c == self.c and om == self.omega):
            return False
        self.c, self.omega = c, om
        self._update_D()
        return True

    def _rollback(self) -> bool:
        c, om = self._trusted
        if c == self.c and om == self.omega:
            return False
        self.c, self.omega = c, om
        self._update_D()
        return True
