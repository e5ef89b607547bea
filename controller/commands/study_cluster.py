"""The studies' cases on a cluster: Dask distributed, progress, crashed cases kept (issue 25).

`cablebot study cable-break` (controller/commands/cable_break_study.py) and `cablebot study
break-safe` (controller/commands/break_safe_study.py) are sets of independent cases, each a function
of the robot and the case that returns one row (a dict). :func:`run_cases` runs them on a Dask
distributed cluster (a local one of the machine's cores by default, or the scheduler at an address),
one case per task, none retried and none lost: a case that raises or whose worker dies is a crashed
row. :func:`run_with_progress` is the same under the terminal's progress line, and
:func:`read_typed_csv` reads a study's CSV back (``--tabulate``) typed as its rows were written.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Callable, Sequence

Task = Callable[[Any, Any, str], dict[str, Any]]      # (robot, case, runs_dir) -> row
Crashed = Callable[[Any, str], dict[str, Any]]         # (case, error) -> a crashed row
OnDone = Callable[[dict[str, Any], int, int], None]    # (row, done, total)


def guarded(task: Task, robot: Any, case: Any, runs_dir: str, crashed: Crashed) -> dict[str, Any]:
    """A worker's task: ``task`` run once per case (anything with a ``name``; ``crashed(case, error)``
    its crashed row), whatever the cluster does. Dask recomputes a result
    that a dying worker held in memory, and would run a case again on another worker: here a case
    whose row is on disk returns that row, and one that was started but left no row (its worker died
    while running it) is reported as crashed, not run again."""
    folder = Path(runs_dir) / case.name
    folder.mkdir(parents=True, exist_ok=True)
    row_file, started = folder / "row.json", folder / "started"
    if row_file.is_file():
        return json.loads(row_file.read_text())
    if started.is_file():
        return crashed(case, "its worker died while running it (started, no row): not run again")
    started.write_text("")
    row = task(robot, case, runs_dir)
    row_file.write_text(json.dumps(row, default=str) + "\n")
    return row


def run_cases(robot: Any, cases: Sequence[Any], out: Path, task: Task, crashed: Crashed, label: str,
              scheduler: str | None = None, workers: int | None = None, on_done: OnDone | None = None
              ) -> list[dict[str, Any]]:
    """Every case on a Dask distributed cluster: ``scheduler`` an address (``tcp://host:8786``) or None for
    a local cluster of ``workers`` processes (default: the cores this process may use), one thread each.
    Rows in the cases' order; ``on_done(row, done, total)`` as each one ends. ``task`` is what a worker
    runs per case, through :func:`guarded`; ``crashed(case, error)`` makes a crashed case's row;
    ``label`` names the runs' folder (``<label>_runs`` in ``out``) and the tasks' keys.

    No case is retried, none is lost: a case that raises is a crashed row (the task's own, or made of the exception); one whose
    worker dies fails (``allowed-failures`` 0) and is a crashed row; as many cases are handed out as
    the cluster has threads, the next one as one ends, so that a worker's death takes no case waiting
    behind the one it ran."""
    import dask
    from distributed import Client, LocalCluster, as_completed

    runs_dir = (out / (label.replace("-", "_") + "_runs")).resolve()
    runs_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any] | None] = [None] * len(cases)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        cluster = None
        if scheduler is None:
            import os

            n = workers or len(os.sched_getaffinity(0))
            # (the dashboard on a free port: two studies on one machine do not collide)
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0")
        client = Client(scheduler if scheduler is not None else cluster)
        try:
            slots = max(1, sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values()))
            pending = list(range(len(cases)))[::-1]
            futs: dict[Any, int] = {}

            def submit() -> Any:
                i = pending.pop()
                c = cases[i]
                f = client.submit(guarded, task, robot, c, str(runs_dir), crashed, key=f"{label}-case-{i}",
                                  pure=False, retries=0)
                futs[f] = i
                return f

            ac = as_completed([submit() for _ in range(min(slots, len(pending)))])
            done = 0
            for f in ac:
                i = futs.pop(f)
                if f.status == "finished":
                    row = f.result()
                else:
                    err = f.exception()
                    row = crashed(cases[i], "KilledWorker: its worker process died while running it"
                                  if type(err).__name__ == "KilledWorker"
                                  else f"{type(err).__name__}: {err}".splitlines()[0][:300])
                f.release()   # the scheduler forgets it: nothing left to recompute
                rows[i] = row
                done += 1
                if pending:
                    ac.add(submit())
                if on_done is not None:
                    on_done(row, done, len(cases))
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    return [r for r in rows if r is not None]


def run_with_progress(args: Any, note: str, label: str, unit: str, total: int,
                      run: Callable[[OnDone], list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """``run(on_done)`` (a :func:`run_cases` call) under the study's progress line (``--progress``; never
    with ``--json``): a step per case, and a crashed case's error on stderr as it comes."""
    import sys

    from controller.commands.progress import Progress, wanted

    with Progress(wanted(args), label, total=total, unit=unit) as progress:
        progress.note(note)

        def on_done(row: dict[str, Any], done: int, total: int) -> None:
            progress.step()
            if row["status"] != "ok" and not args.json:
                progress.clear()
                sys.stderr.write(f"cablebot study: {unit} {row['case']} crashed: {row.get('error')}\n")

        return run(on_done)


def read_typed_csv(path: Path, texts: set[str], ints: set[str], bools: set[str]) -> list[dict[str, Any]]:
    """A study's CSV (``--tabulate``), typed as its rows were made: ``texts`` stay strings (empty: None),
    ``bools`` are ``True``/``False``, ``ints`` integers, every other column a float; empty: None."""
    from protocol.errors import InputError

    try:
        with open(path, newline="") as f:
            raw = list(csv.DictReader(f))
    except OSError as exc:
        raise InputError(f"--tabulate: cannot read {path}: {exc.strerror or exc}") from None
    rows = []
    for r in raw:
        t: dict[str, Any] = {}
        for k, v in r.items():
            if k in texts:
                t[k] = v or None
            elif v == "":
                t[k] = None
            elif k in bools:
                t[k] = v == "True"
            else:
                t[k] = int(v) if k in ints else float(v)
        rows.append(t)
    if not rows:
        raise InputError(f"--tabulate: {path} has no rows")
    return rows
