"""``positioner study``: many drawn rigs calibrated and evaluated on Dask (DESIGN.md section
10), from a spec file or the ``tolerance`` shortcut."""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from . import options as opts
from .errors import fail, user_errors

if TYPE_CHECKING:
    from positioner.study.columns import Row
    from positioner.study.results import ResultsTable
    from positioner.study.spec import StudySpec

SHORTCUT = "tolerance"
# the shortcut's spec key -> its option, for errors
FLAGS = {"params.decoder": "--decoder", "params.duration_s": "--duration",
         "params.seed": "--seed", "experiments": "--experiment",
         "stage_seeds": "--rigs/--first-seed", "scan": "--scan"}
SCHEDULER_RE = re.compile(r"(tcp|tls)://[A-Za-z0-9_.\-\[\]:]+:\d{1,5}")
STUDIES_DIR = Path("studies")


def study(
    target: Annotated[str, typer.Argument(
        help="a study spec (TOML: experiments, stage_seeds, [params], [sweep]; see the "
             "README), or `tolerance`: --rigs drawn rigs through --experiment")],
    rigs: Annotated[int | None, typer.Option(
        "--rigs", help="tolerance: how many rigs to draw (stage seeds --first-seed on)")] = None,
    experiment: opts.ExperimentStudy = None,
    first_seed: Annotated[int | None, typer.Option(
        "--first-seed", help="tolerance: the first stage seed (default 1)")] = None,
    duration: opts.DurationRun = None,
    decoder: opts.DecoderStudy = None,
    seed: opts.SeedStudy = None,
    scan: opts.ScanStudy = None,
    out: opts.OutStudy = None,
    workers: Annotated[int | None, typer.Option(
        "--workers", help="worker processes of the local cluster (default: one per core)")
    ] = None,
    scheduler: Annotated[str | None, typer.Option(
        "--scheduler", help="run on an existing Dask cluster: its scheduler, "
                            "tcp://HOST:8786")] = None,
) -> None:
    """Calibrate and evaluate many drawn rigs: each run draws its rig (a stage seed),
    calibrates it without a reference, runs the experiment on the fit and is analysed; one
    Parquet row per run, a percentile table and figures. Runs go to a local Dask cluster or to
    --scheduler; an interrupted study resumes where it stopped."""
    console = Console(stderr=True)
    spec = _spec(target, rigs, experiment, first_seed, duration, decoder, seed, scan)
    if workers is not None and scheduler is not None:
        raise fail("--workers sizes the local cluster: drop it with --scheduler")
    if workers is not None and not 1 <= workers <= 1024:
        raise fail(f"--workers {workers}: must be 1 to 1024")
    if scheduler is not None and not SCHEDULER_RE.fullmatch(scheduler):
        raise fail(f"--scheduler {scheduler!r}: must be a scheduler address such as "
                   "tcp://HOST:8786")
    from positioner.study.results import TABLE, ResultsTable

    directory = out or STUDIES_DIR / spec.name
    with user_errors():
        if directory.exists() and not directory.is_dir():
            raise ValueError(f"--out {directory}: not a directory")
        table = ResultsTable(directory / TABLE)
    _run(spec, table, workers, scheduler, console)
    _report(spec, table, directory)


def _spec(target: str, rigs: int | None, experiment: list[str] | None,
          first_seed: int | None, duration: float | None, decoder: str | None,
          seed: int | None, scan: str | None) -> StudySpec:
    from positioner.run.config import ConfigError
    from positioner.study.spec import DEFAULT_SCAN, load_spec, tolerance_spec

    from .run_config import refused

    shortcut = {"--rigs": rigs, "--experiment": experiment, "--first-seed": first_seed,
                "--duration": duration, "--decoder": decoder, "--seed": seed, "--scan": scan}
    with user_errors():
        if target != SHORTCUT:
            given = [k for k, v in shortcut.items() if v is not None]
            if given:
                raise ValueError(f"{given[0]} applies to `positioner study {SHORTCUT}`; a "
                                 f"spec sets its own runs ({target})")
            if not Path(target).is_file():
                raise ValueError(f"{target}: no such study spec (a TOML file), and not "
                                 f"`{SHORTCUT}`")
            return load_spec(target)
        if rigs is None:
            raise ValueError(f"`positioner study {SHORTCUT}` needs --rigs N")
        if not 1 <= rigs <= 100_000:
            raise ValueError(f"--rigs {rigs}: must be 1 to 100000")
        params = {k: v for k, v in (("duration_s", duration), ("decoder", decoder),
                                    ("seed", seed)) if v is not None}
        try:
            return tolerance_spec(rigs, experiment or ["step-x"], 1 if first_seed is None
                                  else first_seed, params, scan or DEFAULT_SCAN)
        except ConfigError as e:
            raise refused(e, FLAGS) from None


def _run(spec: StudySpec, table: ResultsTable, workers: int | None, scheduler: str | None,
         console: Console) -> None:
    from positioner.launch import warm
    from positioner.study.driver import StudyError, run_study

    failed = 0
    # an error is said once the bar has gone (user_errors outside it)
    with user_errors(warm.WarmError, StudyError), Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("runs{task.fields[failed]}"), TimeElapsedColumn(),
            TimeRemainingColumn(), console=console, transient=True,
            disable=not console.is_terminal) as bar:  # on a terminal (a log gets the lines)
        task = bar.add_task(spec.name, total=len(spec), failed="")

        def progress(done: int, total: int, row: Row | None) -> None:
            nonlocal failed
            if row is not None and not row["ok"]:
                failed += 1
            bar.update(task, completed=done, total=total,
                       failed=f", {failed} failed" if failed else "")

        def status(text: str) -> None:
            bar.update(task, description=text)

        if scheduler is None:  # the local workers load this machine's cache
            warm.ensure(status)
        try:
            res = run_study(spec, table, workers=workers, scheduler=scheduler,
                            progress=progress, status=status)
        except KeyboardInterrupt:
            bar.stop()
            runs = "1 run is" if len(table) == 1 else f"{len(table)} runs are"
            print(f"positioner: interrupted: {runs} in {table.path}; the same command resumes "
                  "the study", file=sys.stderr)
            raise typer.Exit(130) from None
    head = f"{spec.name}: {len(res.rows)} of {len(spec)} runs in {res.table}"
    if res.skipped:
        head += f" ({res.skipped} done before, resumed)"
    if res.ran or not res.skipped:
        head += f"; {res.ran} ran on {res.where}"
    console.print(head, soft_wrap=True)
    if res.failed:
        first = next(r for r in res.rows if not r["ok"])
        runs = "run did" if res.failed == 1 else "runs did"
        console.print(f"[yellow]{res.failed} {runs} not complete (their rows say why; "
                      f"the first: stage seed {first['stage_seed']}: {first['error']})[/yellow]",
                      soft_wrap=True)
    if res.lost:
        for line in res.lost:
            print(f"positioner: error: run {line}", file=sys.stderr)
        print(f"positioner: error: {len(res.lost)} runs were given up by Dask (not written; "
              "run the study again to retry them)", file=sys.stderr)
        raise typer.Exit(1)


def _report(spec: StudySpec, table: ResultsTable, directory: Path) -> None:
    from positioner.study.report import groups_of, render, write_outputs

    out = Console(width=None if sys.stdout.isatty() else 140)
    ids = [r.run_id for r in spec.runs]
    frame = table.frame(ids)
    frame = frame[frame["run_id"].isin(set(ids))]
    with user_errors():
        pct, written = write_outputs(frame, spec, directory)
    out.print(render(pct, groups_of(spec), f"{spec.name}: percentiles over the completed "
                     "runs (_truth: against the simulator's truth, simulation only)"))
    for path in written:
        out.print(f"written {path}")
