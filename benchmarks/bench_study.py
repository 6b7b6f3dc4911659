"""Study throughput on Dask (issue 19): runs per minute on a local cluster of 1 and of 2
worker processes (aim: parallel efficiency >= 85 % on 2 cores), and the cluster path's
overhead per run against a plain loop of the same runs in this one process (aim <= 5 %).

The runs are a ``tolerance`` study's: drawn rigs (stage seeds 1..), each calibrated on the
scan and run through ``step-x`` (shortened with --duration), analysed as ``positioner study``
does. The plain loop calls the task function (``study.task.run_study_task``) one run after
another, this process's imports and kernels loaded before its clock starts. The cluster path
is ``study.driver.run_study`` whole: starting the cluster, loading the runs' modules on each
worker, the runs, the table written after each. Its cost per run is the slope between N and
2N runs on one worker (what a run adds), the fixed cost the rest; the rows of the loop and of
both clusters are compared (they must be equal).

    .venv/bin/python benchmarks/bench_study.py [--runs 4] [--duration 1] [--scan NAME]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import tempfile
import time
from pathlib import Path

import pandas as pd

from positioner.study.columns import TIMINGS, Row
from positioner.study.driver import run_study
from positioner.study.results import ResultsTable
from positioner.study.spec import DEFAULT_SCAN, StudySpec, tolerance_spec


def _frame(rows: list[Row]) -> pd.DataFrame:
    f = pd.DataFrame(rows).drop(columns=list(TIMINGS))
    return f.sort_values("run_id").reset_index(drop=True)


def _cluster(spec: StudySpec, workers: int) -> tuple[float, list[Row]]:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = run_study(spec, ResultsTable(Path(tmp) / "runs.parquet"), workers=workers)
        return time.perf_counter() - t0, res.rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=4, help="N (the cluster runs N and 2N)")
    ap.add_argument("--duration", type=float, default=1.0, help="step-x's length, s")
    ap.add_argument("--scan", default=DEFAULT_SCAN, help="the calibration scan (name or TOML)")
    args = ap.parse_args()
    from positioner.launch import warm
    from positioner.study.task import run_study_task

    warm.ensure()
    n = args.runs

    def spec(k: int) -> StudySpec:
        return tolerance_spec(k, ["step-x"], params={"duration_s": args.duration},
                              scan=args.scan)

    print(f"bench_study {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC: runs of {args.scan} + "
          f"{args.duration:g} s of step-x, N = {n}; {os.cpu_count()} CPUs, load "
          f"{os.getloadavg()[0]:.1f}")
    run_study_task(spec(1).runs[0])  # this process's imports and kernels, off the clock
    t0 = time.perf_counter()
    loop = [run_study_task(r) for r in spec(n).runs]
    per_run = (time.perf_counter() - t0) / n
    print(f"plain loop, one process, N runs: {per_run:.2f} s per run, "
          f"{60 / per_run:.1f} runs/min")
    t1n, rows1n = _cluster(spec(n), 1)
    t12n, rows12n = _cluster(spec(2 * n), 1)
    t22n, rows22n = _cluster(spec(2 * n), 2)
    slope = (t12n - t1n) / n
    fixed = t1n - n * slope
    same = _frame(rows1n).equals(_frame(loop)) and _frame(rows12n).equals(_frame(rows22n))
    print(f"local cluster, 1 worker: N runs {t1n:.1f} s, 2N runs {t12n:.1f} s: "
          f"{60 * 2 * n / t12n:.1f} runs/min; per run {slope:.2f} s, fixed (cluster start, "
          f"modules loaded) {fixed:.1f} s")
    print(f"local cluster, 2 workers: 2N runs {t22n:.1f} s: {60 * 2 * n / t22n:.1f} runs/min")
    print(f"cluster path overhead per run against the loop: {slope - per_run:+.2f} s = "
          f"{100 * (slope - per_run) / per_run:+.1f} % (aim <= 5 %); with the fixed cost "
          f"spread over 2N runs: {100 * (t12n / (2 * n) - per_run) / per_run:+.1f} %")
    print(f"parallel efficiency, 2 workers vs 1 on 2N runs: {100 * t12n / (2 * t22n):.0f} % "
          f"(aim >= 85 %); rows of the loop and the clusters equal: {same}; load "
          f"{os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":  # the local cluster's worker processes import this file (spawn)
    main()
