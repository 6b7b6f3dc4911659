"""``positioner analyze LOG.mcap``: the report of one recording, and its exports.

The table (or ``--json``) goes to stdout, as it always has; what else was written (figures,
an ``.rrd``, Parquet files) is reported on stderr, one line each, and under ``"outputs"`` in
the JSON. Every output place is tried before the recording is read, so a bad ``--plot`` or
``--parquet`` directory is one error line at once, not after a minute of reading.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from . import options as opts
from .errors import user_errors

if TYPE_CHECKING:
    from rich.progress import Progress

    from positioner.analysis.measure import Measured
    from positioner.datasets.codec import Json
    from positioner.datasets.reader import Recording

LARGE_BYTES = 32 * 1024 * 1024  # a progress bar from this size on (smaller files take < 1 s)

ProgressFn = Callable[[float, float], None]


class Stages:
    """One transient progress bar on stderr across the named stages of a command; each stage
    fills its share of the bar through the ``(done, total)`` callback it hands out. Without a
    terminal, or for a small file, it draws nothing."""

    def __init__(self, stages: list[str], show: bool) -> None:
        self._names = stages
        self._bar: Progress | None = None
        self._current = ""
        if show:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                                 TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(),
                                 console=Console(stderr=True), transient=True)
            self._task = self._bar.add_task(stages[0] if stages else "", total=len(stages))

    def __enter__(self) -> Stages:
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()

    def note(self, text: str) -> None:
        """Say what the current stage is doing (e.g. the file it just wrote)."""
        if self._bar is not None:
            self._bar.update(self._task, description=f"{self._current}: {text}")

    def stage(self, name: str) -> ProgressFn:
        """Start stage ``name``; its callback maps (done, total) into the stage's share."""
        i = self._names.index(name)
        self._current = name
        bar = self._bar
        if bar is None:
            return lambda done, total: None
        bar.update(self._task, description=name, completed=i)

        def update(done: float, total: float) -> None:
            frac = min(max(done / total, 0.0), 1.0) if total > 0 else 0.0
            bar.update(self._task, completed=i + frac)

        return update


def show_progress(path: Path) -> bool:
    """A bar for a large file, and only where someone can see it."""
    try:
        large = path.stat().st_size >= LARGE_BYTES
    except OSError:
        return False
    if not large:
        return False
    from rich.console import Console

    return Console(stderr=True).is_terminal


def check_input(path: Path) -> None:
    """The errors of a recording path a user can cause, as one-line ValueErrors."""
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: is a directory, not a recording (.mcap)")


def writable_dir(path: Path, what: str, label: str | None = None) -> Path:
    """Create ``path`` if needed and prove a file can be written in it (root ignores mode
    bits, so asking ``os.access`` is not enough). Errors name ``label`` (default: the path)."""
    label = label or f"{what} {path}"
    if path.exists() and not path.is_dir():
        raise ValueError(f"{label}: {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".positioner-probe-"):
            pass
    except OSError as e:
        raise ValueError(f"{label}: cannot write in {path} ({e.strerror or e})") from None
    return path


def writable_file(path: Path, what: str) -> Path:
    if path.is_dir():
        raise ValueError(f"{what} {path}: is a directory; give a file name")
    writable_dir(path.parent, what, f"{what} {path}")
    return path


def analyze(
    log: Annotated[Path, typer.Argument(help="recording (.mcap, or a truncated .mcap.part)")],
    as_json: opts.JsonAnalyze = False,
    plot: opts.PlotAnalyze = None,
    rerun: opts.RerunAnalyze = None,
    parquet: Annotated[Path | None, typer.Option(
        "--parquet", help="write one Parquet file per sample channel into this directory "
                          "(sensors-hall.parquet, estimate-pose.parquet, ...)")] = None,
) -> None:
    """The report of one recording: what each experiment shows, each channel's messages, the
    paper-vs-measured table; optionally its figures, a Rerun file and Parquet tables."""
    from positioner.analysis.paper import paper_table
    from positioner.datasets.reader import Recording

    with user_errors():
        check_input(log)
        if plot is not None:
            writable_dir(plot, "--plot")
        if parquet is not None:
            writable_dir(parquet, "--parquet")
        if rerun is not None:
            writable_file(rerun, "--rerun")
            if rerun.suffix != ".rrd":
                raise ValueError(f"--rerun {rerun}: the Rerun file must end in .rrd")
        rec = Recording(log)
    names = ["reading and measuring"] + (["figures"] if plot else []) + \
        (["Rerun export"] if rerun else []) + (["Parquet"] if parquet else [])
    lines: list[str] = []
    outputs: dict[str, object] = {}
    with rec, Stages(names, show_progress(log)) as stages:
        if rec.truncated:
            # one line, before the work: the figures below are of what the file holds
            print(f"positioner: warning: {log} is truncated (a killed logger's file?): "
                  f"analysing what it holds; `positioner recover {log} OUT.mcap` writes "
                  f"a finalised copy", file=sys.stderr)
        stages.stage("reading and measuring")
        with user_errors():
            try:
                table = paper_table(rec)
            except ValueError as e:
                _nothing_salvageable(log, rec)
                if "corrupt" not in str(e):
                    raise
                raise ValueError(f"{e}; `positioner recover {log} OUT.mcap` copies what is "
                                 "intact") from None
            damage = _nothing_salvageable(log, rec)
        if damage:
            table.damage = damage
            print(f"positioner: warning: {damage_line(log, damage, rec.start_ns())}",
                  file=sys.stderr)
        if rec.repaired():
            at = ", ".join(str(o) for o in rec.repaired())
            print(f"positioner: warning: {log}: one wrong byte repaired in the chunk at offset "
                  f"{at} (its CRC said where, recompression confirmed it); the file is "
                  f"unchanged, `positioner recover {log} OUT.mcap` writes a mended copy",
                  file=sys.stderr)
        if plot is not None:
            stages.stage("figures")
            files = _plots(log, plot, stages, table.measured)
            outputs["plots"] = [str(f) for f in files]
            lines.append(f"figures: {len(files)} written to {plot}"
                         + (f" ({', '.join(f.name for f in files)})" if files else ""))
        if rerun is not None:
            counts = _rerun(log, rerun, stages.stage("Rerun export"))
            outputs["rerun"] = {"file": str(rerun), "counts": counts}
            every = counts.get("decimation", 1)
            lines.append(f"rerun: {rerun} written ("
                         + ", ".join(f"{v} {k}" for k, v in counts.items() if k != "decimation")
                         + (f"; a long recording: each series the min and max of every {every}"
                            " samples" if every > 1 else "") + ")")
        if parquet is not None:
            written = _parquet(rec, table.rig, parquet, stages.stage("Parquet"))
            outputs["parquet"] = {str(p): n for p, n in written.items()}
            lines.append(f"parquet: {len(written)} files written to {parquet} ("
                         + ", ".join(f"{p.name} {n} rows" for p, n in written.items()) + ")")
        if rec.undecodable:
            lines.append(f"warning: {rec.undecodable} sample payloads did not decode and "
                         "were skipped")
    if as_json:
        doc = table.to_json()
        if outputs:
            doc["outputs"] = outputs
        print(json.dumps(doc, indent=2))
    else:
        from rich.console import Console

        Console(width=None if sys.stdout.isatty() else 120).print(table.render())
    for line in lines:
        print(f"positioner: {line}", file=sys.stderr)


def _nothing_salvageable(log: Path, rec: Recording) -> list[Json]:
    """The recording's damage; a ValueError when it is damaged and nothing of it is left."""
    damage = rec.damage()
    if damage and not any(rec.counts().values()):
        reasons = ", ".join(sorted({d["reason"] for d in damage}))
        raise ValueError(f"{log}: nothing salvageable: {len(damage)} damaged chunk"
                         f"{'' if len(damage) == 1 else 's'} ({reasons}) gave back no message")
    return damage


def damage_line(log: Path, damage: list[Json], start_ns: int) -> str:
    """``LOG: N damaged chunks read around: K of their messages kept, L lost (where, per
    topic)``; times in s from the recording's first log time."""
    kept = sum(d["kept"] for d in damage)
    lost = [d["lost"] for d in damage]
    lost_text = "an unknown number" if None in lost else str(sum(lost))
    spans: dict[str, list[tuple[int, int]]] = {}
    for d in damage:
        for topic, t in d["topics"].items():
            spans.setdefault(topic.split("/", 2)[-1], []).append((t["from_ns"], t["to_ns"]))
    where = ", ".join(f"{name} " + " & ".join(f"{(a - start_ns) / 1e9:.3f}-{(b - start_ns) / 1e9:.3f} s"
                                              for a, b in ranges)
                      for name, ranges in spans.items())
    n = len(damage)
    return (f"{log}: {n} damaged chunk{'' if n == 1 else 's'} read around: {kept} of "
            f"{'its' if n == 1 else 'their'} messages kept (those salvage vouches for), "
            f"{lost_text} lost ({where}); `positioner recover {log} OUT.mcap` writes a "
            "finalised copy")


def _plots(log: Path, out_dir: Path, stages: Stages, measured: Measured) -> list[Path]:
    """The figures (``analysis.figures.write_all``, with the report's measurement: a long
    hold's noise is not streamed twice); the bar names each file as it lands."""
    with user_errors(ImportError):
        from positioner.analysis.figures import write_all

        return list(write_all(log, out_dir, progress=lambda name: stages.note(name),
                              measured=measured))


def _rerun(log: Path, rrd: Path, progress: ProgressFn) -> dict[str, int]:
    with user_errors(ImportError):
        from positioner.analysis.rerun_view import export_recording

        return export_recording(log, rrd, progress=progress)


def _parquet(rec: Recording, rig: str, out_dir: Path, progress: ProgressFn) -> dict[Path, int]:
    """One Parquet file per sample channel of ``rig``, named after the key below the rig
    (``sensors/hall`` -> ``sensors-hall.parquet``); each written to a temporary name and
    renamed, so a file there is always whole. Returns file -> rows."""
    from positioner.datasets import channels as ch
    from positioner.datasets.frames import write_parquet
    from positioner.datasets.schema import SPECS

    topics = []
    for topic, message in sorted(rec.topics().items()):
        with contextlib.suppress(ValueError):  # topics outside positioner/<rig>/ are not ours
            r, suffix = ch.split_key(topic)
            if r == rig and message in SPECS:
                topics.append((topic, suffix))
    written: dict[Path, int] = {}
    for i, (topic, suffix) in enumerate(topics):
        out = out_dir / f"{suffix.replace('/', '-')}.parquet"
        with user_errors(ImportError), _temporary(out) as tmp:
            written[out] = write_parquet(rec, topic, tmp)  # a row group per few chunks
        progress(i + 1, len(topics))
    return written


@contextlib.contextmanager
def _temporary(out: Path) -> Iterator[Path]:
    """A temporary name beside ``out``, renamed onto it on success and removed on failure."""
    tmp = out.with_name(f".{out.name}.{os.getpid()}.part")
    try:
        yield tmp
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)


__all__ = ["Stages", "analyze", "check_input", "show_progress", "writable_dir", "writable_file"]
