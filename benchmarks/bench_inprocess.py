"""In-process pipeline speed: simulated seconds per wall second (issue 8: aim >= 100).

``run_in_process`` of a ``hold`` (default 30 s): source, controller and logger logic in
lockstep, the loop one compiled call per 2000-sample block, the MCAP written as in a real run
(same payloads as a Zenoh lockstep run). With ``--suite`` instead, the whole ``paper`` suite on
a calibration record fitted first (so no scan: 101 s simulated). The loop is then run again
with numba's JIT disabled (the same code interpreted: the ratio is what compiling buys).

    .venv/bin/python benchmarks/bench_inprocess.py [--seconds 30] [--experiment hold]
        [--suite] [--no-compare]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import tempfile
from pathlib import Path

from _interpreted import interpreted

from positioner.calibration.record import CalibrationRecord, load_record
from positioner.datasets.reader import Recording
from positioner.launch.inprocess import RunResult, run_in_process
from positioner.run.config import RunSpec


def _run(experiment: str, seconds: float | None, tmp: Path,
         calibration: CalibrationRecord | None = None,
         record_out: Path | None = None) -> tuple[RunResult, int, int]:
    out = tmp / f"{experiment}.mcap"
    res = run_in_process(RunSpec(experiment, duration_s=seconds, out=out),
                         calibration=calibration, record_out=record_out)
    with Recording(res.path) as r:
        n = sum(r.counts().values())
    return res, n, out.stat().st_size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="simulated duration")
    ap.add_argument("--experiment", default="hold")
    ap.add_argument("--suite", action="store_true",
                    help="the paper suite on a fitted calibration instead")
    ap.add_argument("--no-compare", action="store_true", help="skip the interpreted run")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        _run(args.experiment, 0.2, Path(tmp))  # compile or load the kernels
        if args.suite:
            fit = Path(tmp) / "sim0-fitted.toml"
            _run("calibration-scan", None, Path(tmp), record_out=fit)
            res, n, size = _run("paper", None, Path(tmp), calibration=load_record(fit, "sim0"))
        else:
            res, n, size = _run(args.experiment, args.seconds, Path(tmp))
    if args.json:
        print("JSON " + json.dumps({"speed": res.speed, "sim_s": res.sim_s}))
        return
    name = "paper suite (fitted record)" if args.suite else args.experiment
    print(f"bench_inprocess  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}")
    print(f"{name}: {res.sim_s:.1f} s simulated in {res.wall_s:.2f} s wall")
    print(f"speed: {res.speed:.1f} simulated s per wall s (aim >= 100)")
    print(f"recorded {n} messages, {size / 1e6:.1f} MB; {n / res.wall_s:,.0f} messages/s")
    if not args.no_compare:
        slow = interpreted(__file__, "--seconds", "1", "--experiment", args.experiment,
                           "--no-compare")
        print(f"interpreted (NUMBA_DISABLE_JIT=1, 1 s): {slow['speed']:.2f} simulated s per "
              f"wall s: compiled is {res.speed / slow['speed']:.0f}x faster")


if __name__ == "__main__":
    main()
