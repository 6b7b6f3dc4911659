"""One recording as the catalog holds it: a row of what the run was (from the MCAP's ``run``,
``config`` and ``calibration`` metadata records) and its figures (from its ``metrics``
record, ``record.py``).

A recording without a ``metrics`` record -- a killed logger's ``.part``, a copy made by
``positioner recover`` of one, a recording of an older version -- has its figures measured
once from its data (the same report, ``analysis.paper.report``) when it is indexed; the row
says which (``metrics_from``: ``metadata``, ``computed`` or ``none``).

The state of a recording: ``truncated`` (no summary and footer: a ``.part``, or a file cut
short), ``recovered`` (finalised, but not by the run's logger: a ``recovered`` record, which
``positioner recover`` writes in its copy, a ``rescued`` one, of what a full disk refused,
or no ``logger_stats`` record, which the logger writes as it closes), ``complete``, or
``unreadable`` (not an MCAP file the reader opens; the row's ``note`` says why).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.schema import SPECS

from . import record as rc

SUFFIXES = (".mcap", ".mcap.part")  # what a folder of recordings holds


def is_recording(path: Path) -> bool:
    return path.is_file() and path.name.endswith(SUFFIXES)


@dataclass
class Entry:
    """A recording's row in the catalog (``store.RUN_COLUMNS`` in this order) and figures."""

    file: str  # the file's name in its folder
    size: int
    mtime_ns: int
    state: str = "unreadable"
    experiment: str | None = None
    experiments: list[str] = field(default_factory=list)
    start_time: _dt.datetime | None = None
    duration_s: float | None = None
    mode: str | None = None
    seed: int | None = None
    stage_seed: int | None = None
    rig: str | None = None
    rig_driver: str | None = None
    calibration: str | None = None
    decoder: str | None = None
    overshoot_pct: float | None = None
    rise_ms: float | None = None
    settling_ms: float | None = None
    noise_rms_um: float | None = None
    cyclic_rms_um: float | None = None
    messages: int | None = None
    channels: list[str] = field(default_factory=list)  # the rig's sample channels in it
    package_version: str | None = None
    metrics_from: str = "none"
    note: str = ""
    metrics: list[rc.Metric] = field(default_factory=list)

    def row(self) -> tuple[object, ...]:
        from .store import RUN_COLUMNS

        return tuple(getattr(self, name) for name, _ in RUN_COLUMNS)


def entry(path: str | os.PathLike[str], *, measure: bool = True) -> Entry:
    """The catalog entry of one recording. Its figures come from its ``metrics`` record, else
    (``measure``) from its data. Never raises for a bad file: the entry says so."""
    path = Path(path)
    st = path.stat()
    out = Entry(file=path.name, size=st.st_size, mtime_ns=st.st_mtime_ns)
    try:
        rec = Recording(path)
    except (ValueError, OSError) as e:
        out.note = _line(e)
        return out
    with rec:
        meta = rec.metadata()
        out.state = ("truncated" if rec.truncated or path.name.endswith(".part") else
                     "recovered" if "recovered" in meta or "rescued" in meta or
                     ("run" in meta and "logger_stats" not in meta) else "complete")
        out.messages = sum(rec.counts().values())
        _describe(out, meta)
        out.channels = _channels(rec, out.rig)
        if rc.NAME in meta:
            try:
                _figures(out, rc.RunMetrics.from_record(meta[rc.NAME]))
                out.metrics_from = "metadata"
            except ValueError as e:
                out.note = _line(e)
        if out.metrics_from == "none" and measure:
            _measure(out, rec)
    return out


def _measure(out: Entry, rec: Recording) -> None:
    from positioner.analysis.paper import report

    try:
        got = rc.run_metrics(report(rec))
    except (ValueError, OSError) as e:
        out.note = _line(e)
        return
    _figures(out, got)
    out.metrics_from = "computed"


def _line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _int(text: str | None) -> int | None:
    try:
        return int(text) if text not in (None, "") else None
    except ValueError:
        return None


def _channels(rec: Recording, rig: str | None) -> list[str]:
    """The sample channels (numeric, with a Parquet view) of the run's rig it holds."""
    topics = rec.topics()
    return [c.suffix for c in ch.CHANNELS if rig is not None and c.message in SPECS
            and ch.key(rig, c) in topics]


def _describe(out: Entry, meta: dict[str, dict[str, str]]) -> None:
    run, cfg = meta.get("run", {}), meta.get("config", {})
    out.experiment = run.get("experiment")
    try:
        names = json.loads(run.get("experiments", "[]"))
    except ValueError:
        names = []
    out.experiments = [str(n) for n in names] if isinstance(names, list) else []
    start = _int(run.get("start_ns"))
    if start is not None:
        out.start_time = _dt.datetime.fromtimestamp(start / 1e9, _dt.UTC)
    out.mode, out.rig, out.decoder = cfg.get("mode"), cfg.get("rig"), cfg.get("decoder")
    out.rig_driver = cfg.get("rig_driver")
    out.seed, out.stage_seed = _int(cfg.get("seed")), _int(cfg.get("stage_seed"))
    out.calibration = meta.get("calibration", {}).get("name")
    out.package_version = run.get("package_version")


def _figures(out: Entry, got: rc.RunMetrics) -> None:
    out.duration_s = got.duration_s
    if got.calibration:
        out.calibration = got.calibration
    for name, v in got.headline.items():
        setattr(out, name, v)
    out.metrics = got.metrics


__all__ = ["SUFFIXES", "Entry", "entry", "is_recording"]
