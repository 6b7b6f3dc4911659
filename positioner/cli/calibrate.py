"""``positioner calibrate``: scan, fit the Hall calibration, write the record, report."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from . import options as opts
from .errors import fail, user_errors
from .run import calibration_lines
from .run_config import build, on_off

if TYPE_CHECKING:
    from positioner.run.config import RunConfig

# config key -> option of `positioner calibrate`, for errors
FLAGS = {
    "run.target": "--scan", "run.seed": "--seed", "run.decoder": "--decoder",
    "run.rig": "--rig", "run.out": "--recording", "run.stage_seed": "--stage-seed",
    "calibration.out": "--out", "network.connect": "--connect",
}


def calibrate(
    from_: Annotated[Path | None, typer.Option(
        "--from", help="refit offline from this recording's calibration scan instead of "
                       "scanning")] = None,
    out: opts.OutCalibrate = None,
    rig: opts.Rig = opts.DEFAULT_RIG,
    stage_seed: opts.StageSeedCalibrate = 0,
    truth: opts.TruthCalibrate = "on",
    in_process: opts.InProcessCalibrate = False,
    plot: opts.PlotCalibrate = None,
    scan: opts.ScanCalibrate = "calibration-scan",
    decoder: opts.DecoderCalibrate = "quadrature",
    seed: opts.SeedCalibrate = 0,
    recording: opts.RecordingCalibrate = None,
    connect: opts.ConnectCalibrate = None,
) -> None:
    """Calibrate the Hall sensors without a reference: scan the platen (closed loop on the
    datasheet record), fit omega and offsets (eqs. 2-5), the section factors (eqs. 6-7) and
    a richer model (gain, offset, placement, rotation, height per sensor), write the record
    and print the fit report."""
    console = Console(stderr=True)
    if from_ is not None and (in_process or recording is not None):
        raise fail("--from refits a recording: drop --in-process/--recording")
    # the scan's run config (with --from, its checks of --out, --rig and --connect)
    cfg = build({
        "run": {"target": scan, "seed": seed, "decoder": decoder, "rig": rig,
                "out": recording, "truth": on_off("--truth", truth),
                "mode": "in-process" if in_process else "lockstep", "stage_seed": stage_seed},
        "calibration": {"out": out},
        "network": {"connect": connect},
    }, FLAGS)
    if from_ is not None:
        path, record_path = _refit(from_, out, rig, console)
        if connect:
            _publish(record_path, rig, connect, console)
    else:
        path, record_path = _scan(cfg, console)
    _report(path, record_path, rig, plot, console)


def _progress(console: Console) -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                    TextColumn("{task.completed:.1f}/{task.total:.1f} s"),
                    TimeRemainingColumn(), console=console, transient=True)


def _scan(cfg: RunConfig, console: Console) -> tuple[Path, Path]:
    from positioner.calibration.record import datasheet_record
    from positioner.calibration.store import RECORDS_DIR
    from positioner.launch.inprocess import run_in_process
    from positioner.run.schedule import is_scan
    from positioner.stage.params import NOMINAL

    spec = cfg.run
    scan, rig, out = spec.target, spec.rig, cfg.calibration.out
    with user_errors():
        _, exps = spec.experiments()
        if not any(is_scan(e) for e in exps):
            raise ValueError(f"--scan {scan}: not a calibration scan (its figures must "
                             "include \"calibration\")")
    console.print(f"scanning with {scan} on the datasheet record ({spec.decoder} decoder, "
                  f"stage seed {spec.stage_seed}, truth {'on' if spec.truth else 'off'})")
    with _progress(console) as bar:
        task = bar.add_task(scan, total=1.0)

        def progress(done: float, total: float) -> None:
            bar.update(task, completed=done, total=total)

        def status(text: str) -> None:
            bar.update(task, description=text)

        from positioner.launch import warm
        with user_errors(warm.WarmError):
            warm.ensure(status)
        if spec.mode == "in-process":
            with user_errors():
                res = run_in_process(spec, calibration=datasheet_record(rig, NOMINAL),
                                     record_out=out, records_dir=RECORDS_DIR,
                                     progress=progress, status=status)
            path, fitted = res.path, res.fitted
            if not fitted:
                raise fail(f"the calibration fit failed (recording {path}); refit with "
                           f"`positioner calibrate --from {path}`")
            record_path = fitted[-1]
        else:
            from positioner.launch.launcher import LaunchError, launch

            from .run import _progress_events
            with user_errors(LaunchError):
                lres = launch(cfg.updated({"calibration": {"records_dir": RECORDS_DIR}}),
                              progress=progress, on_event=_progress_events(status))
            bar.stop()
            path = lres.path
            for line in calibration_lines(lres.calibrations):
                console.print(line)
            if not lres.ok:
                print(f"positioner: error: {'; '.join(lres.problems) or 'the scan failed'}"
                      f" (recording: {path})", file=sys.stderr)
                raise typer.Exit(1)
            files = [e["detail"].get("file") for e in lres.calibrations
                     if e.get("type") == "calibration_fitted"]
            if not files or not files[-1]:
                raise fail(f"the calibration fit failed (recording {path}); refit with "
                           f"`positioner calibrate --from {path}`")
            record_path = Path(files[-1])
    console.print(f"recorded the scan to {path}")
    console.print(f"calibration record written to {record_path}")
    return path, record_path


def _refit(src: Path, out: Path | None, rig: str, console: Console) -> tuple[Path, Path]:
    from positioner.calibration.scans import refit
    from positioner.calibration.store import RECORDS_DIR, record_name, write_record
    from positioner.stage.params import NOMINAL

    with user_errors():
        if not src.exists():
            raise ValueError(f"{src}: no such file")
        name = record_name(rig)
        with console.status(f"refitting from {src}") as st:
            record, _ = refit(src, NOMINAL, name, rig, progress=lambda t: st.update(t))
        target = out or RECORDS_DIR / f"{name}.toml"
        write_record(record, target)
    console.print(f"calibration record written to {target}")
    return src, target


def _publish(record_path: Path, rig: str, endpoint: str, console: Console) -> None:
    from positioner.bus.protocol import BusError
    from positioner.bus.zenoh_session import ZenohBus
    from positioner.calibration.record import load_record
    from positioner.datasets import channels as ch
    from positioner.datasets.codec import encode_json

    with user_errors(BusError):
        record = load_record(record_path, rig)
        with ZenohBus(rig, connect=[endpoint]) as bus:
            bus.put(ch.CALIBRATION, encode_json(record.to_dict() | {"stamp_ns": 0}))
    console.print(f"published {record.name} on {ch.key(rig, ch.CALIBRATION)} via {endpoint}")


def _report(path: Path, record_path: Path, rig: str, plot: Path | None,
            console: Console) -> None:
    from positioner.analysis.cyclic import decoding_errors
    from positioner.calibration.record import datasheet_record, load_record
    from positioner.calibration.report import error_table, fit_tables
    from positioner.calibration.scans import scan_from_recording
    from positioner.stage.params import NOMINAL

    out = Console(width=None if sys.stdout.isatty() else 120)
    with user_errors():
        record = load_record(record_path, rig)
        for table in fit_tables(record):
            out.print(table)
        sheet = datasheet_record(rig, NOMINAL)
        with console.status("scoring the fit against the simulator's truth") as st:
            errors = []
            for dec in ("quadrature", "paper"):
                errors += decoding_errors(path, {"datasheet": sheet.params(dec),
                                                 record.name: record.params(dec)},
                                          decoders=(dec,), rig=rig,
                                          progress=lambda t: st.update(t))
        if errors:
            out.print(error_table(errors, "Cyclic decoding error over the scan, before "
                                          "(datasheet) and after (fitted), against truth/pose "
                                          "(100 Hz low-pass, mean removed)"))
        else:
            out.print("no truth/pose in the recording (a real rig, or --truth off): the fit "
                      "is not scored")
        if plot is not None:
            from positioner.calibration.plots import write_plots

            scan, _, _ = scan_from_recording(path, rig)
            for f in write_plots(scan, record, plot):
                out.print(f"plot written to {f}")
