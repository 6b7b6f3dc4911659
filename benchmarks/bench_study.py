"""Study throughput on Dask (issue 19): runs per minute on a local cluster of 1 and of 2
worker processes (aim: parallel efficiency >= 85 % on 2 cores), and the cluster path's
overhead per run against a plain loop of the same runs in this one process (aim <= 5 %).

The runs are a ``tolerance`` study's: drawn rigs (stage seeds 1..N), each calibrated on the
scan and run through ``step-x`` (shortened with --duration), analysed as ``positioner study``
does. The plain loop calls the same task function (``study.task.run_study_task``) one run
after another, with this process's imports and kernels loaded before its clock starts; the
cluster's time includes starting the cluster and each worker process's imports and kernel
loading, which a study pays. The rows of the three are compared (they must be equal).

    .venv/bin/python benchmarks/bench_study.py [--runs 8] [--duration 1] [--scan NAME]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import tempfile
import time
from pathlib import Path

import pandas as pd

from positioner.study.columns import TIMINGS
from positioner.study.driver import run_study
from positioner.study.results import ResultsTable
from positioner.study.spec import tolerance_spec


def _frame(rows: list[dict[str, object]]) -> pd.DataFrame:
    f = pd.DataFrame(rows).drop(columns=list(TIMINGS))
    return f.sort_values("run_id").reset_index(drop=True)


def _cluster_start(workers: int) -> float:
    """Seconds to start (and close) a local cluster of ``workers`` processes, no task."""
    from dask.distributed import Client, LocalCluster

    t0 = time.perf_counter()
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      host="127.0.0.1", dashboard_address=None, silence_logs=40) as c, \
            Client(c):
        pass
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--duration", type=float, default=1.0, help="step-x's length, s")
    ap.add_argument("--scan", default=None, help="the calibration scan (name or TOML)")
    args = ap.parse_args()
    from positioner.launch import warm
    from positioner.study.task import run_study_task

    warm.ensure()
    spec = tolerance_spec(args.runs, ["step-x"], params={"duration_s": args.duration},
                          scan=args.scan or "calibration-scan")
    print(f"bench_study {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC: {len(spec)} runs "
          f"({args.scan or 'calibration-scan'} + {args.duration:g} s of step-x each), {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}")
    run_study_task(spec.runs[0])  # this process's imports and kernels, off the clock
    t0 = time.perf_counter()
    loop = [run_study_task(r) for r in spec.runs]
    t_loop = time.perf_counter() - t0
    per_run = t_loop / len(spec)
    print(f"plain loop, one process: {t_loop:.1f} s, {per_run:.2f} s per run, "
          f"{60 / per_run:.1f} runs/min")
    walls: dict[int, float] = {}
    for workers in (1, 2):
        start = _cluster_start(workers)
        with tempfile.TemporaryDirectory() as tmp:
            table = ResultsTable(Path(tmp) / "runs.parquet")
            t0 = time.perf_counter()
            res = run_study(spec, table, workers=workers)
            walls[workers] = time.perf_counter() - t0
        same = _frame(res.rows).equals(_frame(loop))
        print(f"local cluster, {workers} worker{'s' if workers > 1 else ''}: "
              f"{walls[workers]:.1f} s, {60 * len(spec) / walls[workers]:.1f} runs/min "
              f"(of which starting the cluster ~{start:.1f} s); rows equal to the loop's: "
              f"{same}")
    over = (walls[1] - t_loop) / len(spec)
    start1 = _cluster_start(1)
    print(f"cluster path overhead per run (1 worker vs the loop): {over:+.2f} s = "
          f"{100 * over / per_run:+.1f} % (aim <= 5 %); less the cluster's start-up "
          f"({start1:.1f} s): {100 * (over - start1 / len(spec)) / per_run:+.1f} %")
    eff = walls[1] / (2 * walls[2])
    print(f"parallel efficiency, 2 workers vs 1: {100 * eff:.0f} % (aim >= 85 %); "
          f"load {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":  # the local cluster's worker processes import this file (spawn)
    main()
