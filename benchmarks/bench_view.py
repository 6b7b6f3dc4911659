"""How far behind the bus a browser shows the rig (issue 18): ``positioner view`` (a status
panel above Rerun's web viewer) beside the Foxglove SDK's WebSocket server, in one run.

The bus carries truth, estimate and setpoint poses at 1 kHz through a real router, from a
publisher process whose ``stamp_ns`` is the wall clock less the start (``--stamps run``, as a
run's stamps start at 0) or the wall clock itself (``--stamps wall``), so the lag of anything a
browser shows is the browser's clock minus the stamp it shows (one host, one clock). With
``--run ARGS`` a real ``positioner run ARGS`` feeds the bus instead, one per view case, started
once the page (and Rerun's viewer) is up; its stamps are its source's clock, so where they start
on the wall clock is estimated (``Stamps``). The router is ``positioner router``.

- ``view``: the real ``positioner view --connect`` process; headless Debian chromium opens its
  page for ``--seconds`` (default 60); the page notes each update's wall time and the stamp it
  shows (``window.viewStats.shown``). Printed: updates per second, the lag's p50/p99/max and
  its three parts (``bus``: a sample's stamp to the view's receipt of it; ``view``: held until
  served; ``to_page``: served to drawn, the stream and the browser), the snapshots the page
  left for a newer one before its next frame (``skipped``), the view process's CPU, how old the newest sample the view holds is (its status read once a
  second, not through the browser: the bus's side), and the Rerun viewer's own time cursor
  behind the wall clock (its ``viewer_state()``, the Viewer Control API's GetStateResponse,
  read from the page). ``BENCH_VIEW_TRACE=1`` prints the view's age each second;
  ``BENCH_VIEW_ON_STALL=CMD`` runs CMD once (``$VIEW_PID`` set) when it passes 3 s, e.g.
  ``py-spy dump``, ``ss -tnpio`` and ``gdb -batch -ex 'thread apply all bt'`` of the router;
  ``BENCH_VIEW_SHOWN=FILE`` writes every update the page noted (JSON) to FILE.
- ``foxglove``: the same monitor (``nodes.monitor``) in this process feeding the Foxglove SDK's
  WebSocket server at the view's rate (20 snapshots/s, JSON); a minimal page here speaks its
  protocol (``foxglove.sdk.v1``: subscribe, binary message frames) and notes the same. The SDK
  bundles no viewer: its notebook widget loads https://embed.foxglove.dev/, which this closed
  network cannot reach, so only its transport is measured, not a Foxglove panel.

    .venv/bin/python benchmarks/bench_view.py [--seconds 60] [--stamps run|wall]
        [--cases view,foxglove,rerun] [--run 'hold --duration 60 --mode realtime']
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np

from positioner.bus.zenoh_config import free_port
from positioner.bus.zenoh_session import ZenohBus
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec
from positioner.view import CHROMIUM, CHROMIUM_ARGS

POSITIONER = str(Path(sys.executable).parent / "positioner")
NO_RERUN = "view --no-rerun (status panel only)"
FOXGLOVE = "foxglove-sdk WebSocket server"
RERUN = "view --rerun (status panel + Rerun web viewer)"


def publish(ep: str, stop: threading.Event, counts: list[int], t0_ns: int = 0) -> None:
    """Truth, estimate and setpoint at 1 kHz (paced by the wall clock), stamped with it (in a
    process of its own: beside playwright's driver in this one it fell behind)."""
    bus = ZenohBus("sim0", connect=[ep], low_latency=False)
    pubs = {c.suffix: bus.publisher(c, block=False) for c in (ch.TRUTH, ch.ESTIMATE,
                                                               ch.SETPOINT)}
    cod = {c.suffix: codec(c.message) for c in (ch.TRUTH, ch.ESTIMATE, ch.SETPOINT)}
    extra: dict[str, tuple[Any, ...]] = {ch.TRUTH.suffix: ([0.0] * 6,),
                                         ch.ESTIMATE.suffix: (3, 5, 0, 0, 0.01),
                                         ch.SETPOINT.suffix: ()}
    k, t_next = 0, time.monotonic()
    try:
        while not stop.is_set():
            stamp = time.time_ns() - t0_ns
            x = 100e-6 * np.sin(2 * np.pi * 0.5 * k * 1e-3)
            for suffix, pub in pubs.items():
                pub.put(cod[suffix].pack(stamp, k, x, 0.0, 0.0, 0.0, 0.0, 0.0, *extra[suffix]))
            k += 1
            t_next += 1e-3
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    finally:
        counts.append(k)
        bus.close()


class Stamps:
    """Where the bus's stamps start on the wall clock: known (the publisher's ``t0``) or, for a
    real run (``--run``), whose stamps are its source's own clock from its start, estimated as
    the smallest receive-minus-stamp the view reports while measured (``restart`` at the
    window's start: a run's clock starts anew after its warm-up), so that run's lags leave out
    the fastest sample's transport, ~1 ms on loopback."""

    def __init__(self, t0_ns: int | None) -> None:
        self.estimated = t0_ns is None
        self.t0_ns = 0 if t0_ns is None else t0_ns
        self._offsets: list[int] = []

    def restart(self) -> None:
        self._offsets = []

    def observe(self, status: dict[str, Any]) -> None:
        got, stamp = status.get("received_unix_ns"), status.get("stamp_ns")
        if self.estimated and got is not None and stamp is not None:
            self._offsets.append(int(got) - int(stamp))
            self.t0_ns = min(self._offsets)


def lags(shown: list[list[float]], t0_ns: int) -> dict[str, float]:
    """From [wall ms, stamp ns, ...] per update: the rate of updates and how old what they
    showed was (the stamps are the wall clock less ``t0_ns``)."""
    arr = np.array([(w, s + t0_ns) for w, s, *_ in shown if s is not None], dtype=float)
    if len(arr) < 2:
        return {"updates": float(len(arr))}
    lag = arr[:, 0] - arr[:, 1] / 1e6
    span = (arr[-1, 0] - arr[0, 0]) / 1e3
    out = {"updates": float(len(arr)), "rate_hz": (len(arr) - 1) / span,
           "lag_p50_ms": float(np.percentile(lag, 50)),
           "lag_p99_ms": float(np.percentile(lag, 99)), "lag_max_ms": float(lag.max())}
    # the view's page notes when its snapshot's newest sample came and when it was served:
    # the lag in three parts, the bus (stamp to the view), the view (held until served) and
    # the way to the page (served to shown: the stream, the browser's processes, its script)
    parts = np.array([(s + t0_ns, r, v, w * 1e6) for w, s, _, r, v in
                      (e for e in shown if len(e) == 5) if None not in (s, r, v)], dtype=float)
    if len(parts):
        for name, d in (("bus", parts[:, 1] - parts[:, 0]), ("view", parts[:, 2] - parts[:, 1]),
                        ("to_page", parts[:, 3] - parts[:, 2])):
            out[f"{name}_p50_ms"] = float(np.percentile(d, 50)) / 1e6
            out[f"{name}_p99_ms"] = float(np.percentile(d, 99)) / 1e6
    return out


def _varints(buf: bytes) -> list[int]:
    """Every varint / fixed64 value of a protobuf message, nested messages included (the
    viewer's state message is read without its schema: its time cursor is the one value
    within an hour of now, in ns, since the benchmark's timeline is the wall clock)."""
    out: list[int] = []

    def walk(b: bytes, depth: int) -> bool:
        i = 0
        while i < len(b):
            key, i = _varint(b, i)
            if key is None:
                return False
            wire = key & 7
            if wire == 0:
                v, i = _varint(b, i)
                if v is None:
                    return False
                out.append(v)
            elif wire == 1:
                if i + 8 > len(b):
                    return False
                out.append(int.from_bytes(b[i:i + 8], "little", signed=True))
                i += 8
            elif wire == 2:
                n, i = _varint(b, i)
                if n is None or i + n > len(b):
                    return False
                if depth < 8:
                    walk(b[i:i + n], depth + 1)
                i += n
            elif wire == 5:
                i += 4
            else:
                return False
        return True

    walk(buf, 0)
    return out


def _varint(b: bytes, i: int) -> tuple[int | None, int]:
    v = shift = 0
    while i < len(b):
        c = b[i]
        i += 1
        v |= (c & 0x7F) << shift
        if not c & 0x80:
            return v, i
        shift += 7
    return None, i


def rerun_cursor_lag(page: Any, t0_ns: int) -> float | None:
    """The Rerun viewer's time cursor behind the wall clock, ms (None if not readable)."""
    frame = next((f for f in page.frames if "/rerun/" in f.url), None)
    if frame is None:
        return None
    got = frame.evaluate("() => { try { return [Date.now(), "
                         "Array.from(window._handle.viewer_state())]; } catch (e) { "
                         "return String(e); } }")
    if isinstance(got, str):
        print(f"  (viewer_state: {got[:120]})", file=sys.stderr)
        return None
    if not got:
        return None
    now_ms, state = got
    now_ns = now_ms * 1e6 - t0_ns
    near = [v for v in _varints(bytes(state)) if abs(v - now_ns) < 3.6e12]
    return (now_ns - max(near)) / 1e6 if near else None


def view_held(url: str, stamps: Stamps) -> tuple[int, int | None]:
    """The wall clock now and the stamp of the newest sample the view holds (its status read
    straight, not through the page): the bus's side of the lag, whatever the browser does."""
    with urllib.request.urlopen(url + "status.json", timeout=10) as r:
        status = json.load(r)
    stamps.observe(status)
    return time.time_ns(), status.get("stamp_ns")


def watch_view(url: str, stamps: Stamps, held: list[tuple[int, int | None]],
               done: threading.Event) -> None:
    """Every second until ``done``: how old the view's newest sample is (``held``);
    ``BENCH_VIEW_TRACE=1`` prints it, ``BENCH_VIEW_ON_STALL=CMD`` runs CMD once when it passes
    3 s (``$VIEW_PID``: the view's pid, from the environment of this call's caller)."""
    on_stall = os.environ.get("BENCH_VIEW_ON_STALL")
    t0 = time.monotonic()
    while not done.wait(1.0):
        held.append(view_held(url, stamps))
        age_ms = age(*held[-1], stamps.t0_ns)
        if os.environ.get("BENCH_VIEW_TRACE"):
            print(f"  {time.monotonic() - t0:5.1f} s: the view's newest sample "
                  f"{age_ms:.0f} ms old", file=sys.stderr, flush=True)
        if on_stall and age_ms > 3000:  # once: e.g. py-spy dump of "$VIEW_PID"
            subprocess.run(on_stall, shell=True, check=False)
            on_stall = None


def age(wall_ns: int, stamp: int | None, t0_ns: int) -> float:
    return float("nan") if stamp is None else (wall_ns - t0_ns - stamp) / 1e6


def browser() -> tuple[Any, Any]:
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    args = [*CHROMIUM_ARGS, *(["--no-sandbox"] if os.geteuid() == 0 else [])]
    return pw, pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=args)


def viewer_started(page: Any) -> bool:
    frame = next((f for f in page.frames if "/rerun/" in f.url), None)
    return frame is not None and bool(frame.evaluate("() => window._handle !== undefined"))


def shown_while_fed(shown: list[list[float]]) -> list[list[float]]:
    """The page's updates up to the last that showed a new stamp (after a run ends the page
    shows its last sample, older and older: that is no lag)."""
    last = max((i for i in range(1, len(shown)) if shown[i][1] != shown[i - 1][1]), default=0)
    return shown[:last + 1]


def bench_view(ep: str, seconds: float, stamps: Stamps, rerun: bool = True,
               run: list[str] | None = None) -> dict[str, Any]:
    """The page of a ``positioner view`` process (with Rerun's viewer or without) for
    ``seconds``. With ``run`` (``positioner run`` arguments) a run of its own feeds the bus,
    started once the page (and the viewer) is up, as a person opens the page and starts a
    run; it is measured from its first sample to its end or ``seconds``."""
    import psutil

    p = subprocess.Popen([POSITIONER, "view", "--connect", ep, "--listen", "127.0.0.1:0",
                          "--rerun" if rerun else "--no-rerun"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         stdin=subprocess.DEVNULL)
    os.environ["VIEW_PID"] = str(p.pid)  # for BENCH_VIEW_ON_STALL
    pw = b = source = None
    tmp = tempfile.TemporaryDirectory(prefix="bench-view-")
    try:
        assert p.stdout is not None
        url = p.stdout.readline().split()[2]
        pw, b = browser()
        page = b.new_page(viewport={"width": 1400, "height": 900})
        page.goto(url)
        page.wait_for_function("() => window.viewStats.updates > 3", timeout=60_000)
        deadline = time.monotonic() + 120
        if run is not None:
            while rerun and not viewer_started(page) and time.monotonic() < deadline:
                time.sleep(1.0)
            source = subprocess.Popen(
                [POSITIONER, "run", *run, "--connect", ep, "--out", f"{tmp.name}/run.mcap"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
        page.wait_for_function("() => window.viewStats.last.stamp_ns !== null",
                               timeout=180_000)  # a run's first start compiles its kernels
        view_held(url, stamps)
        if rerun and run is None:  # measured once the viewer runs (its wasm compiled) with data
            while rerun_cursor_lag(page, stamps.t0_ns) is None and \
                    time.monotonic() < deadline:
                view_held(url, stamps)
                time.sleep(1.0)
        page.evaluate("() => { window.viewStats.shown = []; window.viewStats.skipped = 0; }")
        stamps.restart()
        proc = psutil.Process(p.pid)
        cpu0, t0 = proc.cpu_times(), time.monotonic()
        cursor: list[float] = []
        held: list[tuple[int, int | None]] = []  # (wall, the view's newest stamp), 1/s
        done = threading.Event()
        probe = threading.Thread(target=watch_view, args=(url, stamps, held, done), daemon=True)
        probe.start()  # apart: a read of the viewer's state can wait for its busy page
        while time.monotonic() - t0 < seconds and (source is None or source.poll() is None):
            time.sleep(1.0)
            if rerun:
                lag = rerun_cursor_lag(page, stamps.t0_ns)
                if lag is not None:
                    cursor.append(lag)
        done.set()
        probe.join(15)
        cpu1, t1 = proc.cpu_times(), time.monotonic()
        shown = page.evaluate("() => window.viewStats.shown")
        if dump := os.environ.get("BENCH_VIEW_SHOWN"):  # every update, to look at
            Path(dump).write_text(json.dumps({"t0_ns": stamps.t0_ns, "shown": shown,
                                              "held": held}))
        out = lags(shown_while_fed(shown) if source is not None else shown, stamps.t0_ns)
        # snapshots come while the page was held up and left for a newer one before a frame
        out["skipped"] = float(page.evaluate("() => window.viewStats.skipped"))
        out["view_cpu_pct"] = 100 * ((cpu1.user + cpu1.system) - (cpu0.user + cpu0.system)) / (
            t1 - t0)
        out["measured_s"] = t1 - t0
        ages = [a for w, st in held if not np.isnan(a := age(w, st, stamps.t0_ns))]
        if ages:
            out["view_held_lag_p50_ms"] = float(np.percentile(ages, 50))
            out["view_held_lag_max_ms"] = float(np.max(ages))
        if cursor:
            out["rerun_cursor_lag_p50_ms"] = float(np.percentile(cursor, 50))
            out["rerun_cursor_lag_max_ms"] = float(np.max(cursor))
            out["rerun_cursor_reads"] = float(len(cursor))
        return out
    finally:
        if b is not None:
            b.close()
        if pw is not None:
            pw.stop()
        p.terminate()
        p.communicate(timeout=20)
        if source is not None:
            source.send_signal(signal.SIGINT)  # the run stops its nodes, closes its file
            try:
                source.wait(60)
            except subprocess.TimeoutExpired:
                source.kill()
                source.wait(10)
        tmp.cleanup()


FOXGLOVE_PAGE = """<!doctype html><meta charset="utf-8"><title>foxglove ws</title><script>
window.shown = [];
const ws = new WebSocket(`ws://127.0.0.1:${new URLSearchParams(location.search).get("port")}`,
                         ["foxglove.sdk.v1"]);
ws.binaryType = "arraybuffer";
ws.onmessage = (m) => {
  if (typeof m.data === "string") {
    const j = JSON.parse(m.data);
    if (j.op === "advertise")
      ws.send(JSON.stringify({op: "subscribe", subscriptions: j.channels.map(
        (c, i) => ({id: i + 1, channelId: c.id}))}));
    return;
  }
  const v = new DataView(m.data);
  if (v.getUint8(0) !== 1) return;  // 1: message data [op][sub u32][time u64][payload]
  const s = JSON.parse(new TextDecoder().decode(new Uint8Array(m.data, 13)));
  window.shown.push([Date.now(), s.stamp_ns]);
};
</script>"""


def bench_foxglove(ep: str, seconds: float, t0_ns: int) -> dict[str, Any]:
    import foxglove

    from positioner.nodes.monitor import Monitor

    port = free_port()
    server = foxglove.start_server(name="positioner", host="127.0.0.1", port=port)
    channel = foxglove.Channel("/positioner/status", message_encoding="json")
    bus = ZenohBus("sim0", connect=[ep], low_latency=False)
    mon = Monitor(bus).start()
    stop = threading.Event()

    def bridge() -> None:  # the view's decimation: 20 snapshots a second
        while not stop.wait(0.05):
            channel.log(json.dumps(mon.snapshot()).encode())

    class Page(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            body = FOXGLOVE_PAGE.encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Page)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    th = threading.Thread(target=bridge, daemon=True)
    th.start()
    pw = b = None
    try:
        pw, b = browser()
        page = b.new_page()
        page.goto(f"http://127.0.0.1:{httpd.server_address[1]}/?port={port}")
        page.wait_for_function("() => window.shown.length > 3", timeout=60_000)
        page.evaluate("() => { window.shown = []; }")
        time.sleep(seconds)
        return lags(page.evaluate("() => window.shown"), t0_ns)
    finally:
        stop.set()
        th.join(2)
        if b is not None:
            b.close()
        if pw is not None:
            pw.stop()
        httpd.shutdown()
        mon.close()
        bus.close()
        server.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--stamps", choices=("run", "wall"), default="run",
                    help="run: stamps from 0 at the start, as a run's; wall: the wall clock")
    ap.add_argument("--cases", default="view,foxglove,rerun",
                    help="which to run, in this order: view (no Rerun), foxglove, rerun")
    ap.add_argument("--run", metavar="ARGS",
                    help="feed the bus with a real run, `positioner run ARGS` (one per case; "
                         "give it longer than --seconds: the viewer takes up to a minute to "
                         "start), e.g. 'hold --duration 240 --mode realtime'; default: 3 "
                         "synthetic pose channels at 1 kHz")
    ap.add_argument("--publish", help=argparse.SUPPRESS)  # the publisher process's endpoint
    ap.add_argument("--t0", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.publish:
        stop, counts = threading.Event(), list[int]()

        def until_stdin_ends() -> None:
            sys.stdin.read()
            stop.set()

        threading.Thread(target=until_stdin_ends, daemon=True).start()
        publish(args.publish, stop, counts, args.t0)
        print(counts[0], flush=True)
        return
    if not Path(CHROMIUM).is_file():
        sys.exit(f"{CHROMIUM} not found: apt-get install chromium")
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([POSITIONER, "router", "--listen", ep],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              stdin=subprocess.DEVNULL)
    pub = None
    results: dict[str, dict[str, Any]] = {}
    cases = args.cases.split(",")
    if bad := [c for c in cases if c not in ("view", "foxglove", "rerun")]:
        sys.exit(f"--cases: {bad[0]!r} is not one of view, foxglove, rerun")
    if args.run is not None and "foxglove" in cases:
        sys.exit("--cases: foxglove is measured on the synthetic channels only, not with --run")
    run = None if args.run is None else shlex.split(args.run)
    try:
        time.sleep(3.0)
        t0 = time.time_ns() if args.stamps == "run" else 0
        if run is None:
            pub = subprocess.Popen([sys.executable, __file__, "--publish", ep, "--t0", str(t0)],
                                   text=True, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        what = ("3 pose channels at 1 kHz on the bus" if run is None
                else f"`positioner run {args.run}` on the bus")
        print(f"bench_view {dt.datetime.now():%Y-%m-%d %H:%M} ({os.cpu_count()} cores, load "
              f"{os.getloadavg()[0]:.1f}): {args.seconds:g} s each, {what}", flush=True)
        stamps = Stamps(t0 if run is None else None)
        for case in cases:
            if case == "foxglove":
                results[FOXGLOVE] = bench_foxglove(ep, args.seconds, t0)
            else:
                results[RERUN if case == "rerun" else NO_RERUN] = bench_view(
                    ep, args.seconds, stamps if run is None else Stamps(None),
                    rerun=case == "rerun", run=run)
        print(f"load at the end {os.getloadavg()[0]:.1f}", flush=True)
    finally:
        if pub is not None:
            sent = pub.communicate("", timeout=20)[0].strip()
            print(f"published {sent} samples per channel", flush=True)
        router.terminate()
        router.wait(10)
    for name, r in results.items():
        print(f"{name}:")
        for k, v in r.items():
            print(f"  {k:26s} {v:10.1f}")
    f = results.get(FOXGLOVE, {})
    for name, r in results.items():
        if r is not f and "lag_p99_ms" in r and "lag_p99_ms" in f:
            print(f"{name} / foxglove: lag p99 {r['lag_p99_ms'] / f['lag_p99_ms']:.2f}x, "
                  f"rate {r['rate_hz'] / f['rate_hz']:.2f}x")


if __name__ == "__main__":
    main()
