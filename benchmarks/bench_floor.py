"""This machine's own floor for a 1 kHz loop (issue 16): a bare loop under the realtime
source's scheduling that only wakes at 1 ms deadlines, for ``--seconds`` (default 60):
wake-up lateness p50/p99/max and how often it is late by more than half a period.

    .venv/bin/python benchmarks/bench_floor.py [--seconds 60]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os

from _floor import floor, line


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    print(f"bench_floor  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}  load={os.getloadavg()[0]:.2f}")
    print(line(floor(args.seconds)))


if __name__ == "__main__":
    main()
