"""The ropes' modes as states of a Kalman filter: the tower tensions' dynamic part, tracked and predicted.

The estimator's quasi-static model gives each tower's tension from the catenary that spans the tower and
the platform with the paid-out length; on the dynamic plant the load cells depart from it because the
ropes and the platform ring in their coupled modes (:mod:`controller.mechanics.rope_chain`). Measured
along the harvesting sweep (lockstep, dynamic plant, the true pose, noise-free tensions): 180-560 N rms
per cable, 64-89 % of it in 0.9-2.5 Hz, where the chain's coupled modes are, 10-28 % in 2.5-10 Hz,
under 1 % below 0.3 Hz. A rope is ~360 N per mm of stretch, so to the quasi-static model this is a
millimetre of pose, and the estimator rejects the tensions where they ring most (issue 29).

This filter carries the modes the load cells see as states, issue 29's "modes as states of the
filterpy filter":

- per mode j of the chain (mass-normalised coordinate q_j, kg^0.5 m), the state (q_j, dq_j/dt), a
  damped oscillator at the chain's omega_j with damping ratio ``zeta``, driven by a white modal force
  of density ``modal_force`` (kg^0.5 m / s^1.5): what excites the modes beyond the known input below
  (the wind, the payload, what the input's model leaves out);
- per load cell a bias b_i (N), a random walk of density ``bias_rate`` (N / s^0.5): what the static
  catenary at the reference pose gets wrong (the pose, the mass) and that does not ring;
- the measurement z = T_measured - T_static (N, per cable) = C q + b + v, C the towers' tension per
  unit of each mode (``ChainModes.tower_tension_N``), v the load cells' noise (``sigma_N``), T_static
  the static equilibrium's tower tensions for the paid-out lengths (the FPK from the lengths alone);
- as a known input, the inertia of the quasi-static configuration: as the platform's static pose for
  the lengths accelerates by a (m/s^2), the chain's static shape does too (each rope's node k of N by
  about k/N of it), and mode j feels the modal force -phi_j^T M S a (S the nodes' share of the motion:
  the modal-superposition split of a driven structure into its quasi-static motion and its modes).

Each mode's transition over dt is exact (the matrix exponential of the oscillator), its process noise
Van Loan's integral of the modal force. The modes come from the chain at a pose and are rebuilt as the
platform moves (tens of milliseconds each: off the cycle's path); :meth:`TensionModeFilter.set_modes`
carries the state over by projecting the chain's motion onto the new shapes (q_new = Phi_new^T M Phi_old
q_old), so a ring in progress survives the rebuild. The filter's size is fixed at construction (``k_max``
modes; unused slots have no dynamics and no weight): its buffers are allocated once. A cycle's step is
:func:`block_step`, the same predict and update as filterpy's on the same matrices but using the
block-diagonal transition (O(states^2 x load cells) instead of filterpy's O(states^3)), compiled by
numba (45 us against filterpy's 495 us at 84 states, side by side in ``cablebot bench``); with the JIT
off, filterpy's own.

Units SI; the tensions are the towers' (what a load cell at the top of each tower reads).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from filterpy.kalman import KalmanFilter

from controller.mechanics.rope_chain import ChainModes


@dataclass
class TensionModeParams:
    """The filter's noise model. ``zeta``: the modes' damping ratio (1); ``modal_force``: the density of
    the white modal force exciting each mode (kg^0.5 m s^-1.5); ``bias_rate``: the random-walk density of
    each load cell's bias (N s^-0.5); ``sigma_N``: a load cell's noise (N); ``f_max_hz``: the highest
    mode carried; ``min_share``: a mode is carried when its visibility (:func:`select_modes`) is at
    least this share of the most visible mode's."""

    # Measured on the dynamic plant at rest after a pluck (tests/test_tension_modes.py): its ropes
    # barely damp (a fit of the free ring is best at zeta 0-0.002), and a filter driven harder than
    # 0.002 follows the load cells' noise instead of the modes (0.02: its 0.25 s forecast 29-44 N rms
    # off, 0.002: 6 N, the noise's level).
    zeta: float = 0.002
    modal_force: float = 0.002
    bias_rate: float = 20.0
    sigma_N: float = 5.0
    # The ropes' axial modes (24-29 Hz on this robot) ring in the load cells too and are below a 100 Hz
    # loop's Nyquist frequency: carried, as the first transverse ones are.
    f_max_hz: float = 35.0
    min_share: float = 0.0


def select_modes(modes: ChainModes, k_max: int, f_max_hz: float, min_share: float) -> np.ndarray:
    """Indices (ascending frequency) of at most ``k_max`` modes below ``f_max_hz`` that the load cells
    see ring: a mode's visibility is its largest tower tension per unit coordinate times how far an
    impulse moves the coordinate where the robot is excited (the platform: gusts, payload, the path's
    inertia; each rope's first node: the winches), |phi_platform| + sum_i |phi_node1,i|, over omega
    (mode j's impulse response is (phi_j^T f) / omega_j sin(omega_j t)). Those with at least
    ``min_share`` of the most visible one's, the most visible first when more qualify."""
    f = modes.frequencies_hz
    om = 2.0 * math.pi * np.maximum(f, 1e-9)
    phi = modes.shapes
    drive = np.linalg.norm(modes.platform, axis=0)
    for j0 in modes.first_node_dof:
        drive = drive + np.linalg.norm(phi[j0:j0 + 3, :], axis=0)
    vis = np.max(np.abs(modes.tower_tension_N), axis=0) * drive / om
    cand = np.flatnonzero((f < f_max_hz) & (f > 0.0))
    if cand.size == 0:
        return cand
    keep = cand[vis[cand] >= min_share * float(np.max(vis[cand]))]
    keep = keep[np.argsort(-vis[keep])][:k_max]
    return np.sort(keep)


def static_tensions_into(fpk, lengths_m, mass_kg: float, g: float, w: float, track, max_iter: int,
                         out: np.ndarray, external_force_N=(0.0, 0.0, 0.0)) -> bool:
    """The towers' tensions (N, into ``out``) of the static equilibrium for the paid-out ``lengths_m`` (m)
    with the platform weighing ``mass_kg`` under ``external_force_N`` (N {A}), from ``fpk`` (the consistent
    FPK: lengths alone) warm from ``track`` (filled: its pose is the static pose, m {A}), at most
    ``max_iter`` steps. Converged? (``out`` untouched when not.) Allocates nothing: the cycle's form."""
    Fe = external_force_N
    fpk.set_wrench(-Fe[0], -Fe[1], float(mass_kg) * float(g) - Fe[2])
    fpk.track(lengths_m, None, track, max_iter)
    if not track.converged:
        return False
    H, V = track.H_N, track.V_N
    for i in range(out.shape[0]):
        out[i] = math.hypot(H[i], V[i] + w * lengths_m[i])
    return True


def static_tower_tensions(fpk, lengths_m, mass_kg: float, g: float, w: float, track=None) -> tuple[np.ndarray, np.ndarray]:
    """The static equilibrium for the paid-out ``lengths_m`` (m) with the platform weighing ``mass_kg``:
    (the towers' tensions, N; the pose, m {A}), from ``fpk`` (the consistent FPK: lengths alone, the
    wrench set to the weight) warm from ``track`` when given. NaN where it did not converge. This is
    what the filter's measurement departs from (:func:`static_tensions_into`, allocating its results)."""
    tr = fpk.new_track() if track is None else track
    T = np.zeros(len(lengths_m))
    if not static_tensions_into(fpk, lengths_m, mass_kg, g, w, tr, 30, T):
        return np.full(len(lengths_m), math.nan), np.full(3, math.nan)
    return T, np.array(tr.pose_m, dtype=float)


def mass_from_biases(bias_N, dT_dm_N_kg, mass_ref_kg: float) -> float:
    """The platform's mass (kg) that the load cells' biases say: with the static tensions taken at
    ``mass_ref_kg`` for the paid-out lengths, a platform heavier by dm shows in every tower as
    dT/dm dm (``dT_dm_N_kg``, N/kg per cable at those lengths), and the ringing is in the modes, not
    the biases; the least-squares dm of the biases on that direction, added to the reference. (A
    load cell's own offset shows too; the four cells' direction of a mass change is one of four.)"""
    s = np.asarray(dT_dm_N_kg, dtype=float)
    return float(mass_ref_kg) + float(s @ np.asarray(bias_N, dtype=float)) / float(s @ s)


def _oscillator(omega: float, zeta: float, q: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi 2x2, Q 2x2): the exact transition of x'' + 2 zeta omega x' + omega^2 x = w over dt, and Van
    Loan's integral of the white force w of density q."""
    A = np.array([[0.0, 1.0], [-omega * omega, -2.0 * zeta * omega]])
    G = np.array([[0.0], [1.0]])
    M = np.zeros((4, 4))
    M[:2, :2] = -A
    M[:2, 2:] = G @ G.T * (q * q)
    M[2:, 2:] = A.T
    E = scipy.linalg.expm(M * dt)
    Phi = E[2:, 2:].T
    Q = Phi @ E[:2, 2:]
    return Phi, 0.5 * (Q + Q.T)


def _rows_by_F(F, A, out, n_blocks, nb0) -> None:
    """out = F A for the filter's block-diagonal F (2x2 oscillator blocks, then zero slots, then the
    biases' identity); whole rows at a time, so that the inner loops run along contiguous memory."""
    n = A.shape[0]
    for a in range(n_blocks):
        i = 2 * a
        f00 = F[i, i]
        f01 = F[i, i + 1]
        f10 = F[i + 1, i]
        f11 = F[i + 1, i + 1]
        for j in range(n):
            p0 = A[i, j]
            p1 = A[i + 1, j]
            out[i, j] = f00 * p0 + f01 * p1
            out[i + 1, j] = f10 * p0 + f11 * p1
    for i in range(2 * n_blocks, 2 * nb0):
        for j in range(n):
            out[i, j] = 0.0
    for i in range(2 * nb0, n):
        for j in range(n):
            out[i, j] = A[i, j]


def block_step(x, P, F, Q, H, R, B, u, use_u, z, n_blocks, nb0, y, S, SI, PHt_T, K_T, T1, C, predicted,
               dynamic, bias) -> float:
    """One predict + update of the filter, in place, using its structure: F is block diagonal (a 2x2
    oscillator per mode slot, of which the first ``n_blocks`` of ``nb0`` carry a mode and the rest are
    zero, then the biases' identity) and H has non-zeros only in the carried modes' position columns
    and the biases' columns. The same filter as filterpy's ``predict(u)`` then ``update(z)``
    (tests/test_tension_modes.py compares them to 1e-9), in O(states^2 x measurements) instead of the
    general filter's O(states^3) (its Joseph-form covariance): P = (F P) F^T + Q, and the optimal gain's
    P - K S K^T, symmetrised. Fills ``predicted`` (H x before the update, m), ``dynamic`` (C q after it,
    C the carried modes' tower tensions, m x nb0) and ``bias`` (the states after the modes'), and returns
    the normalised innovation squared y^T S^-1 y; NaN (and ``y`` NaN, the prediction kept) when ``z``
    had a non-finite entry. Buffers: ``y`` (m), ``S``/``SI`` (m x m), ``PHt_T``/``K_T``
    (m x n: (P H^T)^T and the gain's transpose), ``T1`` (n x n). Plain Python, compiled by numba
    where the JIT is on (:func:`_compiled_step`)."""
    n = x.shape[0]
    m = z.shape[0]
    b0 = 2 * nb0
    # x = F x + B u
    for a in range(n_blocks):
        i = 2 * a
        x0 = x[i]
        x1 = x[i + 1]
        x[i] = F[i, i] * x0 + F[i, i + 1] * x1
        x[i + 1] = F[i + 1, i] * x0 + F[i + 1, i + 1] * x1
        if use_u:
            for c in range(3):
                x[i] += B[i, c] * u[c]
                x[i + 1] += B[i + 1, c] * u[c]
    for i in range(2 * n_blocks, b0):
        x[i] = 0.0
    # P = (F P) F^T + Q: F's rows, then its columns within each row (contiguous memory both times)
    _rows_by_F(F, P, T1, n_blocks, nb0)
    k2 = 2 * n_blocks
    for r in range(n):
        for a in range(n_blocks):
            i = 2 * a
            t0 = T1[r, i]
            t1 = T1[r, i + 1]
            P[r, i] = t0 * F[i, i] + t1 * F[i, i + 1]
            P[r, i + 1] = t0 * F[i + 1, i] + t1 * F[i + 1, i + 1]
        for j in range(k2, b0):
            P[r, j] = 0.0
        for j in range(b0, n):
            P[r, j] = T1[r, j]
    for a in range(n_blocks):
        i = 2 * a
        P[i, i] += Q[i, i]
        P[i, i + 1] += Q[i, i + 1]
        P[i + 1, i] += Q[i + 1, i]
        P[i + 1, i + 1] += Q[i + 1, i + 1]
    for i in range(b0, n):
        for j in range(b0, n):
            P[i, j] += Q[i, j]
    for c in range(m):
        hx = 0.0
        for j in range(n):
            hx += H[c, j] * x[j]
        predicted[c] = hx
    finite = True
    for c in range(m):
        if not math.isfinite(z[c]):
            finite = False
    if not finite:
        for d in range(m):
            y[d] = math.nan
        _outputs(x, C, n_blocks, nb0, dynamic, bias)
        return math.nan
    # (P H^T)^T = H P, rows of P combined; y = z - H x
    for c in range(m):
        for r in range(n):
            PHt_T[c, r] = 0.0
        for j in range(n):
            if j < 2 * n_blocks and j % 2 == 1:
                continue
            if 2 * n_blocks <= j < b0:
                continue
            h = H[c, j]
            if h == 0.0:
                continue
            for r in range(n):
                PHt_T[c, r] += h * P[j, r]
        y[c] = z[c] - predicted[c]
    for c in range(m):
        for d in range(m):
            acc = R[c, d]
            for j in range(n):
                acc += H[c, j] * PHt_T[d, j]
            S[c, d] = acc
    SI[:, :] = np.linalg.inv(S)
    # K^T = S^-1 (P H^T)^T; x += K y; P -= K (P H^T)^T
    for c in range(m):
        for r in range(n):
            acc = 0.0
            for d in range(m):
                acc += SI[c, d] * PHt_T[d, r]
            K_T[c, r] = acc
    for c in range(m):
        yc = y[c]
        for r in range(n):
            x[r] += K_T[c, r] * yc
    # (whole rows: a triangle's ragged rows measured 2-3x slower than the symmetrisation they save)
    for r in range(n):
        for c in range(m):
            k = K_T[c, r]
            for j in range(n):
                P[r, j] -= k * PHt_T[c, j]
    for r in range(n):
        for j in range(r + 1, n):
            v = 0.5 * (P[r, j] + P[j, r])
            P[r, j] = v
            P[j, r] = v
    _outputs(x, C, n_blocks, nb0, dynamic, bias)
    nis = 0.0
    for c in range(m):
        for d in range(m):
            nis += y[c] * SI[c, d] * y[d]
    return nis


def _outputs(x, C, n_blocks, nb0, dynamic, bias) -> None:
    """dynamic = C q (the carried modes' positions), bias = the biases' states."""
    m = dynamic.shape[0]
    for c in range(m):
        acc = 0.0
        for a in range(n_blocks):
            acc += C[c, a] * x[2 * a]
        dynamic[c] = acc
    for c in range(bias.shape[0]):
        bias[c] = x[2 * nb0 + c]


_COMPILED_STEP: list = []


def _compiled_step():
    """:func:`block_step` compiled by numba (kernels' policy: None when the JIT is off), once per
    process, and called once with the filter's argument types so that no cycle pays for compilation."""
    from controller.mechanics import kernels

    if kernels.jit_off_reason() is not None:
        return None
    if not _COMPILED_STEP:
        import numba
        from numba.extending import register_jitable

        for helper in (_rows_by_F, _outputs):
            register_jitable(helper)  # (returns it unchanged: Python callers keep the plain function)
        fn = numba.njit(cache=True, fastmath=False, nogil=True)(block_step)
        n, m = 6, 2
        e, v = np.eye(n), np.zeros(n)
        fn(v.copy(), e.copy(), e, e, np.ones((m, n)), np.eye(m), np.zeros((n, 3)), np.zeros(3), True,
           np.zeros(m), 1, 2, np.zeros(m), np.zeros((m, m)), np.zeros((m, m)), np.zeros((m, n)),
           np.zeros((m, n)), np.zeros((n, n)), np.zeros((m, 2)), np.zeros(m), np.zeros(m), np.zeros(m))
        _COMPILED_STEP.append(fn)
    return _COMPILED_STEP[0]


@dataclass
class PreparedModes:
    """A set of modes made ready for :meth:`TensionModeFilter.apply_modes` (:meth:`~TensionModeFilter.prepare_modes`):
    ``k`` modes carried, ``T`` the state's projection from the modes carried when it was prepared
    (``old_shapes``), the modes' blocks of the transition ``F``, the process noise ``Q``, the towers'
    tension per unit coordinate ``C`` (N), their frequencies (Hz), a new mode's prior variance ``var0``,
    the input's modal gains and its matrix ``B``, the shapes, and the pose they were built at (m {A})."""

    k: int
    T: np.ndarray
    F: np.ndarray
    Q: np.ndarray
    C: np.ndarray
    frequencies_hz: np.ndarray
    var0: np.ndarray
    input_gain: np.ndarray
    B: np.ndarray
    shapes: np.ndarray
    old_shapes: np.ndarray | None
    pose_m: np.ndarray


class TensionModeFilter:
    """The tower tensions' modal part and each load cell's bias, in one filterpy KalmanFilter (stepped by
    the compiled :func:`block_step` unless ``compiled`` is False or the JIT is off).

    ``n_cables`` load cells, at most ``k_max`` modes, cycle ``dt`` (s). State x = [q_1, dq_1, ...,
    q_k_max, dq_k_max, b_1, ..., b_n] (kg^0.5 m, kg^0.5 m/s, N). After :meth:`set_modes`, each
    :meth:`step` takes z = T_measured - T_static (N) and fills ``dynamic_N`` (C q after the update: the
    tensions' ringing part, N), ``predicted_N`` (C q + b before it: what the filter expected, N),
    ``bias_N`` and ``innovation_N`` (z - predicted_N), in place."""

    def __init__(self, n_cables: int, k_max: int, dt: float, params: TensionModeParams | None = None,
                 compiled: bool = True) -> None:
        self.params = p = params or TensionModeParams()
        self.n = int(n_cables)
        self.k_max = int(k_max)
        self.dt = float(dt)
        nx = 2 * self.k_max + self.n
        kf = KalmanFilter(dim_x=nx, dim_z=self.n)
        kf.F = np.eye(nx)
        kf.H = np.zeros((self.n, nx))
        kf.H[:, 2 * self.k_max:] = np.eye(self.n)
        kf.Q = np.zeros((nx, nx))
        kf.Q[2 * self.k_max:, 2 * self.k_max:] = np.eye(self.n) * (p.bias_rate ** 2 * self.dt)
        kf.R = np.eye(self.n) * p.sigma_N ** 2
        kf.P = np.zeros((nx, nx))
        kf.P[2 * self.k_max:, 2 * self.k_max:] = np.eye(self.n) * 100.0 ** 2
        self.kf = kf
        self._C = np.zeros((self.n, self.k_max))     # tower tension per unit of each carried mode, N
        self.frequencies_hz = np.full(self.k_max, np.nan)
        self.k = 0                                     # modes carried now
        self._shapes = None                            # (dof x k) shapes of the carried modes
        self.pose_m = np.full(3, np.nan)               # the pose the carried modes were built at, m {A}
        self.input_gain = np.zeros((self.k_max, 3))    # G = Phi^T M S: modal force per m/s^2, kg^0.5
        kf.B = np.zeros((nx, 3))
        self._u = np.zeros((3, 1))
        self.dynamic_N = np.zeros(self.n)
        self.predicted_N = np.zeros(self.n)
        self.bias_N = np.zeros(self.n)
        self.innovation_N = np.zeros(self.n)
        self.nis = math.nan
        self._z = np.zeros((self.n, 1))
        # The cycle's step: the compiled block-diagonal one (filterpy's matrices, in place), or, with
        # the JIT off or ``compiled=False``, filterpy's own predict and update.
        self._step_fn = _compiled_step() if compiled else None
        m = self.n
        self._y = np.zeros(m)
        self._S = np.zeros((m, m))
        self._SI = np.zeros((m, m))
        self._PHt_T = np.zeros((m, nx))
        self._K_T = np.zeros((m, nx))
        self._T1 = np.zeros((nx, nx))
        self._u1 = np.zeros(3)
        self._z1 = np.zeros(m)

    def set_modes(self, modes: ChainModes) -> int:
        """Carry ``modes`` (the chain at the platform's present pose) from now on; the state of a ring in
        progress is projected onto them. Returns the number of modes carried. Not for the cycle's path
        (16-48 ms with 40 modes on the development VM: the projection and the exponentials):
        :meth:`prepare_modes` (anywhere, e.g. a helper thread) then :meth:`apply_modes` (the cycle)."""
        return self.apply_modes(self.prepare_modes(modes))

    def prepare_modes(self, modes: ChainModes) -> "PreparedModes":
        """Everything :meth:`set_modes` computes from ``modes`` and the shapes carried now, without
        touching the filter's state: safe on another thread while the cycle steps the filter, as long
        as no other set of modes is applied meanwhile (then :meth:`apply_modes` refuses it)."""
        p = self.params
        sel = select_modes(modes, self.k_max, p.f_max_hz, p.min_share)
        k = int(sel.size)
        K = self.k_max
        nx = 2 * K + self.n
        shapes = modes.shapes[:, sel]
        Mdiag = np.diag(modes.mass_matrix) if modes.mass_matrix.ndim == 2 else modes.mass_matrix
        # The old modal state carried over: q_new = Phi_new^T M Phi_old q_old (the same dof layout: the
        # same robot and segments), for positions and velocities alike.
        T = np.zeros((nx, nx))
        T[2 * K:, 2 * K:] = np.eye(self.n)
        if self._shapes is not None and self._shapes.shape[0] == shapes.shape[0]:
            proj = shapes.T @ (Mdiag[:, None] * self._shapes)        # k_new x k_old
            for a in range(k):
                for b in range(self.k):
                    T[2 * a, 2 * b] = T[2 * a + 1, 2 * b + 1] = proj[a, b]
        F = np.zeros((2 * K, 2 * K))
        Q = np.zeros((2 * K, 2 * K))
        C = np.zeros((self.n, K))
        freqs = np.full(K, np.nan)
        var0 = np.zeros(K)
        for a, j in enumerate(sel):
            om = 2.0 * math.pi * float(modes.frequencies_hz[j])
            Phi, Qj = _oscillator(om, p.zeta, p.modal_force, self.dt)
            F[2 * a:2 * a + 2, 2 * a:2 * a + 2] = Phi
            Q[2 * a:2 * a + 2, 2 * a:2 * a + 2] = Qj
            # a newly carried mode starts from its stationary variance's order: its forcing over ~1/(2 zeta omega)
            var0[a] = p.modal_force ** 2 / (4.0 * p.zeta * om ** 3)
            C[:, a] = modes.tower_tension_N[:, j]
            freqs[a] = modes.frequencies_hz[j]
        # The quasi-static configuration's share of a unit platform motion: each rope's internal node k
        # of N (tower 0) at k / N of it, the platform at all of it (a taut rope's straight-line share;
        # the sag's change of shape along a path is second order here).
        S = np.zeros((shapes.shape[0], 3))
        nseg = (shapes.shape[0] - 3) // (3 * len(modes.cables)) + 1 if modes.cables else 1
        for c in range(len(modes.cables)):
            base = 3 * (nseg - 1) * c
            for node in range(1, nseg):
                S[base + 3 * (node - 1):base + 3 * node] = np.eye(3) * (node / nseg)
        S[-3:] = np.eye(3)
        G = np.zeros((K, 3))
        G[:k] = shapes.T @ (Mdiag[:, None] * S)
        B = np.zeros((nx, 3))
        dt = self.dt
        for a in range(k):
            B[2 * a] = -0.5 * dt * dt * G[a]
            B[2 * a + 1] = -dt * G[a]
        return PreparedModes(k=k, T=T, F=F, Q=Q, C=C, frequencies_hz=freqs, var0=var0, input_gain=G, B=B,
                             shapes=shapes, old_shapes=self._shapes, pose_m=np.array(modes.pose_m, dtype=float))

    def apply_modes(self, pm: "PreparedModes") -> int:
        """Carry the modes :meth:`prepare_modes` made ready: the state projected onto them (T x, T P T^T:
        O(states^3), ~0.1-0.3 ms at 84 states), the transition, noise, measurement and input matrices
        written in place. Returns the number of modes carried. Refuses (ValueError) a set prepared
        against shapes other than the ones carried now (another set was applied in between)."""
        if pm.old_shapes is not self._shapes:
            raise ValueError("these modes were prepared against another set of carried modes")
        K = self.k_max
        k = pm.k
        kf = self.kf
        kf.x = pm.T @ kf.x
        kf.P = pm.T @ kf.P @ pm.T.T
        kf.F[:2 * K, :2 * K] = pm.F
        kf.Q[:2 * K, :2 * K] = pm.Q
        P = kf.P
        for a in range(k):
            if P[2 * a, 2 * a] == 0.0:
                om = 2.0 * math.pi * float(pm.frequencies_hz[a])
                P[2 * a, 2 * a] = pm.var0[a]
                P[2 * a + 1, 2 * a + 1] = pm.var0[a] * om * om
        H = kf.H
        H[:, :2 * K] = 0.0
        H[:, 0:2 * K:2] = pm.C
        self._C[:] = pm.C
        self.frequencies_hz[:] = pm.frequencies_hz
        self.input_gain[:] = pm.input_gain
        kf.B[:] = pm.B
        self.k = k
        self._shapes = pm.shapes
        self.pose_m = pm.pose_m
        return k

    def step(self, residual_N, accel=None) -> None:
        """One cycle: predict over dt (with ``accel``, the static pose's acceleration, m/s^2 {A}, as the
        modes' input; None: none), then update with ``residual_N`` = T_measured - T_static (N, per
        cable; a NaN entry (a load cell out) skips the update, the prediction stands)."""
        kf = self.kf
        if self._step_fn is not None:
            u = self._u1
            use_u = accel is not None
            if use_u:
                u[0], u[1], u[2] = accel[0], accel[1], accel[2]
            z = self._z1
            z[:] = residual_N
            self.nis = self._step_fn(kf.x.reshape(-1), kf.P, kf.F, kf.Q, kf.H, kf.R, kf.B, u, use_u, z, self.k,
                                     self.k_max, self.innovation_N, self._S, self._SI, self._PHt_T, self._K_T,
                                     self._T1, self._C, self.predicted_N, self.dynamic_N, self.bias_N)
            return
        if accel is None:
            kf.predict()
        else:
            u = self._u
            u[0, 0], u[1, 0], u[2, 0] = accel[0], accel[1], accel[2]
            kf.predict(u=u)
        self.predicted_N[:] = (kf.H @ kf.x)[:, 0]
        z = self._z
        z[:, 0] = residual_N
        if not np.all(np.isfinite(z)):
            self.innovation_N[:] = np.nan
            self.nis = math.nan
        else:
            kf.update(z)
            self.innovation_N[:] = kf.y[:, 0]
            self.nis = float(kf.y[:, 0] @ kf.SI @ kf.y[:, 0])
        K2 = 2 * self.k_max
        self.dynamic_N[:] = self._C @ kf.x[0:K2:2, 0]
        self.bias_N[:] = kf.x[K2:, 0]

    def release_bias(self, direction_N, sigma: float) -> None:
        """The biases' covariance raised along ``direction_N`` (N per unit, per cable) by ``sigma``^2
        (units^2): a change the random walk would take long to follow (a payload put aboard is one
        direction, dT/dm, of many newtons at once) is then taken up by the next updates. In place."""
        K2 = 2 * self.k_max
        P = self.kf.P
        d = direction_N
        s2 = float(sigma) * float(sigma)
        for i in range(self.n):
            for j in range(self.n):
                P[K2 + i, K2 + j] += s2 * d[i] * d[j]

    def forecast(self, steps: int, accels=None) -> np.ndarray:
        """C q + b after ``steps`` more cycles with no measurement (N, per cable), with ``accels``
        (steps x 3, m/s^2) the static pose's accelerations over them (None: none): what the filter
        expects of the tensions' departure from the static equilibrium then (for judging the model)."""
        x = self.kf.x.copy()
        F, B = self.kf.F, self.kf.B
        for h in range(int(steps)):
            x = F @ x
            if accels is not None:
                x += B @ np.asarray(accels[h], dtype=float).reshape(3, 1)
        return (self.kf.H @ x)[:, 0]
