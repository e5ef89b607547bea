"""Timing harness of ``cablebot bench``: warm-up, repetitions, gc frozen, p50/p99 from perf_counter_ns.

A measurement is :func:`time_call` of a zero-argument callable that returns the iteration count of
the call it timed (or ``None`` when the call has no iterations). The harness

- runs ``warmup`` untimed calls first (caches, lazy imports, branch predictors, piqp set-up);
- then ``gc.collect(); gc.freeze(); gc.disable()`` so that no collection lands inside a timed call,
  and restores the collector afterwards whatever happens;
- times each call alone with ``time.perf_counter_ns`` (so p99 is a per-call figure, not a batch mean),
  repeating until both ``min_reps`` calls and ``min_time_s`` of timed calls are reached, or
  ``max_reps`` calls;
- reports the median and the 99th percentile in microseconds and the iteration counts' mean and max.

The machine is shared and noisy: medians and ratios of medians measured in the same run are the
figures to quote; tails on a VM say more about the hypervisor than about the code.
"""

from __future__ import annotations

import gc
import math
import os
import platform
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import numpy as np

# Repetition profiles: (warmup, min_reps, max_reps, min_time_s). "quick" is for tests and CI smoke runs.
PROFILES: dict[str, tuple[int, int, int, float]] = {
    "full": (200, 2000, 20000, 0.5),
    "quick": (10, 50, 200, 0.02),
}


@dataclass(frozen=True)
class Timing:
    """One solver's figures: per-call times in microseconds, iteration counts per call."""

    name: str
    p50_us: float
    p99_us: float
    reps: int
    iterations_mean: float | None
    iterations_max: int | None

    def as_json(self) -> dict[str, float | int | None]:
        return {
            "p50_us": round(self.p50_us, 3),
            "p99_us": round(self.p99_us, 3),
            "iterations_mean": None if self.iterations_mean is None else round(self.iterations_mean, 3),
            "iterations_max": self.iterations_max,
            "reps": self.reps,
        }


@contextmanager
def gc_frozen() -> Iterator[None]:
    """Collect, freeze the surviving objects into the permanent generation and disable the collector;
    restore both on exit."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


def percentiles_us(samples_ns: np.ndarray) -> tuple[float, float]:
    """(p50, p99) of nanosecond samples, in microseconds."""
    p50, p99 = np.percentile(samples_ns, [50.0, 99.0])
    return float(p50) / 1e3, float(p99) / 1e3


def time_call(
    name: str,
    fn: Callable[[], int | Sequence[int] | None],
    profile: str = "full",
    *,
    warmup: int | None = None,
    min_reps: int | None = None,
    max_reps: int | None = None,
    min_time_s: float | None = None,
) -> Timing:
    """Time ``fn`` call by call (see module doc). ``fn`` returns its iteration count: an int, a
    sequence of ints (one per cable: mean and max are over all of them), or None."""
    w, lo, hi, tmin = PROFILES[profile]
    w = w if warmup is None else warmup
    lo = lo if min_reps is None else min_reps
    hi = hi if max_reps is None else max_reps
    tmin = tmin if min_time_s is None else min_time_s
    hi = max(hi, lo)
    for _ in range(w):
        fn()
    samples = np.empty(hi, dtype=np.int64)
    iters: list[int] = []
    clock = time.perf_counter_ns
    budget_ns = int(tmin * 1e9)
    n = 0
    spent = 0
    with gc_frozen():
        while n < hi and (n < lo or spent < budget_ns):
            t0 = clock()
            it = fn()
            t1 = clock()
            samples[n] = t1 - t0
            spent += t1 - t0
            n += 1
            if it is not None:
                if isinstance(it, (int, np.integer)):
                    iters.append(int(it))
                else:
                    iters.extend(int(v) for v in it)
    p50, p99 = percentiles_us(samples[:n])
    if iters:
        return Timing(name, p50, p99, n, float(np.mean(iters)), int(max(iters)))
    return Timing(name, p50, p99, n, None, None)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_description() -> dict[str, str | int]:
    """A short description of where the figures were measured."""
    import numpy
    import scipy

    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 0
    try:
        import piqp

        piqp_version = getattr(piqp, "__version__", "?")
    except ImportError:
        piqp_version = "absent"
    desc = {
        "cpu": _cpu_model(),
        "cores": cores,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "piqp": piqp_version,
        "os": f"{platform.system()} {platform.release()}",
    }
    desc["summary"] = (
        f"{desc['cpu']}, {cores} cores, Python {desc['python']}, numpy {desc['numpy']}, "
        f"scipy {desc['scipy']}, piqp {piqp_version}"
    )
    return desc


# --- the trajectory the warm-start figures are measured along ---------------------------------------


def sample_path(poses: Sequence[Sequence[float]], speed_m_s: float = 0.5, dt_s: float = 1e-3) -> np.ndarray:
    """Poses (k x 3, m) of a piecewise-linear path through ``poses`` travelled at a constant speed,
    sampled every ``dt_s``: what a 1 kHz controller's IPK is asked for along the thesis trajectory."""
    pts = np.asarray(poses, dtype=float)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s_knots[-1])
    n = int(math.floor(total / (speed_m_s * dt_s))) + 1
    s = np.minimum(np.arange(n) * speed_m_s * dt_s, total)
    return np.column_stack([np.interp(s, s_knots, pts[:, k]) for k in range(3)])


# --- the suite of `cablebot bench` -------------------------------------------------------------------

# Repetitions of the SciPy baseline (about 1-3 ms a call): enough for a stable median.
_BASELINE_REPS = {"full": (20, 400, 400, 0.0), "quick": (2, 20, 20, 0.0)}
# Inextensible / elastic: the elastic figures use the robot's EA, or a 20 mm steel rope's if it has none.
_DEFAULT_EA_N = 2.0e7


def _kalman_cv(dt: float):
    """The estimator's filter shape: filterpy KalmanFilter, constant velocity in x, y, z (6 states,
    3 position measurements from the FPK)."""
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=6, dim_z=3)
    f = np.eye(6)
    f[0:3, 3:6] = dt * np.eye(3)
    kf.F = f
    h = np.zeros((3, 6))
    h[0:3, 0:3] = np.eye(3)
    kf.H = h
    q = 1.0  # m/s^2 white acceleration
    g = np.vstack([0.5 * dt * dt * np.eye(3), dt * np.eye(3)])
    kf.Q = g @ g.T * q * q
    kf.R = np.eye(3) * 1e-6
    kf.P = np.eye(6) * 1e-2
    return kf


def run_bench(robot, quick: bool = False, speed_m_s: float = 0.5, rate_hz: float = 1000.0) -> dict:
    """All figures of ``cablebot bench`` in one process and one run, as the JSON of cli.md.

    ``quick`` shortens the repetitions (for tests); the 1 kHz trajectory pass is always complete,
    since ``ipk_warm_iterations`` is defined over it.
    """
    from .allocation import ExactAllocator, LPAllocator, PIAllocator, QPAllocator
    from .baseline_scipy import GUESS_STRAIGHT_FORCE, GUESS_THESIS_CODE, ThesisParams, thesis_ipk
    from .fpk import make_fpk
    from .ipk import make_ipk
    from .model import RobotModel
    from .straight import wrench_matrix
    from .trajectories_data import THESIS_POSES_M

    profile = "quick" if quick else "full"
    dt = 1.0 / rate_hz
    path = sample_path(THESIS_POSES_M, speed_m_s, dt)
    npath = len(path)
    model = RobotModel.from_description(robot)
    ea = model.EA if math.isfinite(model.EA) else _DEFAULT_EA_N
    models = {"inextensible": model.replace(EA=math.inf), "elastic": model.replace(EA=ea)}
    solvers: dict[str, Timing] = {}

    def cycling(fn_at):
        """A zero-argument callable calling fn_at(k) for k = 0, 1, ... along the path (wrapping)."""
        state = [0]

        def call():
            k = state[0]
            state[0] = k + 1 if k + 1 < npath else 0
            return fn_at(k)

        return call

    # Straight-line IPK and the thesis method on this project's Newton.
    for name, method, alloc in (("ipk_straight", "straight", "lp"), ("ipk_thesis_newton", "thesis", "lp")):
        ipk = make_ipk(model, method=method, allocator=alloc)
        solvers[name] = time_call(name, cycling(lambda k, ipk=ipk: ipk.solve(path[k]).iterations), profile)

    # Consistent IPK, cold (no warm start) and warm (from the previous 1 kHz sample), both models.
    warm_iters: dict[str, np.ndarray] = {}
    lengths_along: dict[str, np.ndarray] = {}
    for kind, m in models.items():
        ipk = make_ipk(m, method="consistent", allocator="qp")
        solvers[f"ipk_consistent_cold_{kind}"] = time_call(
            f"ipk_consistent_cold_{kind}", cycling(lambda k, ipk=ipk: ipk.solve(path[k]).iterations), profile)
        # Warm: one complete pass along the 1 kHz path, every call timed (the iteration figure is
        # over the whole pass); the first sample is solved cold to start the chain.
        prev = [ipk.solve(path[0])]
        its = np.zeros((npath, m.n), dtype=np.int64)
        lens = np.zeros((npath, m.n))
        lens[0] = prev[0].lengths_m

        def warm_at(k, ipk=ipk, prev=prev, its=its, lens=lens):
            r = ipk.solve(path[k], warm=prev[0])
            prev[0] = r
            its[k] = r.iterations
            lens[k] = r.lengths_m
            return r.iterations

        state = [1]

        def warm_call(warm_at=warm_at, state=state):
            k = state[0]
            state[0] = k + 1
            return warm_at(k)

        w_prof = dict(warmup=0, min_reps=npath - 1, max_reps=npath - 1, min_time_s=0.0)
        solvers[f"ipk_consistent_warm_{kind}"] = time_call(f"ipk_consistent_warm_{kind}", warm_call, **w_prof)
        warm_iters[kind] = its[1:]
        lengths_along[kind] = lens

    # Allocators on the straight-line wrench matrices along the path (the allocation step's shape).
    b = np.array(model.wrench_target, dtype=float)
    lb = np.full(model.n, model.Tmin)
    ub = np.full(model.n, model.Tmax)
    a_path = [wrench_matrix(model, path[k]) for k in range(0, npath, max(1, npath // 500))]
    na = len(a_path)
    for name, alloc in (("alloc_qp_piqp", QPAllocator(model.n, 3)), ("alloc_exact", ExactAllocator(model.n, 3)),
                        ("alloc_lp", LPAllocator(model.n, 3)), ("alloc_pi", PIAllocator(model.n, 3))):
        st = [0]

        def call(alloc=alloc, st=st):
            k = st[0]
            st[0] = k + 1 if k + 1 < na else 0
            return alloc.solve(a_path[k], b, lb, ub).iterations

        solvers[name] = time_call(name, call, profile)

    # Consistent FPK, warm-started from the previous sample, on the elastic IPK's lengths.
    fpk = make_fpk(models["elastic"], method="consistent")
    lens = lengths_along["elastic"]
    fprev = [fpk.solve(lens[0])]

    def fpk_at(k):
        r = fpk.solve(lens[k], warm=fprev[0])
        fprev[0] = r
        return r.iterations

    solvers["fpk_consistent_warm"] = time_call("fpk_consistent_warm", cycling(lambda k: fpk_at(max(k, 1))), profile)

    # The Kalman filter step (predict + update on a position measurement).
    kf = _kalman_cv(dt)
    kf.x[:3, 0] = path[0]

    def kf_at(k):
        kf.predict()
        kf.update(path[k])
        return None

    solvers["kalman_step"] = time_call("kalman_step", cycling(kf_at), profile)

    # One whole cycle's compute.
    solvers["cycle_compute"] = _time_cycle(robot, models["elastic"], path, lens, dt, profile)

    # The SciPy thesis method (fsolve per cable + linprog) from both initial guesses, at the 25
    # trajectory poses' 1 kHz samples taken evenly along the path.
    params = ThesisParams.from_robot(robot)
    base_poses = path[:: max(1, npath // 400)]
    nb = len(base_poses)
    w, lo, hi, t = _BASELINE_REPS[profile]
    for name, guess in (("scipy_thesis", GUESS_STRAIGHT_FORCE), ("scipy_thesis_code_guess", GUESS_THESIS_CODE)):
        st = [0]

        def call(guess=guess, st=st):
            k = st[0]
            st[0] = k + 1 if k + 1 < nb else 0
            return thesis_ipk(params, base_poses[k], guess=guess).nfev

        solvers[name] = time_call(name, call, warmup=w, min_reps=lo, max_reps=hi, min_time_s=t)

    wi = warm_iters["elastic"]
    base = solvers["scipy_thesis"].p50_us
    warm = solvers["ipk_consistent_warm_elastic"].p50_us
    out = {
        "solvers": {k: v.as_json() for k, v in solvers.items()},
        "cycle_compute_us": {"p50": round(solvers["cycle_compute"].p50_us, 3),
                             "p99": round(solvers["cycle_compute"].p99_us, 3)},
        "ipk_warm_iterations": {"mean": round(float(wi.mean()), 4), "max": int(wi.max())},
        "speedup_vs_scipy_thesis": round(base / warm, 2),
        "machine": machine_description()["summary"],
        # Additions beyond cli.md's keys (cli.md: add freely).
        "ipk_warm_iterations_inextensible": {"mean": round(float(warm_iters["inextensible"].mean()), 4),
                                             "max": int(warm_iters["inextensible"].max())},
        "speedup_vs_scipy_thesis_code_guess": round(solvers["scipy_thesis_code_guess"].p50_us / warm, 2),
        "machine_detail": machine_description(),
        "trajectory": {"poses": len(THESIS_POSES_M), "speed_m_s": speed_m_s, "rate_hz": rate_hz, "samples": npath},
        "elastic_EA_N": ea,
        "profile": profile,
        "notes": [
            "times per call in microseconds (time.perf_counter_ns), gc collected, frozen and disabled while timing",
            "speedup = p50(scipy_thesis) / p50(ipk_consistent_warm_elastic), both measured in this run; "
            "the warm consistent IPK includes its tension allocation",
            "scipy_thesis iterations are MINPACK function evaluations per cable (fsolve reports no iteration count)",
            "scipy_thesis starts fsolve from (T x_end/Le, T z_end/Le, Le), which reproduces the thesis' values; "
            "scipy_thesis_code_guess from the thesis code's (10, -10, Le), which can land on a wrong branch",
        ],
    }
    return out


def _time_cycle(robot, model, path: np.ndarray, lengths: np.ndarray, dt: float, profile: str) -> Timing:
    """One whole cycle's compute along the 1 kHz path: the controller loop's own per-cycle function
    when it exists, otherwise the same stages composed here (FPK warm from the measured lengths,
    Kalman step, then the warm consistent IPK with its allocation at the next desired pose)."""
    from .fpk import make_fpk
    from .ipk import make_ipk

    npath = len(path)
    fpk = make_fpk(model, method="consistent")
    ipk = make_ipk(model, method="consistent", allocator="qp")
    kf = _kalman_cv(dt)
    kf.x[:3, 0] = path[0]
    st = {"k": 1, "f": fpk.solve(lengths[0]), "i": ipk.solve(path[1])}

    def cycle():
        k = st["k"]
        st["k"] = k + 1 if k + 2 < npath else 1
        f = fpk.solve(lengths[k], warm=st["f"])
        st["f"] = f
        kf.predict()
        kf.update(f.pose_m)
        r = ipk.solve(path[k + 1], warm=st["i"])
        st["i"] = r
        return r.iterations

    return time_call("cycle_compute", cycle, profile)
