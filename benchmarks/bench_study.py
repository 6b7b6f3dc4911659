"""Study throughput on Dask (issue 19): runs per minute on a local cluster of 1 and of 2
worker processes (aim: parallel efficiency >= 85 % on 2 cores), and the cluster path's
overhead per run against a plain loop of the same runs in this one process (aim <= 5 %).

The runs are a ``tolerance`` study's: drawn rigs (stage seeds 1..N), each calibrated on the
scan and run through ``step-x`` (shortened with --duration), analysed as ``positioner study``
does. The plain loop calls the task function (``study.task.run_study_task``) one run after
another, this process's imports and kernels loaded before its clock starts. The cluster path
is ``study.driver.run_study``, timed in its phases from its own status and progress calls:
the fixed part (starting the cluster, loading the runs' modules on each worker), then the
runs, from the first submit to the last row written. Each row carries its run's own time in
the worker (``wall_s``), so what Dask and the table add per run is the runs' phase less those
(on one worker), whatever the machine's load does to the runs themselves. The rows of the
loop and of both clusters are compared (they must be equal). Last, since this shared machine's
load moves a run's time by 2x from minute to minute, the same runs alternately in this process
and on a one-worker cluster, one at a time: the median ratio of a run's time there to here.

    .venv/bin/python benchmarks/bench_study.py [--runs 6] [--duration 1] [--scan NAME]
        [--pairs 3]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from positioner.study.columns import TIMINGS, Row
from positioner.study.driver import _cluster as _cluster_of
from positioner.study.driver import load_task_modules, run_study, run_task
from positioner.study.results import ResultsTable
from positioner.study.spec import DEFAULT_SCAN, StudySpec, tolerance_spec


def _frame(rows: list[Row]) -> pd.DataFrame:
    f = pd.DataFrame(rows).drop(columns=list(TIMINGS))
    return f.sort_values("run_id").reset_index(drop=True)


@dataclass
class Timed:
    total_s: float
    fixed_s: float  # start to the first submit
    runs_s: float  # the first submit to the last row
    task_s: float  # the runs' own times in the workers, summed
    rows: list[Row]
    client_cpu_s: float  # this process's CPU in the runs' phase (scheduler, nannies, client)


def _cluster(spec: StudySpec, workers: int) -> Timed:
    marks: dict[str, float] = {}

    def status(text: str) -> None:
        if " runs on " in text:
            marks["submit"], marks["cpu0"] = time.perf_counter(), time.process_time()

    def progress(done: int, total: int, row: Row | None) -> None:
        if row is not None:
            marks["last"], marks["cpu1"] = time.perf_counter(), time.process_time()

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = run_study(spec, ResultsTable(Path(tmp) / "runs.parquet"), workers=workers,
                        status=status, progress=progress)
        total = time.perf_counter() - t0
    return Timed(total, marks["submit"] - t0, marks["last"] - marks["submit"],
                 _task_s(res.rows), res.rows, marks["cpu1"] - marks["cpu0"])


def _task_s(rows: list[Row]) -> float:
    """The runs' own times and their calibrations' (each rig a run of its own here: a
    tolerance study shares no calibration between runs)."""
    return sum(float(r["wall_s"]) + float(r["calibration_s"]) for r in rows)  # type: ignore[arg-type]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=6)
    ap.add_argument("--duration", type=float, default=1.0, help="step-x's length, s")
    ap.add_argument("--scan", default=DEFAULT_SCAN, help="the calibration scan (name or TOML)")
    ap.add_argument("--pairs", type=int, default=3,
                    help="1-worker and 2-worker studies, alternately, this many times each")
    args = ap.parse_args()
    from positioner.launch import warm
    from positioner.study.task import run_study_task

    warm.ensure()
    n = args.runs
    spec = tolerance_spec(n, ["step-x"], params={"duration_s": args.duration}, scan=args.scan)
    print(f"bench_study {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC: {n} runs of {args.scan} "
          f"+ {args.duration:g} s of step-x; {os.cpu_count()} CPUs, load "
          f"{os.getloadavg()[0]:.1f}")
    run_study_task(spec.runs[0])  # this process's imports and kernels, off the clock
    t0, p0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
    loop = [run_study_task(r) for r in spec.runs]
    t_loop = time.perf_counter() - t0
    p_loop, m_loop = time.process_time() - p0, time.thread_time() - m0
    print(f"plain loop, one process: {t_loop:.1f} s, {t_loop / n:.2f} s per run, "
          f"{60 * n / t_loop:.1f} runs/min; the runs' CPU {p_loop:.1f} s, "
          f"{p_loop / m_loop:.2f}x their main thread's (the rest, {p_loop - m_loop:.1f} s = "
          f"{100 * (p_loop - m_loop) / t_loop:.0f} % of a core, a second worker on the "
          f"second core cannot have)")
    t_pair = _plain_pair(spec)
    print(f"the machine's own scaling, no Dask: the same runs split between two plain "
          f"processes at once {t_pair:.1f} s: efficiency {100 * t_loop / (2 * t_pair):.0f} % "
          f"(the ceiling of any 2-worker figure below on this machine, now)")
    effs = []
    for _ in range(args.pairs):  # alternately: the load moves between minutes
        pair = one, two = _cluster(spec, 1), _cluster(spec, 2)
        for k, t in zip((1, 2), pair):
            print(f"local cluster, {k} worker{'s' if k > 1 else ''}: {t.total_s:.1f} s in all, "
                  f"fixed {t.fixed_s:.1f} s (cluster start, modules loaded), runs "
                  f"{t.runs_s:.1f} s: {60 * n / t.runs_s:.1f} runs/min "
                  f"({60 * n / t.total_s:.1f} with the fixed part); a run's own time in a "
                  f"worker {t.task_s / n:.2f} s; this process's CPU meanwhile "
                  f"{t.client_cpu_s:.2f} s ({100 * t.client_cpu_s / t.runs_s:.0f} % of a core)")
        effs.append(one.runs_s / (2 * two.runs_s))
    dask_over = (one.runs_s - one.task_s) / n
    print(f"cluster path overhead per run: Dask and the table {dask_over * 1e3:+.0f} ms = "
          f"{100 * dask_over / (one.task_s / n):+.1f} % of a run (aim <= 5 %); the runs' phase "
          f"on 1 worker against the plain loop {100 * (one.runs_s - t_loop) / t_loop:+.1f} %, "
          f"with the fixed part {100 * (one.total_s - t_loop) / t_loop:+.1f} %")
    print(f"parallel efficiency, 2 workers vs 1 (runs' phase): median "
          f"{100 * float(np.median(effs)):.0f} % of {len(effs)} pairs "
          f"({', '.join(f'{100 * e:.0f}' for e in effs)}) (aim >= 85 %); in the last pair a "
          f"run's own time on 2 workers / on 1: {two.task_s / one.task_s:.2f}")
    same = _frame(one.rows).equals(_frame(loop)) and _frame(two.rows).equals(_frame(loop))
    print(f"rows of the loop and of both clusters equal: {same}")
    here, there = _alternating(spec)
    wall = [t.wall_s / h.wall_s for h, t in zip(here, there)]
    cpu = [t.cpu_s / h.cpu_s for h, t in zip(here, there)]
    print(f"alternating, run by run: here {np.median([h.wall_s for h in here]):.2f} s, in a "
          f"worker (submit to result) {np.median([t.wall_s for t in there]):.2f} s: median "
          f"ratio {np.median(wall):.2f} ({100 * (np.median(wall) - 1):+.0f} % a run); the run's "
          f"own CPU (its thread's, which the load does not inflate as much) "
          f"{np.median([h.cpu_s for h in here]):.2f} s here, "
          f"{np.median([t.cpu_s for t in there]):.2f} s there: median ratio "
          f"{np.median(cpu):.2f}; minor page faults a run {np.median([h.faults for h in here]):.0f}"
          f" here, {np.median([t.faults for t in there]):.0f} there; load "
          f"{os.getloadavg()[0]:.1f} at the end")


def _half(runs: list[object]) -> float:
    """Runs one after another in this (fresh) process, after one off the clock."""
    from positioner.study.task import run_study_task

    run_study_task(runs[0])  # type: ignore[arg-type]
    t0 = time.perf_counter()
    for r in runs:
        run_study_task(r)  # type: ignore[arg-type]
    return time.perf_counter() - t0


def _plain_pair(spec: StudySpec) -> float:
    """The spec's runs split between two plain processes started together: the wall time
    until both are done (each warmed first, as the loop here was)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    runs = list(spec.runs)
    halves = [runs[0::2], runs[1::2]]
    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
        return max(pool.map(_half, halves))


@dataclass
class Cost:
    wall_s: float
    cpu_s: float  # the run's thread
    faults: int  # minor page faults of the process during the run


def _costed(inputs: object) -> Cost:
    """``driver.run_task`` (what a worker runs), with what it cost where it ran."""
    import resource

    f0, c0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.thread_time()
    run_task(inputs)  # type: ignore[arg-type]
    return Cost(0.0, time.thread_time() - c0,
                resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)


def _alternating(spec: StudySpec) -> tuple[list[Cost], list[Cost]]:
    """Each run here, then on a one-worker local cluster (submit to result)."""
    here, there = [], []
    with _cluster_of(1, None, None) as (client, _where):  # the study's own local cluster
        client.run(load_task_modules)
        client.submit(run_task, spec.runs[0], pure=False).result()  # the worker's first
        for r in spec.runs:
            t0 = time.perf_counter()
            h = _costed(r)
            h.wall_s = time.perf_counter() - t0
            here.append(h)
            t0 = time.perf_counter()
            t = client.submit(_costed, r, pure=False).result()
            t.wall_s = time.perf_counter() - t0
            there.append(t)
    return here, there


if __name__ == "__main__":  # the local cluster's worker processes import this file (spawn)
    main()
