"""Soak: the realtime loop with the logger and a monitor for minutes, and what it kept.

Issue 11, part 4: "A benchmark runs the realtime loop with the logger and a monitor for 30
minutes (a shorter default; --minutes to lengthen it). It prints: the latency percentiles over
time; each process's memory growth; messages published, received and recorded per channel. The
aim is zero lost and flat memory."

Starts ``positioner run hold --mode realtime --duration MIN*60`` (every node its own process
around the run's router, as a user runs it) and, once the run is up, ``positioner monitor``
against that router, its dashboard thrown away. Every ``--sample-s`` it reads the resident
memory (VmRSS) of the launcher, of each node process and of the monitor from /proc. After the
run it reads the recording:

- latency per minute from the 10 Hz ``status/loop`` windows: the median of the windows' p50,
  the largest window p99, the largest sample, and the deadline misses;
- memory per process: first (after the first minute's warm-up) and last reading, and the
  growth per minute of a least-squares line through the readings after warm-up;
- per channel: published (the publishing node's own count, from the ``run_end`` and
  ``node_counts`` events where the run wrote them), received (the logger's count, in the
  recording's ``logger_stats`` metadata), recorded (messages in the file), and the logger's
  ``seq`` gaps.

    .venv/bin/python benchmarks/bench_soak.py [--minutes 3] [--sample-s 5] [--keep DIR]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _wakeup import line as wakeup_line

from positioner.bus.zenoh_config import free_port
from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording

BIN = Path(sys.executable).parent / "positioner"
WARMUP_S = 60.0  # a process's memory from a minute after its start: imports and buffers done


def rss_kib(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def children(pid: int) -> dict[int, str]:
    """pid -> a short name of every live descendant of ``pid`` (``node source``, ...)."""
    parent: dict[int, int] = {}
    names: dict[int, str] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as f:
                ppid = int(f.read().rsplit(b")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                argv = f.read().decode(errors="replace").split("\0")
        except OSError:
            continue
        parent[int(entry)] = ppid
        names[int(entry)] = " ".join(argv[argv.index("node"):argv.index("node") + 2]) \
            if "node" in argv else os.path.basename(argv[0]) if argv else "?"
    out, todo = {}, [pid]
    while todo:
        p = todo.pop()
        for c, pp in parent.items():
            if pp == p:
                out[c] = names[c]
                todo.append(c)
    return out


def latency_by_minute(loop: dict[str, np.ndarray]) -> list[tuple[int, float, float, float, int]]:
    """(minute, p50 median us, p99 max us, max us, misses) per minute of ``status/loop``."""
    t_min = (loop["stamp_ns"] - loop["stamp_ns"][0]) // 60_000_000_000
    misses = np.asarray(loop["misses"], dtype=np.int64)
    rows = []
    for m in np.unique(t_min):
        sel = t_min == m
        idx = np.flatnonzero(sel)
        before = misses[idx[0] - 1] if idx[0] > 0 else 0
        rows.append((int(m), float(np.median(loop["latency_p50_ns"][sel])) / 1e3,
                     float(np.max(loop["latency_p99_ns"][sel])) / 1e3,
                     float(np.max(loop["latency_max_ns"][sel])) / 1e3,
                     int(misses[idx[-1]] - before)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=3.0, help="length of the run (issue: 30)")
    ap.add_argument("--sample-s", type=float, default=5.0, help="memory reading period, s")
    ap.add_argument("--keep", type=Path, help="keep the recording in this directory")
    args = ap.parse_args()
    floor = wakeup_line()  # before the run, on a quiet machine
    seconds = args.minutes * 60.0
    tmp = Path(tempfile.mkdtemp(prefix="positioner-soak-"))
    out = tmp / "soak.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    run = subprocess.Popen([str(BIN), "run", "hold", "--mode", "realtime", "--duration",
                            f"{seconds:g}", "--out", str(out), "--listen", ep],
                           stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, cwd=tmp)
    monitor: subprocess.Popen[bytes] | None = None
    readings: dict[str, list[tuple[float, int]]] = {}
    t0 = time.monotonic()
    try:
        while run.poll() is None:
            now = time.monotonic() - t0
            procs = children(run.pid)
            if monitor is None and any(n == "node source" for n in procs.values()):
                monitor = subprocess.Popen([str(BIN), "monitor", "--connect", ep,
                                            "--seconds", f"{seconds + 60:g}"],
                                           stdin=subprocess.DEVNULL,
                                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            procs[run.pid] = "launcher"
            if monitor is not None and monitor.poll() is None:
                procs[monitor.pid] = "monitor"
            for pid, name in procs.items():
                kib = rss_kib(pid)
                if kib is not None and ("node" in name or name in ("launcher", "monitor")):
                    readings.setdefault(name, []).append((now, kib))
            time.sleep(args.sample_s)
        _, stderr = run.communicate()
    finally:
        if run.poll() is None:
            run.send_signal(signal.SIGINT)
            run.wait(30)
        if monitor is not None and monitor.poll() is None:
            monitor.send_signal(signal.SIGINT)
            try:
                monitor.wait(10)
            except subprocess.TimeoutExpired:
                monitor.kill()
    print(f"bench_soak  {dt.datetime.now().isoformat(timespec='seconds')}  cpus={os.cpu_count()}"
          f"  hold --mode realtime for {args.minutes:g} min, logger and monitor running")
    print(floor)
    if run.returncode:
        print(f"the run failed ({run.returncode}): {stderr.strip().splitlines()[-1:]}")
    path = out if out.exists() else Path(f"{out}.part")
    if not path.exists():
        print("no recording")
        return
    with Recording(path) as rec:
        rig = "sim0"
        loop = rec.read(ch.key(rig, ch.LOOP))
        counts = rec.counts()
        meta = rec.metadata()
        evs = rec.json(ch.key(rig, ch.EVENTS))
    print("\nlatency per minute (status/loop windows of 100 samples):")
    print(f"{'minute':>6} {'p50 us':>8} {'p99 us':>8} {'max us':>8} {'misses':>7}")
    for m, p50, p99, mx, miss in latency_by_minute(loop):
        print(f"{m:>6} {p50:>8.0f} {p99:>8.0f} {mx:>8.0f} {miss:>7}")
    faults = [e for e in evs if e.get("type") in ("fault", "safe_state", "resumed")]
    commands = counts.get(ch.key(rig, ch.CURRENTS), 0)
    print(f"\ncommands recorded: {commands} of {counts.get(ch.key(rig, ch.HALL), 0)} samples; "
          f"faults, safe states and resumptions: {len(faults)}")
    for e in faults[:10]:
        d = e.get("detail") or {}
        print(f"  {e.get('stamp_ns', 0) / 1e9:9.3f} s  {e.get('node')}: {e.get('type')}"
              f"  {d.get('reason', '')}")
    if len(faults) > 10:
        print(f"  ... {len(faults) - 10} more")
    print("\nmemory per process (VmRSS, MiB), from each process's own start: a minute in, at "
          "the end, and the growth after that first minute")
    by_minute: dict[str, dict[int, float]] = {}
    for name, rs in sorted(readings.items()):
        t_start = rs[0][0]
        arr = np.array([(t - t_start, k) for t, k in rs], dtype=float)
        by_minute[name] = {int(t // 60): k / 1024 for t, k in arr}
        late = arr[arr[:, 0] >= WARMUP_S]
        if late.shape[0] < 2:
            late = arr
        slope = float(np.polyfit(late[:, 0] / 60, late[:, 1] / 1024, 1)[0]) \
            if late.shape[0] >= 2 else float("nan")
        print(f"  {name:<18} {late[0, 1] / 1024:7.1f} {late[-1, 1] / 1024:7.1f}  "
              f"{slope:+.2f} MiB/min")
    minutes = sorted({m for v in by_minute.values() for m in v})
    print("  minute " + " ".join(f"{n.removeprefix('node '):>10}" for n in by_minute))
    for m in minutes:
        print(f"  {m:>6} " + " ".join(f"{v[m]:>10.1f}" if m in v else f"{'-':>10}"
                                      for v in by_minute.values()))
    published: dict[str, int] = {}
    for e in evs:
        if e.get("type") in ("run_end", "node_counts"):
            for k, n in ((e.get("detail") or {}).get("published") or {}).items():
                published[k] = published.get(k, 0) + int(n)
    stats = {t: json.loads(v) for t, v in meta.get("logger_stats", {}).items()}
    print("\nper channel: published (by its node), received (logger), recorded (file), gaps")
    for topic in sorted(counts):
        suffix = ch.split_key(topic)[1]
        s = stats.get(topic, {})
        pub = published.get(suffix)
        print(f"  {suffix:<18} {pub if pub is not None else '-':>9} "
              f"{s.get('count', '-'):>9} {counts[topic]:>9} {s.get('gaps', '-'):>5}")
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, args.keep / path.name)
        print(f"\nrecording kept: {args.keep / path.name}")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
