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

from protocol.errors import InputError

# Repetition profiles: (warmup, min_reps, max_reps, min_time_s). "quick" is for tests and CI smoke runs.
PROFILES: dict[str, tuple[int, int, int, float]] = {
    "full": (100, 300, 20000, 0.5),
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


def time_interleaved(
    calls: dict[str, Callable[[], int | Sequence[int] | None]],
    reps_per_round: dict[str, int],
    rounds: int,
    warmup: int = 2,
) -> dict[str, Timing]:
    """Time several callables in alternating blocks (round 1: a x reps_a, b x reps_b; round 2: ...),
    so that a change of the shared machine's load hits all of them alike: the fair way to measure a
    ratio of medians. Same per-call timing, gc discipline and statistics as :func:`time_call`."""
    for name, fn in calls.items():
        for _ in range(warmup):
            fn()
    samples = {k: [] for k in calls}
    iters: dict[str, list[int]] = {k: [] for k in calls}
    clock = time.perf_counter_ns
    with gc_frozen():
        for _ in range(rounds):
            for name, fn in calls.items():
                out = samples[name]
                its = iters[name]
                for _ in range(reps_per_round[name]):
                    t0 = clock()
                    it = fn()
                    t1 = clock()
                    out.append(t1 - t0)
                    if it is not None:
                        if isinstance(it, (int, np.integer)):
                            its.append(int(it))
                        else:
                            its.extend(int(v) for v in it)
    result = {}
    for name in calls:
        p50, p99 = percentiles_us(np.asarray(samples[name], dtype=np.int64))
        its = iters[name]
        result[name] = Timing(name, p50, p99, len(samples[name]), float(np.mean(its)) if its else None,
                              int(max(its)) if its else None)
    return result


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

# Inextensible / elastic: the elastic figures use the robot's EA, or a 20 mm steel rope's if it has none.
_DEFAULT_EA_N = 2.0e7


def _kalman(dt: float, pose0):
    """The estimator's Kalman filter: controller.loop.estimator.PoseEstimator's filterpy KalmanFilter
    (constant velocity in x, y, z: 6 states, 3 position measurements from the FPK)."""
    from controller.loop.estimator import PoseEstimator

    return PoseEstimator(None, dt, pose0).kf


def run_bench(robot, quick: bool = False, speed_m_s: float = 0.5, rate_hz: float = 1000.0,
              max_samples: int | None = None, progress: Callable[[str], None] | None = None) -> dict:
    """All figures of ``cablebot bench`` in one process and one run, as the JSON of cli.md.

    ``quick`` shortens the repetitions; the 1 kHz trajectory pass stays complete (``ipk_warm_iterations``
    is defined over it) unless ``max_samples`` cuts the path to its first samples (smoke tests).
    ``progress(name)`` is called as each measurement starts (the command's progress line), never
    inside a timed call.
    """
    from controller.mechanics.allocation import ExactAllocator, LPAllocator, PIAllocator, QPAllocator
    from controller.offline.baseline_scipy import GUESS_STRAIGHT_FORCE, GUESS_THESIS_CODE, ThesisParams, thesis_ipk
    from controller.mechanics.fpk import make_fpk
    from controller.mechanics.ipk import make_ipk
    from controller.mechanics.model import RobotModel
    from controller.mechanics.straight import wrench_matrix
    from controller.loop.trajectories_data import THESIS_POSES_M

    profile = "quick" if quick else "full"
    dt = 1.0 / rate_hz
    path = sample_path(THESIS_POSES_M, speed_m_s, dt)
    if max_samples is not None:
        if max_samples < 3:
            raise InputError(f"--samples {max_samples}: at least 3 samples of the trajectory are needed")
        path = path[:max_samples]
    npath = len(path)
    model = RobotModel.from_description(robot)
    ea = model.EA if math.isfinite(model.EA) else _DEFAULT_EA_N
    models = {"inextensible": model.replace(EA=math.inf), "elastic": model.replace(EA=ea)}
    solvers: dict[str, Timing] = {}
    starting = progress if progress is not None else (lambda _name: None)

    def cycling(fn_at):
        """A zero-argument callable calling fn_at(k) for k = 0, 1, ... along the path (wrapping)."""
        state = [0]

        def call():
            k = state[0]
            state[0] = k + 1 if k + 1 < npath else 0
            return fn_at(k)

        return call

    # Straight-line IPK and the thesis method on this project's Newton.
    # (The thesis method uses its LP, as the thesis did; the straight line the loop's QP.)
    # "ipk_straight" is the straight-line IPK proper, the chords (StraightIPK.lengths: one compiled
    # call, the simplest thing the loop can call, a gauge of the overhead of a call); with its
    # tension allocation (the loop's piqp QP on the straight-line wrench matrix) it is
    # "ipk_straight_with_allocation".
    straight = make_ipk(model, method="straight", allocator="qp")
    starting("ipk_straight")
    def chords_at(k: int) -> int:
        straight.lengths(path[k])
        return 0  # (a closed form: no iterations)

    solvers["ipk_straight"] = time_call("ipk_straight", cycling(chords_at), profile)
    for name, method, alloc in (("ipk_straight_with_allocation", "straight", "qp"), ("ipk_thesis_newton", "thesis", "lp")):
        ipk = make_ipk(model, method=method, allocator=alloc)
        starting(name)
        solvers[name] = time_call(name, cycling(lambda k, ipk=ipk: ipk.solve(path[k]).iterations), profile)

    # Consistent IPK, cold (no warm start), and warm along the 1 kHz path in three forms:
    # "warm" = solve(pose, warm=previous result), allocate + finish repeated to the solver's
    # tolerance (1e-7 N); "loop_warm" = what the controller loop runs (its allocator, the fused step, a
    # second or third round only while the residual exceeds the loop's CycleConfig tolerances); "step_warm" = exactly one
    # allocate + finish (the equilibrium residual it leaves is recorded).
    warm_iters: dict[str, np.ndarray] = {}
    warm_resid: dict[str, float] = {}
    lengths_along: dict[str, np.ndarray] = {}
    for kind, m in models.items():
        ipk = make_ipk(m, method="consistent", allocator="qp")
        starting(f"ipk_consistent_cold_{kind}")
        solvers[f"ipk_consistent_cold_{kind}"] = time_call(
            f"ipk_consistent_cold_{kind}", cycling(lambda k, ipk=ipk: ipk.solve(path[k]).iterations), profile)
        # (The inextensible model: the loop's form only, to keep the whole run short.)
        for form in ("warm", "loop_warm", "step_warm") if kind == "elastic" else ("loop_warm",):
            name = f"ipk_consistent_{form}_{kind}"
            starting(name)
            t, its, lens, resid = _warm_pass(loop_consistent_ipk(m) if form == "loop_warm" else ipk, path, form)
            solvers[name] = t
            warm_iters[name] = its
            warm_resid[name] = resid
            if form == "loop_warm":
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

        starting(name)
        solvers[name] = time_call(name, call, profile)

    # Consistent FPK, warm-started from the previous sample, on the elastic loop IPK's lengths: from
    # the lengths alone, and from lengths + tower tensions (least squares, as the estimator uses it).
    fpk = make_fpk(models["elastic"], method="consistent")
    lens, tens = lengths_along["elastic"]
    for name, with_t in (("fpk_consistent_warm", False), ("fpk_consistent_warm_with_tensions", True)):
        fprev = [fpk.solve(lens[0], tensions=tens[0] if with_t else None)]

        def fpk_at(k, fprev=fprev, with_t=with_t):
            k = max(k, 1)
            r = fpk.solve(lens[k], tensions=tens[k] if with_t else None, warm=fprev[0])
            fprev[0] = r
            return r.iterations

        starting(name)
        solvers[name] = time_call(name, cycling(fpk_at), profile)

    # The Kalman filter step (predict + update on a position measurement).
    kf = _kalman(dt, path[0])

    def kf_at(k):
        # As the estimator's update: predict, update on the FPK's position, symmetrise P.
        kf.predict()
        kf.update(path[k])
        p = kf.P
        kf.P = 0.5 * (p + p.T)
        return None

    starting("kalman_step")
    solvers["kalman_step"] = time_call("kalman_step", cycling(kf_at), profile)

    # One whole cycle's compute (the controller loop's own timing function, at 1 kHz).
    starting("cycle_compute")
    solvers["cycle_compute"], cycle_info = _time_cycle(robot, dt, profile)

    # The floor: each stage's compiled code alone, in this run (how close the loop is to its mathematics).
    starting("stage_floors")
    floors = stage_floors(model, path, profile)

    # The speed-up, measured side by side: the SciPy thesis method (fsolve per cable + linprog, from
    # both initial guesses) and the warm consistent IPK (one allocate + finish per cycle, and the
    # converged solve()), in alternating blocks so that the shared machine's load hits all alike.
    # The IPK walks the 1 kHz path back and forth (warm from the previous sample); the baseline
    # visits 400 samples evenly spread along the same path.
    params = ThesisParams.from_robot(robot)
    base_poses = path[:: max(1, npath // 400)]
    nb = len(base_poses)
    ipk_step = loop_consistent_ipk(models["elastic"])
    ipk_full = make_ipk(models["elastic"], method="consistent", allocator="qp")
    ipk_exact = make_ipk(models["elastic"], method="consistent", allocator="exact")
    walk = {"k": 0, "dir": 1, "step": ipk_step.solve(path[0]), "full": ipk_full.solve(path[0]),
            "exact": ipk_exact.solve(path[0])}

    def advance() -> int:
        k = walk["k"] + walk["dir"]
        if not 0 <= k < npath:
            walk["dir"] = -walk["dir"]
            k = walk["k"] + walk["dir"]
        walk["k"] = k
        return k

    cap, tol, stol = loop_rounds()

    def ipk_step_call():
        k = advance()
        r = loop_ipk(ipk_step, path[k], walk["step"], cap, tol, stol)
        walk["step"] = r
        return r.iterations

    def ipk_exact_call():
        k = advance()
        r = loop_ipk(ipk_exact, path[k], walk["exact"], cap, tol, stol)
        walk["exact"] = r
        return r.iterations

    def ipk_full_call():
        k = advance()
        r = ipk_full.solve(path[k], warm=walk["full"])
        walk["full"] = r
        return r.iterations

    def scipy_call(guess):
        st = [0]

        def call():
            k = st[0]
            st[0] = k + 1 if k + 1 < nb else 0
            return thesis_ipk(params, base_poses[k], guess=guess).nfev

        return call

    rounds = 3 if quick else 25
    starting("scipy_thesis against the warm IPK, side by side")
    side = time_interleaved(
        {"ipk_consistent_loop_warm": ipk_step_call, "ipk_consistent_warm": ipk_full_call,
         "ipk_consistent_loop_warm_exact_allocator": ipk_exact_call,
         "scipy_thesis": scipy_call(GUESS_STRAIGHT_FORCE), "scipy_thesis_code_guess": scipy_call(GUESS_THESIS_CODE)},
        {"ipk_consistent_loop_warm": 300, "ipk_consistent_warm": 150, "ipk_consistent_loop_warm_exact_allocator": 300, "scipy_thesis": 16, "scipy_thesis_code_guess": 16},
        rounds)
    solvers["scipy_thesis"] = side["scipy_thesis"]
    solvers["scipy_thesis_code_guess"] = side["scipy_thesis_code_guess"]

    base = side["scipy_thesis"].p50_us
    step = side["ipk_consistent_loop_warm"].p50_us
    full = side["ipk_consistent_warm"].p50_us
    wi = warm_iters["ipk_consistent_loop_warm_elastic"]

    def it_stats(name):
        v = warm_iters[name]
        return {"mean": round(float(v.mean()), 4), "max": int(v.max()),
                "max_equilibrium_residual_N": float(f"{warm_resid[name]:.3g}")}

    out = {
        "solvers": {k: v.as_json() for k, v in solvers.items()},
        "cycle_compute_us": {"p50": round(solvers["cycle_compute"].p50_us, 3),
                             "p99": round(solvers["cycle_compute"].p99_us, 3)},
        "ipk_warm_iterations": {"mean": round(float(wi.mean()), 4), "max": int(wi.max())},
        "speedup_vs_scipy_thesis": round(base / step, 2),
        "machine": machine_description()["summary"],
        # Additions beyond cli.md's keys (cli.md: add freely).
        "ipk_warm_iterations_by_form": {name: it_stats(name) for name in warm_iters},
        "speedup_vs_scipy_thesis_converged_solve": round(base / full, 2),
        "speedup_vs_scipy_thesis_exact_allocator": round(
            base / side["ipk_consistent_loop_warm_exact_allocator"].p50_us, 2),
        "speedup_vs_scipy_thesis_code_guess": round(side["scipy_thesis_code_guess"].p50_us / step, 2),
        "speedup_measurement": {k: v.as_json() for k, v in side.items()},
        "machine_detail": machine_description(),
        "cycle_compute_detail": cycle_info,
        "floor_us": floors,
        "tension_modes_step_us": tension_modes_timing(robot, model, profile),
        "weighing_cycle_us": weighing_timing(robot, profile),
        "kalman": "controller.loop.estimator.PoseEstimator's filterpy KalmanFilter (constant velocity, 6 states, "
                  "3 position measurements): predict + update + symmetrise P",
        "trajectory": {"poses": len(THESIS_POSES_M), "speed_m_s": speed_m_s, "rate_hz": rate_hz, "samples": npath,
                       "complete": max_samples is None},
        "elastic_EA_N": ea,
        "profile": profile,
        "notes": [
            "times per call in microseconds (time.perf_counter_ns), gc collected, frozen and disabled while timing",
            "speedup_vs_scipy_thesis = p50(scipy_thesis) / p50(ipk_consistent_loop_warm), measured side by side in "
            "alternating blocks of this run (speedup_measurement): the loop's fused step (allocate: one kernel and "
            "piqp at the loop's tolerances; IPK: one kernel) warm from the previous 1 kHz sample, a further round "
            "only while the residual exceeds the loop's tolerance, as the controller loop runs it (elastic model); "
            "ipk_warm_iterations are that form's, per cable per cycle, over one whole pass of the trajectory; "
            "speedup_vs_scipy_thesis_converged_solve uses solve() iterated to 1e-7 N instead; "
            "speedup_vs_scipy_thesis_exact_allocator the loop's form with the closed-form one-redundancy allocator "
            "in place of piqp",
            "tension_modes_step_us: the rope-mode filter's step (controller.loop.tension_modes) alone: compiled "
            "block-diagonal against filterpy's general filter, side by side, per 100 Hz cycle",
            "weighing_cycle_us: the whole cycle's compute and its estimate stage at 100 Hz along the thesis path, "
            "the payload estimator's weighing against --weighing rope-modes (its static FPK, dT/dm and filter "
            "step; the rebuilds on their helper thread), alternating blocks, medians of the blocks' p50",
            "floor_us: each cycle stage's compiled code alone (controller.mechanics.kernels; piqp's update + solve "
            "for the allocation, at the loop's settings) on preallocated arrays with the loop's data, p50 per call "
            "summed per stage (parts: per call); compare cycle_compute_detail.stages_p50_us",
            "ipk_straight: the straight-line IPK proper (the chords, one compiled call: a gauge of a call's "
            "overhead); ipk_straight_with_allocation: the chords with the loop's piqp QP on the straight-line "
            "wrench matrix (what `--method straight` runs per cycle)",
            "scipy_thesis iterations are MINPACK function evaluations per cable (fsolve reports no iteration count)",
            "scipy_thesis starts fsolve from (T x_end/Le, T z_end/Le, Le), which reproduces the thesis' values; "
            "scipy_thesis_code_guess from the thesis code's (10, -10, Le), which can land on a wrong branch",
        ],
    }
    return out


def loop_rounds() -> tuple[int, float, float]:
    """(rounds cap, equilibrium tolerance N, catenary span tolerance m) of the controller loop's IPK
    stage, read from its CycleConfig so that the bench always times what the loop runs."""
    from controller.loop.cycle import CycleConfig

    cfg = CycleConfig(rate_hz=1000.0)
    return int(cfg.ipk_outer_cap), float(cfg.ipk_tol_N), float(getattr(cfg, "ipk_tol_span_m", 1e-9))


def loop_consistent_ipk(model):
    """The consistent IPK with the allocator the controller loop gives it (controller.loop.cycle.loop_qp:
    piqp capped, at the loop's tolerances), so that the bench times what the loop runs."""
    from controller.loop.cycle import CycleConfig, loop_qp
    from controller.mechanics.ipk import make_ipk

    ipk = make_ipk(model, method="consistent", allocator="qp")
    ipk.loop_qp = loop_qp(model.n, CycleConfig(rate_hz=1000.0))
    return ipk


def loop_ipk(ipk, pose, prev, cap: int, tol: float, span_tol: float = 1e-9):
    """The consistent IPK as the controller loop runs it: the fused step (step_allocate +
    step_finish) warm from the previous cycle's result, then allocate + finish again (at most ``cap``
    rounds in all) while the equilibrium residual exceeds ``tol`` N or the catenaries' own residual
    exceeds ``span_tol`` m (controller/loop/cycle.py, allocate_and_ipk)."""
    ipk.step_allocate(pose, prev)
    res = ipk.step_finish(pose)
    sol = res.allocation
    rounds = 1
    while rounds < cap and (res.equilibrium_residual_N > tol or res.span_residual_m > span_tol) and sol.ok:
        sol = ipk.allocate(pose, None, _keep_state=True, allocator=ipk.loop_qp)
        res = ipk.finish(pose, sol)
        rounds += 1
    return res


def _warm_pass(ipk, path: np.ndarray, form: str) -> tuple[Timing, np.ndarray, np.ndarray, float]:
    """One complete pass of a consistent IPK along the path, every call timed, each warm-started from
    the previous sample's result (the first sample is solved cold to start the chain).

    Returns the timing, the iterations (samples-1 x n), (lengths m, tower tensions N) (samples x n
    each) and the largest equilibrium residual (N) along the pass."""
    npath = len(path)
    n = ipk.model.n
    its = np.zeros((npath, n), dtype=np.int64)
    lens = np.zeros((npath, n))
    tens = np.zeros((npath, n))
    first = ipk.solve(path[0])
    lens[0] = first.lengths_m
    tens[0] = first.tensions_tower_N
    st = {"k": 1, "prev": first, "resid": 0.0}

    if form == "warm":
        def call():
            k = st["k"]
            st["k"] = k + 1
            r = ipk.solve(path[k], warm=st["prev"])
            st["prev"] = r
            its[k] = r.iterations
            lens[k] = r.lengths_m
            tens[k] = r.tensions_tower_N
            if r.equilibrium_residual_N > st["resid"]:
                st["resid"] = r.equilibrium_residual_N
            return r.iterations
    elif form == "step_warm":
        def call():
            k = st["k"]
            st["k"] = k + 1
            r = ipk.finish(path[k], ipk.allocate(path[k], st["prev"]))
            st["prev"] = r
            its[k] = r.iterations
            lens[k] = r.lengths_m
            tens[k] = r.tensions_tower_N
            if r.equilibrium_residual_N > st["resid"]:
                st["resid"] = r.equilibrium_residual_N
            return r.iterations
    elif form == "loop_warm":
        cap, tol, stol = loop_rounds()

        def call():
            k = st["k"]
            st["k"] = k + 1
            r = loop_ipk(ipk, path[k], st["prev"], cap, tol, stol)
            st["prev"] = r
            its[k] = r.iterations
            lens[k] = r.lengths_m
            tens[k] = r.tensions_tower_N
            if r.equilibrium_residual_N > st["resid"]:
                st["resid"] = r.equilibrium_residual_N
            return r.iterations
    else:
        raise ValueError(f"unknown warm form {form!r}")
    t = time_call(f"{form}", call, warmup=0, min_reps=npath - 1, max_reps=npath - 1, min_time_s=0.0)
    return t, its[1:], (lens, tens), float(st["resid"])


def stage_floors(model, path: np.ndarray, profile: str = "full") -> dict:
    """The floor of the cycle's stages: each stage's compiled code alone (controller.mechanics.kernels,
    and piqp's C for the allocation), called directly on preallocated arrays with the loop's data
    (the consistent IPK warm along ``path``, the FPK's warm step with tower tensions, the 7-state
    filter), without the Python around it. p50 in microseconds per stage and per call; None when the
    JIT is off (CABLEBOT_NO_JIT=1: there is no compiled code to time)."""
    from controller.mechanics import kernels
    from controller.mechanics.fpk import ConsistentFPK

    k = kernels.compiled()
    if k is None:
        return {"reason": kernels.jit_off_reason()}
    ipk = loop_consistent_ipk(model)
    fpk = ConsistentFPK(model)
    r0 = ipk.solve(path[0])
    p = path[1]
    # The fused step's two kernels and piqp between them, on the loop's data at p warm from path[0]
    # (controller.mechanics.ipk.ConsistentIPK.step_allocate / step_finish without their Python).
    W, QB, par, its = ipk._W, ipk._Q, ipk._par, ipk.iters
    ST = r0.extra["state"].copy()
    ipk.step_allocate(p, r0)
    par_p = par.copy()
    qp = ipk.loop_qp
    S = qp.solver
    y = qp.result_x
    code = int(ipk._step_code)
    W1 = W.copy()
    RB, bits = np.zeros((kernels.NROWS + 3, model.n)), np.zeros(model.n, dtype=np.int64)

    def loop_allocate():
        k.loop_allocate(W, ST, its, par_p, QB)

    def piqp_solve():
        S.update(None, ipk._qc, ipk._qA, ipk._qb, None, None, None, ipk._qlb, ipk._qub)
        S.solve()

    def loop_finish():
        W[:] = W1  # (the state after loop_allocate: each call finishes the same step)
        k.loop_finish(W, its, y, code, par_p, QB, RB, bits)

    loop_allocate()
    piqp_solve()
    res = ipk.step_finish(p)
    n, nu = model.n, 3 + 2 * model.n
    z = np.concatenate([np.asarray(p, dtype=float), res.H_N, res.V_N])
    L, T = np.array(res.lengths_m), np.array(res.tensions_tower_N)
    zt, rl, Jl = np.zeros(nu), np.zeros(3 + 3 * n), np.zeros((3 + 3 * n) * nu)
    N, g = np.zeros(nu * nu), np.zeros(nu)
    wl, wf, wt = fpk._wts_T
    fb = fpk._target
    AX, AY, AZ = fpk._AX, fpk._AY, fpk._AZ

    def fpk_step():
        k.fpk_track_step(z, zt, L, T, AX, AY, AZ, model.w, fpk.inv_EA, wl, wf, wt, fb[0], fb[1], fb[2], rl, Jl, N,
                         g, fpk.track_step_m)

    def consistency():
        k.tension_consistency(res.H_N, res.V_N, L, T, AX, AY, float(p[0]), float(p[1]), model.w, fpk.inv_EA)

    nx = 7
    F, Q, B, u1 = np.eye(nx), 1e-8 * np.eye(nx), np.zeros((nx, 1)), np.ones((1, 1))
    x, P, Tm, xn = np.zeros((nx, 1)), 1e-4 * np.eye(nx), np.zeros((nx, nx)), np.zeros(nx)
    zm, R = np.zeros((3, 1)), 2.5e-7 * np.eye(3)
    ky, kS, kSI, kK = np.zeros((3, 1)), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((nx, 3))

    def kalman():
        k.kf_predict(F, B, u1, Q, x, P, Tm, xn)
        k.kf_update_position(x, P, zm, R, ky, kS, kSI, kK, Tm)

    parts = {}
    for name, fn in (("fpk_track_step", fpk_step), ("tension_consistency", consistency), ("kalman", kalman),
                     ("loop_allocate", loop_allocate), ("piqp_update_solve", piqp_solve), ("loop_finish", loop_finish)):
        parts[name] = round(time_call(name, fn, profile).p50_us, 3)
    return {
        "estimate": round(parts["fpk_track_step"] + parts["tension_consistency"] + parts["kalman"], 3),
        "allocate": round(parts["loop_allocate"] + parts["piqp_update_solve"], 3),
        "ipk": parts["loop_finish"],
        "parts": parts,
    }


def tension_modes_timing(robot, model, profile: str = "full") -> dict:
    """The rope-mode filter's cycle step (controller.loop.tension_modes, issue 29; not on the cycle yet):
    the 40 most visible modes below 35 Hz of the 20-segment chain at the start pose and one bias per load
    cell, its compiled block-diagonal step against filterpy's general predict + update on the same
    filter, side by side in alternating blocks, one 100 Hz cycle per call. None when the JIT is off."""
    from controller.loop.tension_modes import TensionModeFilter
    from controller.mechanics.ipk import ConsistentIPK
    from controller.mechanics.rope_chain import chain_modes

    fast = TensionModeFilter(model.n, 40, 0.01)
    if fast._step_fn is None:
        return {"reason": "the JIT is off"}
    pose = np.array(robot.start_pose, dtype=float)
    r = ConsistentIPK(model, "exact").solve(pose)
    modes = chain_modes(model, pose, r.lengths_m, r.H_N, r.V_N, 20)
    general = TensionModeFilter(model.n, 40, 0.01, compiled=False)
    fast.set_modes(modes)
    general.set_modes(modes)
    rng = np.random.default_rng(0)
    zs = rng.normal(0.0, 50.0, (64, model.n))
    acc = np.array([0.01, -0.02, 0.005])
    state = [0]

    def step_of(f):
        def call():
            state[0] = (state[0] + 1) % len(zs)
            f.step(zs[state[0]], acc)
        return call

    quick = profile == "quick"
    side = time_interleaved({"compiled": step_of(fast), "filterpy": step_of(general)},
                            {"compiled": 200, "filterpy": 20}, 5 if quick else 25, warmup=50)
    return {"states": int(fast.kf.x.shape[0]), "modes": int(fast.k),
            "compiled": {"p50": round(side["compiled"].p50_us, 3), "p99": round(side["compiled"].p99_us, 3)},
            "filterpy": {"p50": round(side["filterpy"].p50_us, 3), "p99": round(side["filterpy"].p99_us, 3)},
            "speedup": round(side["filterpy"].p50_us / side["compiled"].p50_us, 2)}


def weighing_timing(robot, profile: str = "full") -> dict:
    """The cycle's compute at 100 Hz along the thesis path with the payload estimator's weighing and with
    the rope-mode weighing (``--weighing rope-modes``: its static FPK, dT/dm and filter step in the
    estimate stage; its rebuilds on the helper thread, applied when ready as in a paced run), in
    alternating blocks of :func:`controller.loop.cycle.time_cycle_compute`; the medians of the blocks'
    p50s (us)."""
    from controller.loop.cycle import CycleConfig, time_cycle_compute

    blocks, n = (2, 150) if profile == "quick" else (4, 600)
    got: dict[str, dict[str, list[float]]] = {}
    for _ in range(blocks):
        for name in ("estimator", "rope-modes"):
            cfg = CycleConfig(rate_hz=100.0, method="consistent", feedforward=True, mass_estimation=True,
                              damping=True, weighing=name, weighing_wait=False)
            r = time_cycle_compute(robot, rate_hz=100.0, n_cycles=n, trajectory="thesis", warmup=50, cfg=cfg)
            g = got.setdefault(name, {"cycle": [], "estimate": [], "cycle_p99": []})
            g["cycle"].append(r["p50_us"])
            g["cycle_p99"].append(r["p99_us"])
            g["estimate"].append(r["stages_p50_us"]["estimate"])
    out: dict = {"rate_hz": 100.0, "blocks": blocks, "cycles_per_block": n}
    for name, g in got.items():
        out[name] = {"cycle_p50": round(float(np.median(g["cycle"])), 2),
                     "cycle_p99": round(float(np.median(g["cycle_p99"])), 2),
                     "estimate_p50": round(float(np.median(g["estimate"])), 2)}
    out["estimate_ratio"] = round(out["rope-modes"]["estimate_p50"] / out["estimator"]["estimate_p50"], 2)
    return out


def _time_cycle(robot, dt: float, profile: str) -> tuple[Timing, dict]:
    """One whole cycle's compute at the bench's rate: the controller loop's own
    :func:`controller.loop.cycle.time_cycle_compute` (read -> estimate -> plan -> allocate -> IPK -> write
    along the thesis trajectory, no bus). Returns the timing and the loop's stage medians."""
    from controller.loop.cycle import time_cycle_compute

    n = 300 if profile == "quick" else 3000
    r = time_cycle_compute(robot, rate_hz=1.0 / dt, n_cycles=n, trajectory="thesis",
                           warmup=20 if profile == "quick" else 200)
    it = r["ipk_iterations"]
    t = Timing("cycle_compute", float(r["p50_us"]), float(r["p99_us"]), int(r["cycles"]), float(it["mean"]),
               int(it["max"]))
    return t, {"source": "controller.loop.cycle.time_cycle_compute", "stages_p50_us": r.get("stages_p50_us"),
               "qp_fallbacks": r.get("qp_fallbacks"), "max_us": r.get("max_us")}
