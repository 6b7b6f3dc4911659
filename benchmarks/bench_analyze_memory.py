"""Peak memory of ``positioner analyze`` against the length of a hold (issue 17 item 6: a
30-minute hold, 1.8 M samples per channel, analysed in bounded memory).

Writes in-process ``hold`` recordings of the given lengths (``run_in_process``, as
``positioner run hold --in-process --duration S`` does: the lockstep loop in this process)
into a temporary folder removed at the end, or uses ``--dir`` (its ``hold-<M>min.mcap``
files, written if missing and kept). Then, per recording, in a fresh interpreter each (so
the peak RSS is that run's own; VmHWM, as bench_catalog): ``positioner analyze FILE --json``
(the table's figures, stdout discarded), its wall time and peak RSS beside the file size,
then the same with ``--plot DIR`` (the PNGs) and with ``--rerun FILE.rrd`` (the size of the
``.rrd``), written into a temporary folder removed after each; and per output, the ratio of
the longest one's peak RSS to the shortest's and to the 5-minute one's. ``--outputs``
chooses among json, plot, rerun. ``--experiment step-x`` measures a long experiment whose
setpoint moves instead (its eight steps, then home held to the end: read in windows, but
held whole, issue 17 item 6 b). ``--code DIR`` runs another checkout's code (e.g. main's,
for the figures before).

    .venv/bin/python benchmarks/bench_analyze_memory.py [--minutes 1 5 30] [--dir DIR]
        [--outputs json plot rerun] [--experiment hold]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_STEP = """
import json, sys, time
from positioner.cli.main import main
sys.argv = ["positioner", "analyze", sys.argv[1], "--json", *sys.argv[2:]]
t0 = time.perf_counter()
try:
    main()
except SystemExit as e:
    if e.code:
        raise
wall = time.perf_counter() - t0
# VmHWM, not ru_maxrss: Linux carries the parent's peak across fork and exec into ru_maxrss
hwm = next(int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM:"))
print(json.dumps({"seconds": wall, "rss_mb": hwm / 1024}), file=sys.stderr)
"""


def _analyze(path: Path, code: Path | None, output: str) -> dict[str, float]:
    """``analyze PATH --json`` (with ``--plot``/``--rerun`` into a temporary folder, for
    ``output`` plot/rerun) in a fresh interpreter: seconds, peak RSS (MB), what it wrote (MB)."""
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = str(code)
    with tempfile.TemporaryDirectory(prefix="bench-analyze-out-") as out_dir:
        target = Path(out_dir) / ("figures" if output == "plot" else "run.rrd")
        extra = {"json": [], "plot": ["--plot", str(target)],
                 "rerun": ["--rerun", str(target)]}[output]
        # run from the scratch folder: ``python -c`` puts the working directory first on
        # sys.path, and a checkout's own ``positioner/`` there would shadow ``--code``
        out = subprocess.run([sys.executable, "-c", _STEP, str(path.resolve()), *extra],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                             check=True, env=env, cwd=out_dir)
        got: dict[str, float] = json.loads(out.stderr.strip().splitlines()[-1])
        files = [target] if target.is_file() else list(target.glob("*")) if target.exists() \
            else []
        got["wrote_mb"] = sum(f.stat().st_size for f in files) / 1e6
        got["files"] = len(files)
    return got


def _write(path: Path, minutes: float, experiment: str) -> float:
    from positioner.launch.inprocess import run_in_process
    from positioner.run.config import RunSpec

    t0 = time.perf_counter()
    run_in_process(RunSpec(experiment, duration_s=minutes * 60, out=path))
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[1.0, 5.0, 30.0])
    ap.add_argument("--dir", type=Path, help="keep (and reuse) the recordings in this folder")
    ap.add_argument("--code", type=Path, help="analyse with this checkout's code (PYTHONPATH)")
    ap.add_argument("--experiment", default="hold", help="the shipped experiment to record")
    ap.add_argument("--outputs", nargs="+", choices=("json", "plot", "rerun"),
                    default=["json", "plot", "rerun"])
    args = ap.parse_args()
    tmp = None
    if args.dir is None:
        tmp = folder = Path(tempfile.mkdtemp(prefix="bench-analyze-memory-"))
    else:
        folder = args.dir
        folder.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    print(f"bench_analyze_memory {dt.date.today()}: in-process (lockstep) {args.experiment} "
          f"runs in {folder}; "
          f"load {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}"
          + (f"; code {args.code}" if args.code else ""))
    rows: dict[str, dict[float, dict[str, float]]] = {o: {} for o in args.outputs}
    what = {"json": "analyze --json", "plot": "  with --plot", "rerun": " with --rerun"}
    try:
        for m in sorted(args.minutes):
            path = folder / f"{args.experiment}-{m:g}min.mcap"
            made = ""
            if not path.exists():
                made = f", written in {_write(path, m, args.experiment):.0f} s"
            print(f"  {m:>4g} min {args.experiment}: {path.stat().st_size / 1e6:7.0f} MB{made}", flush=True)
            for o in args.outputs:
                got = _analyze(path, args.code, o)
                rows[o][m] = got
                wrote = (f"; wrote {got['files']:.0f} PNGs, {got['wrote_mb']:.1f} MB" if o == "plot"
                         else f"; wrote {got['wrote_mb']:.0f} MB" if o == "rerun" else "")
                print(f"      {what[o]}: {got['seconds']:6.1f} s, peak RSS "
                      f"{got['rss_mb']:6.0f} MB{wrote}", flush=True)
        for o, by in rows.items():
            lo, hi = min(by), max(by)
            ratios = [f"{hi:g} min / {lo:g} min {by[hi]['rss_mb'] / by[lo]['rss_mb']:.2f}x"]
            if 5.0 in by and 5.0 not in (lo, hi):
                ratios.append(f"{hi:g} min / 5 min {by[hi]['rss_mb'] / by[5.0]['rss_mb']:.2f}x")
            print(f"  peak RSS ratio, {what[o].strip()}: " + ", ".join(ratios))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
