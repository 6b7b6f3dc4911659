"""Speed of ``positioner analyze`` against the stock mcap decode of the same file (issue 10:
the whole analysis of a 60 s ``hold`` in at most 1/10 of the time the stock reader takes only
to decode it; DESIGN.md section 7: the read path at least 10x the stock reader).

Writes two ``hold`` recordings with the project's own in-process runner (``run_in_process``,
as ``positioner run hold --in-process`` does; the datasheet calibration record): 60 s, and
``--minutes`` (default 10), in a temporary directory removed at the end. For each it prints,
side by side:

(a) decoded messages per second of our read path -- ``Recording.read`` of every fixed-layout
    channel and ``Recording.json`` of the JSON ones -- against mcap's
    ``make_reader(f, decoder_factories=[mcap_protobuf DecoderFactory(), a JSON factory])
    .iter_decoded_messages()`` over every message (protobuf objects, each touched once);
(b) the wall time of the whole ``positioner analyze FILE --json`` process (a subprocess: the
    interpreter start, the imports, reading, measuring and printing all count) against the
    stock decode alone, as a ratio (aim for the 60 s hold: <= 0.10).

The stock decode runs once per file (a 10-minute hold takes it ~1.5 min on this 2-core VM),
our read path and the analyze process are the best of ``--repeat`` runs. The analyze process
is also split into the interpreter start (``python -c pass``), the imports of the CLI and the
analysis stack (``python -c 'import ...'``) and the analysis in process, so a regression can
be placed.

    .venv/bin/python benchmarks/bench_analyze.py [--minutes 10] [--repeat 3]
        [--file FILE.mcap ...]   (analyse these recordings instead of writing the holds)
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
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from positioner.datasets.reader import Recording
from positioner.datasets.schema import SPECS

# what `positioner analyze` imports before it reads (main.py builds the `analyze` app only)
IMPORTS = "import positioner.cli.main, positioner.cli.analyze, positioner.analysis.paper"


class _JsonDecoderFactory(McapDecoderFactory):
    """The stock reader has no JSON decoder; this is the one line any user writes."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], Any] | None:
        return json.loads if message_encoding == "json" else None


def _best(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _write_hold(tmp: Path, seconds: float) -> tuple[Path, float]:
    from positioner.launch.inprocess import run_in_process
    from positioner.run.config import RunSpec

    res = run_in_process(RunSpec("hold", duration_s=seconds, out=tmp / f"hold-{seconds:g}s.mcap"))
    return res.path, res.wall_s


def _ours(path: Path) -> int:
    n = 0
    with Recording(path) as rec:
        for topic, message in rec.topics().items():
            if message in SPECS:
                n += len(rec.read(topic)["log_time_ns"])
            elif message.startswith("json:"):
                n += len(rec.json(topic))
    return n


def _stock(path: Path) -> int:
    n = 0
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), _JsonDecoderFactory()])
        for _schema, _channel, _message, decoded in reader.iter_decoded_messages():
            n += decoded is not None
    return n


def _cli() -> list[str]:
    """The console script a user runs (else the module form the launcher uses)."""
    exe = Path(sys.executable).parent / "positioner"
    found = str(exe) if exe.exists() else shutil.which("positioner")
    return [found] if found else [sys.executable, "-m", "positioner.cli.main"]


def _process(argv: list[str]) -> float:
    t0 = time.perf_counter()
    done = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                          check=False, timeout=1800)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited {done.returncode}: {done.stderr.strip()}")
    return wall


def _in_process_analysis(path: Path, repeat: int) -> float | None:
    try:
        from positioner.analysis import paper
    except ImportError:
        return None
    analyse = getattr(paper, "report", None) or getattr(paper, "paper_table", None)
    return None if analyse is None else _best(lambda: analyse(path), repeat)


def measure(label: str, path: Path, repeat: int) -> dict[str, Any]:
    size = path.stat().st_size
    with Recording(path) as rec:
        messages = sum(rec.counts().values())
    t_ours = _best(lambda: _ours(path), repeat)
    t0 = time.perf_counter()
    n_stock = _stock(path)
    t_stock = time.perf_counter() - t0
    if n_stock != messages:
        raise RuntimeError(f"{path}: the stock reader decoded {n_stock} of {messages} messages")
    cli = _cli()
    t_analyze = min(_process([*cli, "analyze", str(path), "--json"]) for _ in range(repeat))
    return {"label": label, "messages": messages, "mb": size / 1e6, "ours_s": t_ours,
            "stock_s": t_stock, "analyze_s": t_analyze,
            "in_process_s": _in_process_analysis(path, repeat)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0,
                    help="length of the long hold recording (default 10)")
    ap.add_argument("--repeat", type=int, default=3, help="best of N for our side (default 3)")
    ap.add_argument("--file", type=Path, action="append", default=[],
                    help="analyse this recording instead of writing the holds (repeatable)")
    args = ap.parse_args()
    print(f"bench_analyze  {dt.datetime.now().isoformat(timespec='seconds')}  "
          f"cpus={os.cpu_count()}  load={os.getloadavg()[0]:.2f}")
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-analyze-") as tmp:
        if args.file:
            files = [(p.name, p) for p in args.file]
        else:
            from positioner.launch import warm

            warm.ensure(lambda text: print(text, "...", flush=True))
            files = []
            for seconds in (60.0, args.minutes * 60.0):
                path, wall = _write_hold(Path(tmp), seconds)
                label = f"hold {seconds:g} s" if seconds < 120 else f"hold {seconds / 60:g} min"
                print(f"wrote {label}: {seconds:g} s simulated in {wall:.1f} s wall "
                      f"({seconds / wall:.0f}x real time), {path.stat().st_size / 1e6:.1f} MB",
                      flush=True)
                files.append((label, path))
        for label, path in files:
            results.append(measure(label, path, args.repeat))
        t_start = _best(lambda: _process([sys.executable, "-c", "pass"]), args.repeat)
        t_imports = _best(lambda: _process([sys.executable, "-c", IMPORTS]), args.repeat)

    print()
    print(f"{'recording':<14}{'messages':>11}{'MB':>7} | {'read path':>12}{'stock':>11}"
          f"{'ratio':>7} | {'analyze':>9}{'stock decode':>14}{'analyze/stock':>15}")
    print(f"{'':<14}{'':>11}{'':>7} | {'msg/s':>12}{'msg/s':>11}{'':>7} | {'process s':>9}"
          f"{'s':>14}{'':>15}")
    for r in results:
        print(f"{r['label']:<14}{r['messages']:>11,}{r['mb']:>7.1f} | "
              f"{r['messages'] / r['ours_s']:>12,.0f}{r['messages'] / r['stock_s']:>11,.0f}"
              f"{r['stock_s'] / r['ours_s']:>6.0f}x | {r['analyze_s']:>9.2f}{r['stock_s']:>14.1f}"
              f"{r['analyze_s'] / r['stock_s']:>15.3f}")
    print()
    for r in results:
        inproc = (f", the analysis in process {r['in_process_s']:.2f} s"
                  if r["in_process_s"] is not None else "")
        print(f"{r['label']}: read path {r['ours_s'] * 1e3:.0f} ms against the stock decode "
              f"{r['stock_s']:.1f} s ({r['stock_s'] / r['ours_s']:.0f}x, aim >= 10x); the "
              f"analyze process {r['analyze_s']:.2f} s = 1/{r['stock_s'] / r['analyze_s']:.1f} "
              f"of the stock decode{inproc}")
    print(f"of every analyze process: interpreter start {t_start * 1e3:.0f} ms, its imports "
          f"(python -c '{IMPORTS}') {t_imports * 1e3:.0f} ms including that start")
    short = [r for r in results if r["label"] == "hold 60 s"]
    if short:
        r = short[0]
        print(f"issue 10 (analyze <= 1/10 of the stock decode of a 60 s hold): "
              f"{r['analyze_s']:.2f} s against {r['stock_s']:.1f} s -> "
              f"{r['analyze_s'] / r['stock_s']:.3f} (aim <= 0.100)")


if __name__ == "__main__":
    main()
