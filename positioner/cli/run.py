"""``positioner run``: run an experiment or a suite and print the paper-vs-measured table."""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from . import options as opts
from .errors import fail, user_errors
from .run_config import build, on_off

if TYPE_CHECKING:  # the event's vocabulary loads numpy: imported when an event comes
    from positioner.analysis.report import Report
    from positioner.datasets import events
    from positioner.datasets.seq_stats import SeqCounts

# config key -> option of `positioner run`, for errors
FLAGS = {
    "run.target": "EXPERIMENT", "run.seed": "--seed", "run.stage_seed": "--stage-seed",
    "run.decoder": "--decoder", "run.duration_s": "--duration", "run.rig": "--rig",
    "run.rig_driver": "--rig-driver",
    "run.out": "--out", "run.mode": "--mode", "source.watchdog_ms": "--watchdog-ms",
    "controller.tilt_gain": "--tilt-gain", "network.listen": "--listen",
    "network.connect": "--connect", "network.router_config": "--router-config",
    "network.loop_link": "--loop-link", "network.loop_spin_us": "--loop-spin-us",
    "network.publish_batch": "--publish-batch", "calibration.record": "--calibration",
}


def run(
    experiment: Annotated[str, typer.Argument(
        help="experiment or suite name (see `positioner experiments`), or a TOML file")] = "paper",
    in_process: opts.InProcessRun = False,
    out: opts.OutRun = None,
    seed: opts.SeedRun = 0,
    stage_seed: opts.StageSeedRun = 0,
    decoder: opts.DecoderRun = "quadrature",
    duration: opts.DurationRun = None,
    rig: opts.Rig = opts.DEFAULT_RIG,
    rig_driver: opts.RigDriverRun = "sim",
    truth: opts.TruthRun = "on",
    mode: opts.ModeRun = "lockstep",
    listen: opts.ListenRun = None,
    connect: opts.Connect = None,
    router_config: Annotated[Path | None, typer.Option(
        "--router-config", help="the router's config (users, roles, TLS; see `positioner "
                                "router --help`): for the router this run starts with --listen, "
                                "or the nodes' credentials with --connect")] = None,
    calibration: opts.CalibrationRun = None,
    watchdog_ms: opts.WatchdogRun = 20.0,
    tilt_gain: opts.TiltGainRun = None,
    loop_link: opts.LoopLinkRun = "unix",
    loop_spin_us: opts.LoopSpinUs = None,
    publish_batch: opts.PublishBatch = None,
) -> None:
    """Run the pipeline on the simulated stage, record the run to MCAP, print the summary.

    Every node runs as its own process over Zenoh unless --in-process is given."""
    from positioner.launch.inprocess import run_in_process

    console = Console(stderr=True)
    if in_process and mode != "lockstep":
        raise fail("--in-process runs in lockstep without a router: drop --mode")
    cfg = build({
        "run": {"target": experiment, "seed": seed, "stage_seed": stage_seed,
                "decoder": decoder, "duration_s": duration, "rig": rig, "out": out,
                "rig_driver": rig_driver,
                "truth": on_off("--truth", truth),
                "mode": "in-process" if in_process else mode},
        "source": {"watchdog_ms": watchdog_ms},
        "controller": {"tilt_gain": tilt_gain},
        "network": {"listen": listen, "connect": connect, "router_config": router_config,
                    "loop_link": loop_link, "loop_spin_us": loop_spin_us,
                    "publish_batch": publish_batch},
        "calibration": {"record": calibration},
    }, FLAGS)
    with user_errors():
        from positioner.calibration.store import RECORDS_DIR, choose_record
        from positioner.nodes.rig import check_driver
        from positioner.run.schedule import asks_to_calibrate

        check_driver(rig_driver)  # found (not loaded: no simulator in this process)

        if not in_process:  # the router config and the nodes' login, before anything starts
            from positioner.launch.launcher import login
            login(cfg)
        choice = choose_record(rig, cfg.calibration.record, stage_seed=stage_seed)
        first = choice.record.is_datasheet and asks_to_calibrate(experiment)
        cfg = cfg.updated({"run": {"calibrate_first": first},
                           "calibration": {"record": choice.path,
                                           "records_dir": RECORDS_DIR}})
        spec = cfg.run
        spec.experiments()  # validate before anything starts or is written
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                  TextColumn("{task.completed:.1f}/{task.total:.1f} s simulated"),
                  TimeRemainingColumn(), console=console, transient=True) as bar:
        task = bar.add_task(f"{experiment} ({decoder}, {spec.mode})", total=1.0)

        def progress(done: float, total: float) -> None:
            bar.update(task, completed=done, total=total)

        def status(text: str) -> None:
            bar.update(task, description=text)

        if in_process:
            from positioner.launch import warm
            with user_errors(warm.WarmError):
                warm.ensure(status)
            with user_errors():
                result = run_in_process(spec, progress=progress, calibration=choice.record,
                                        records_dir=RECORDS_DIR, status=status)
            console.print(f"recorded {result.path} ({result.sim_s:.1f} s simulated in "
                          f"{result.wall_s:.1f} s: {result.speed:.1f}x real time)")
            for f in result.fitted:
                console.print(f"calibration record written to {f}")
            path, stats, measured = result.path, result.stats, result.report
        else:
            from positioner.launch.launcher import LaunchError, launch
            with user_errors(LaunchError):
                res = launch(cfg, progress=progress, on_event=_progress_events(status),
                             status=status)
            path, stats, measured = res.path, {}, res.report
            if not res.ok:
                bar.stop()
                # one line (plain print: rich would wrap it at the console width), naming the
                # recording that is left, complete up to the stop or a readable .part
                problems = res.problems or ["the run did not produce a recording"]
                where = ""
                if path.exists():
                    where = (f" (recording up to the stop: {path})" if path.suffix == ".mcap"
                             else f" (truncated recording, readable: {path})")
                print(f"positioner: error: {'; '.join(problems)}{where}", file=sys.stderr)
                raise typer.Exit(1)
            console.print(f"recorded {path} ({res.sim_s:.1f} s simulated in {res.wall_s:.1f} s:"
                          f" {res.speed:.1f}x real time, {mode} over Zenoh)")
            for w in res.warnings:
                console.print(f"[yellow]warning: {w}[/yellow]")
            if res.loop:
                console.print(_loop_line(res.loop))
            for line in calibration_lines(res.calibrations):
                console.print(line)
    # which record the run decoded with (after the run: an error must stay the only line)
    if first:
        console.print(f"calibration: {experiment} began with the calibration scan (no record "
                      f"for rig {rig}); the experiments after it ran on its fit")
    else:
        console.print(f"calibration: {choice.how}")
        if choice.warning:
            console.print(f"[yellow]warning: {choice.warning}[/yellow]")
    report(path, stats, console, measured)


def _progress_events(status: Callable[[str], None]) -> Callable[[events.Json], None]:
    """The run's events as progress text: which experiment runs, and the calibration fit."""
    from positioner.datasets.events import detail_of

    def on_event(e: events.Json) -> None:
        d = detail_of(e)
        if e.get("type") == "experiment_start":
            status(f"{d.get('name', '')}")
        elif e.get("type") == "experiment_end" and "calibration" in (d.get("figures") or []):
            status("fitting the calibration")
    return on_event


def calibration_lines(evs: list[events.Json]) -> list[str]:
    """One line per calibration fit of a run (a written record, or why there is none)."""
    from positioner.datasets.events import detail_of

    out = []
    for e in evs:
        d = detail_of(e)
        if e.get("type") == "calibration_fitted":
            out.append(f"calibration {d.get('name')} fitted from {d.get('scan')}"
                       + (f", written to {d['file']}" if d.get("file") else ""))
        else:
            out.append(f"[yellow]calibration failed: {d.get('reason')}[/yellow]")
    return out


def _loop_line(loop: dict[str, int]) -> str:
    samples, misses = loop.get("samples", 0), loop.get("misses", 0)
    head = f"loop: {samples} samples, {misses} deadline misses"
    late = loop.get("late_applied", 0)
    if late:
        head += f" ({late} commands applied late, at arrival)"
    if samples and misses >= samples:
        return head + "; no command arrived before its deadline"
    us = {k: loop.get(k, 0) / 1e3 for k in ("latency_p50_ns", "latency_p99_ns",
                                             "latency_p999_ns", "latency_max_ns")}
    return (f"{head}; sample-to-command latency (commands in time) p50 "
            f"{us['latency_p50_ns']:.0f} us, p99 {us['latency_p99_ns']:.0f} us, "
            f"p99.9 {us['latency_p999_ns']:.0f} us, max {us['latency_max_ns']:.0f} us")


def _alarms(path: Path) -> list[str]:
    """Faults and safe states the recording's events hold, one line each."""
    from positioner.datasets.reader import Recording

    try:
        with Recording(path) as rec:
            topic = next((t for t in rec.topics() if t.endswith("/events")), None)
            evs = rec.json(topic) if topic else []
    except (OSError, ValueError):
        return []
    out = []
    for e in evs:
        if e.get("type") in ("fault", "safe_state"):
            d = e.get("detail") or {}
            why = d.get("reason", "") if isinstance(d, dict) else str(d)
            out.append(f"{e.get('type')} from {e.get('node')} at "
                       f"{int(e.get('stamp_ns', 0)) / 1e9:.3f} s: {why}")
    return out


def report(path: Path, stats: Mapping[str, SeqCounts], console: Console,
           measured: Report | None = None) -> None:
    """What the run left: its seq gaps and alarms, then its table (``measured``: the
    logger's report of the file, so it is not measured twice)."""
    from .summary import print_summary

    gaps = {t: s["gaps"] for t, s in stats.items() if s.get("gaps")}
    if gaps:
        console.print(f"[yellow]seq gaps in the recording: {gaps}[/yellow]")
    for line in _alarms(path):
        console.print(f"[yellow]{line}[/yellow]")
    print_summary(path, table=measured)


def experiments() -> None:
    """List the shipped experiments and suites."""
    from positioner.run.experiments import Suite, list_experiments, load_experiment

    table = Table("name", "kind", "paper", "duration", "description")
    for name in list_experiments():
        e = load_experiment(name)
        if isinstance(e, Suite):
            table.add_row(name, "suite", "", "", f"{e.description}: {', '.join(e.experiments)}")
        else:
            table.add_row(name, "experiment", e.paper_ref, f"{e.duration_s:g} s", e.description)
    Console().print(table)
