"""``positioner run``: run an experiment or a suite and print the paper-vs-measured table."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from .errors import fail, user_errors

if TYPE_CHECKING:
    from positioner.pipelines.runner import RunResult

DECODERS = ("paper", "quadrature")  # positioner.control.controller.DECODERS (checked in tests)


def run(
    experiment: Annotated[str, typer.Argument(
        help="experiment or suite name (see `positioner experiments`), or a TOML file")] = "paper",
    in_process: Annotated[bool, typer.Option(
        "--in-process", help="run every node in this process over the in-memory bus")] = False,
    out: Annotated[Path | None, typer.Option(
        "--out", help="MCAP file to write (default runs/<name>-<UTC time>.mcap)")] = None,
    seed: Annotated[int, typer.Option("--seed", help="noise seed (same seed, same run)")] = 0,
    decoder: Annotated[str, typer.Option(
        "--decoder", help="Hall decoder: paper (Section III) or quadrature (better)")] =
        "quadrature",
    duration: Annotated[float | None, typer.Option(
        "--duration", help="override the experiment's duration, s")] = None,
    rig: Annotated[str, typer.Option("--rig", help="rig name in the key space")] = "sim0",
    truth: Annotated[bool, typer.Option(
        "--truth/--no-truth", help="publish the simulator's truth/pose")] = True,
) -> None:
    """Run the pipeline on the simulated stage, record the run to MCAP, print the summary."""
    from positioner.pipelines.runner import RunSpec, run_in_process

    console = Console(stderr=True)
    if decoder not in DECODERS:
        raise fail(f"--decoder {decoder!r}: choose one of {', '.join(DECODERS)}")
    if not in_process:
        raise fail("only --in-process runs exist yet; the Zenoh pipeline is issue 3")
    with user_errors():
        spec = RunSpec(experiment, seed=seed, decoder=decoder, duration_s=duration, rig=rig,
                       out=out, truth=truth, mode="in-process")
        spec.experiments()  # validate before anything is written
        if out is not None and out.suffix != ".mcap":
            raise ValueError(f"--out {out}: the recording must be a .mcap file")
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                  TextColumn("{task.completed:.1f}/{task.total:.1f} s simulated"),
                  TimeRemainingColumn(), console=console, transient=True) as bar:
        task = bar.add_task(f"{experiment} ({decoder})", total=1.0)

        def progress(done: float, total: float) -> None:
            bar.update(task, completed=done, total=total)

        with user_errors():
            result = run_in_process(spec, progress=progress)
    report(result, console)


def report(result: "RunResult", console: Console) -> None:
    from .summary import print_summary

    console.print(f"recorded {result.path} ({result.sim_s:.1f} s simulated in "
                  f"{result.wall_s:.1f} s: {result.speed:.1f}x real time)")
    gaps = {t: s["gaps"] for t, s in result.stats.items() if s.get("gaps")}
    if gaps:
        console.print(f"[yellow]seq gaps in the recording: {gaps}[/yellow]")
    print_summary(result.path)


def experiments() -> None:
    """List the shipped experiments and suites."""
    from positioner.pipelines.experiments import Suite, list_experiments, load_experiment

    table = Table("name", "kind", "paper", "duration", "description")
    for name in list_experiments():
        e = load_experiment(name)
        if isinstance(e, Suite):
            table.add_row(name, "suite", "", "", f"{e.description}: {', '.join(e.experiments)}")
        else:
            table.add_row(name, "experiment", e.paper_ref, f"{e.duration_s:g} s", e.description)
    Console().print(table)
