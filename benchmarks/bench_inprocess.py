"""In-process pipeline speed: simulated seconds per wall second (DESIGN.md section 7, aim >= 50).

``run_in_process`` of a ``hold`` (default 5 s): source, controller and logger logic over the
in-memory bus in lockstep, the MCAP written as in a real run.

    .venv/bin/python benchmarks/bench_inprocess.py [--seconds 5] [--experiment hold]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import tempfile
from pathlib import Path

from positioner.datasets.reader import Recording
from positioner.pipelines.runner import RunSpec, run_in_process


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated duration")
    ap.add_argument("--experiment", default="hold")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "inproc.mcap"
        res = run_in_process(RunSpec(args.experiment, duration_s=args.seconds, out=out))
        with Recording(res.path) as r:
            n = sum(r.counts().values())
        size = out.stat().st_size
    print(f"bench_inprocess  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}")
    print(f"{args.experiment}: {res.sim_s:.1f} s simulated in {res.wall_s:.2f} s wall")
    print(f"speed: {res.speed:.1f} simulated s per wall s (aim >= 50)")
    print(f"recorded {n} messages, {size / 1e6:.1f} MB; {n / res.wall_s:,.0f} messages/s")


if __name__ == "__main__":
    main()
