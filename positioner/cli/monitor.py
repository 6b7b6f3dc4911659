"""``positioner monitor``: a read-only live view of a run, from any machine that reaches the
router (``nodes/monitor.py``)."""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from . import options as opts
from .errors import fail, user_errors

if TYPE_CHECKING:  # the command imports them when it runs (a fast --help)
    from rich.console import RenderableType

    from positioner.datasets.events import Json
    from positioner.nodes.monitor import Monitor


def monitor(
    connect: opts.ConnectMonitor = opts.DEFAULT_CONNECT,
    rig: opts.Rig = opts.DEFAULT_RIG,
    user: opts.UserMonitor = None,
    password_file: opts.PasswordFile = None,
    tls_ca: opts.TlsCa = None,
    tls_cert: opts.TlsCertMonitor = None,
    tls_key: opts.TlsKey = None,
    rerun: opts.RerunMonitor = False,
    rerun_save: Annotated[Path | None, typer.Option(
        "--rerun-save", help="write the Rerun stream to FILE.rrd (no screen needed)")] = None,
    once: Annotated[bool, typer.Option(
        "--once", help="print one snapshot and exit (with --json: for scripts and tests)")] =
        False,
    as_json: opts.JsonMonitor = False,
    wait: Annotated[float, typer.Option(
        "--wait", help="--once: wait up to this long for a pose, s")] = 5.0,
    seconds: opts.Seconds = None,
    rate: Annotated[float, typer.Option(
        "--rate", help="dashboard refreshes per second")] = 4.0,
) -> None:
    """Watch a run: nodes alive, the experiment, pose, setpoint and tracking error per axis,
    loop latency and misses, recent events, the calibration in use. Read-only: it only
    subscribes and queries, and never slows the loop (it keeps the newest samples)."""
    from positioner.bus.protocol import BusError
    from positioner.bus.security import client_overrides
    from positioner.bus.zenoh_session import ZenohBus
    from positioner.nodes.monitor import Monitor

    if rerun and rerun_save is not None:
        raise fail("give --rerun (a viewer) or --rerun-save FILE.rrd, not both")
    if once and (rerun or rerun_save is not None):
        raise fail("--once prints one snapshot; drop --rerun/--rerun-save")
    if as_json and not once:
        raise fail("--json goes with --once (the live view is a dashboard)")
    if not 0.2 <= rate <= 30:
        raise fail(f"--rate {rate:g}: allowed 0.2 to 30 per second")
    if rerun_save is not None and rerun_save.suffix != ".rrd":
        raise fail(f"--rerun-save {rerun_save}: the file must end in .rrd")
    with user_errors(BusError):
        auth = client_overrides(user, password_file, tls_ca, tls_cert, tls_key)
        bus = ZenohBus(rig, connect=[connect], config_overrides=auth, low_latency=False)
    mon = None
    try:
        mon = Monitor(bus).start()
        if once:
            mon.wait_for(lambda s: s["pose"] is not None and s["loop"] is not None, wait)
            snap = mon.snapshot()
            if as_json:
                print(json.dumps(snap), flush=True)
            else:
                from rich.console import Console
                Console().print(_render(snap, connect))
            if snap["pose"] is None and not snap["nodes"]:
                print(f"positioner: monitor: nothing alive on rig {rig!r} at {connect}",
                      file=sys.stderr)
            return
        _live(mon, connect, rate, seconds, rerun, rerun_save)
    finally:
        if mon is not None:
            mon.close()
        bus.close()


def _live(mon: Monitor, connect: str, rate: float, seconds: float | None, rerun: bool,
          rerun_save: Path | None) -> None:
    from rich.console import Console
    from rich.live import Live

    from positioner.nodes.monitor import stream_to_rerun

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    sink = None
    if rerun or rerun_save is not None:
        from positioner.analysis.rerun_view import RerunSink
        from positioner.stage.params import NOMINAL
        with user_errors():
            sink = RerunSink(recording_id=f"monitor-{time.strftime('%Y%m%dT%H%M%S')}",
                             spawn=rerun, save=rerun_save)
            sink.scene(NOMINAL)
    end = None if seconds is None else time.monotonic() + seconds
    console = Console(stderr=False)
    seen_events = 0
    try:
        with Live(_render(mon.snapshot(), connect), console=console, refresh_per_second=rate,
                  transient=False, screen=False) as live:
            while not stop.wait(1.0 / rate):
                snap = mon.snapshot()
                live.update(_render(snap, connect))
                if sink is not None:
                    seen_events = stream_to_rerun(mon, sink, snap, seen_events)
                if end is not None and time.monotonic() >= end:
                    break
    finally:
        if sink is not None:
            sink.close()
            if rerun_save is not None:
                print(f"wrote {rerun_save}", file=sys.stderr)


def _render(snap: Json, connect: str) -> RenderableType:
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    from positioner.nodes.monitor import AXES, UNITS

    head = Text()
    head.append(f"positioner monitor  rig {snap['rig']} at {connect}\n", style="bold")
    nodes = snap["nodes"]
    head.append("nodes: " + (", ".join(nodes) if nodes else "none alive") + "\n",
                style="green" if nodes else "red")
    exp = snap["experiment"]
    head.append("experiment: " + (f"{exp.get('name')} ({exp.get('state')})" if exp
                                  else "unknown (none started since the monitor joined)") + "\n")
    cal = snap["calibration"]
    if cal:
        rms = cal.get("residual_rms")
        head.append(f"calibration: {cal.get('name')}" + (" (in use)" if cal.get("in_use") else "")
                    + (f", residual rms {rms:.3g}" if isinstance(rms, float) else "")
                    + (f"; newer on the bus: {cal['published']}" if cal.get("published") else "")
                    + "\n")
    else:
        head.append("calibration: unknown\n")
    lp = snap["loop"]
    if lp:
        style = "red" if lp["misses"] else "green"
        head.append(f"loop: {lp['samples']} samples, {lp['misses']} missed "
                    f"({100 * lp['miss_fraction']:.2f} %), latency p50 {lp['latency_p50_us']:.0f}"
                    f" / p99 {lp['latency_p99_us']:.0f} / max {lp['latency_max_us']:.0f} us\n",
                    style=style)
    else:
        head.append("loop: no status yet\n")
    table = Table(title=f"pose from {snap['pose_from'] or '-'}; error = setpoint - estimate; "
                        "decoder error = estimate - truth", expand=False)
    table.add_column("axis")
    for col in ("pose", "setpoint", "estimate", "error", "decoder error"):
        table.add_column(col, justify="right")
    for a in AXES:
        k = f"{a}_{UNITS[a]}"

        def cell(part: str, k: str = k) -> str:
            v = snap[part]
            return "-" if v is None else f"{v[k]:.2f}"

        table.add_row(f"{a} ({UNITS[a]})", cell("pose"), cell("setpoint"), cell("estimate"),
                      cell("error"), cell("decoder_error"))
    evs = Table(title="recent events", expand=False)
    evs.add_column("t (s)", justify="right")
    evs.add_column("node")
    evs.add_column("event")
    for e in snap["events"][-8:]:
        detail = json.dumps(e["detail"])
        evs.add_row(f"{e['stamp_ns'] * 1e-9:.3f}", str(e["node"]),
                    f"{e['type']} {detail if len(detail) < 70 else detail[:67] + '...'}")
    return Group(head, table, evs)
