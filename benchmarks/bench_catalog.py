"""The catalog of runs on a big recording (issue 17, items 4 and 6): a 30-minute lockstep
``hold`` (1.8 M samples per channel) beside a few short runs, indexed and queried.

Writes the recordings with the project's in-process runner (``run_in_process``, as
``positioner run hold --in-process --duration 1800`` does) into a temporary folder removed at
the end (or uses ``--dir``), then times, each step in a fresh interpreter so its peak RSS is
its own:

- ``metrics at the run's end``: what the logger adds as it closes a recording
  (``catalog.finish.measured``: the report of the file, the ``metrics`` record), for the big
  recording;
- ``index``: ``positioner runs index`` (``Catalog.rebuild``): every recording from its
  metadata alone, per recording, and the big recording's row alone;
- ``query, cold``: one query over a channel of every run (``estimate_pose``: count, mean and
  standard deviation of x per run), its Parquet exports made first;
- ``query, cached``: the same query again, the exports cached.

    .venv/bin/python benchmarks/bench_catalog.py [--minutes 30] [--short 4] [--dir DIR]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

QUERY = ("SELECT run, count(*) AS n, avg(x) * 1e6 AS mean_x_um, stddev(x) * 1e6 AS std_x_um "
         "FROM estimate_pose GROUP BY run ORDER BY run")

_STEP = """
import json, sys, time
from pathlib import Path
import duckdb
from positioner.analysis.paper import report
from positioner.catalog.finish import measured
from positioner.catalog.store import Catalog
from positioner.catalog.views import query
step, folder, big = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
t0 = time.perf_counter()  # (the imports are not timed)
if step == "measure":
    measured(folder / big)
    n = 1
elif step == "index":
    n = Catalog(folder).rebuild()
elif step == "entry":
    from positioner.catalog.entry import entry
    n = len(entry(folder / big).metrics)
else:
    n = len(query(Catalog(folder), sys.argv[4]).rows)
wall = time.perf_counter() - t0
# VmHWM, not ru_maxrss: Linux carries the parent's peak across fork and exec into ru_maxrss
hwm = next(int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM:"))
print(json.dumps({"seconds": wall, "n": n, "rss_mb": hwm / 1024}))
"""


def _step(step: str, folder: Path, big: str) -> dict[str, float]:
    out = subprocess.run([sys.executable, "-c", _STEP, step, str(folder), big, QUERY],
                         capture_output=True, text=True, check=True)
    got: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return got


def _write(folder: Path, minutes: float, short: int) -> tuple[str, float]:
    from positioner.launch.inprocess import run_in_process
    from positioner.run.config import RunSpec

    for i in range(short):
        run_in_process(RunSpec("step-x", seed=i, out=folder / f"step-x-{i}.mcap"))
    t0 = time.perf_counter()
    res = run_in_process(RunSpec("hold", duration_s=minutes * 60,
                                 out=folder / f"hold-{minutes:g}min.mcap"))
    return res.path.name, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--short", type=int, default=4, help="short step-x runs beside it")
    ap.add_argument("--dir", type=Path, help="use the recordings of this folder (its biggest "
                                             "is the big one) instead of writing them")
    args = ap.parse_args()
    tmp = None
    run_s: float | None
    if args.dir is not None:
        folder = args.dir
        big = max(folder.glob("*.mcap"), key=lambda p: p.stat().st_size).name
        run_s = None
    else:
        tmp = Path(tempfile.mkdtemp(prefix="bench-catalog-"))
        folder = tmp
        print(f"writing a {args.minutes:g}-minute hold and {args.short} step-x runs ...",
              flush=True)
        big, run_s = _write(folder, args.minutes, args.short)
    try:
        files = sorted(folder.glob("*.mcap"))
        size_mb = (folder / big).stat().st_size / 1e6
        print(f"bench_catalog {dt.date.today()}: {len(files)} recordings in {folder}, the big "
              f"one {big} ({size_mb:.0f} MB)")
        if run_s is not None:
            print(f"  the big run in-process, its end (measure + catalog) included: "
                  f"{run_s:.1f} s wall")
        m = _step("measure", folder, big)
        print(f"  metrics at the run's end (report of the big file): {m['seconds']:.1f} s, "
              f"peak RSS {m['rss_mb']:.0f} MB")
        ix = _step("index", folder, big)
        print(f"  index from the metadata alone: {ix['seconds']:.2f} s for {ix['n']:.0f} "
              f"recordings = {ix['seconds'] / ix['n'] * 1e3:.0f} ms per recording, "
              f"peak RSS {ix['rss_mb']:.0f} MB")
        one = _step("entry", folder, big)
        print(f"  the big recording's row alone (metadata, counts): {one['seconds'] * 1e3:.0f} ms, "
              f"peak RSS {one['rss_mb']:.0f} MB")
        shutil.rmtree(folder / "catalog-cache", ignore_errors=True)
        cold = _step("query", folder, big)
        warm = _step("query", folder, big)
        print(f"  query over estimate_pose of every run ({cold['n']:.0f} rows out): cold "
              f"(Parquet export first) {cold['seconds']:.1f} s, peak RSS "
              f"{cold['rss_mb']:.0f} MB; cached {warm['seconds']:.2f} s, peak RSS "
              f"{warm['rss_mb']:.0f} MB; cold/cached {cold['seconds'] / warm['seconds']:.0f}x")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
