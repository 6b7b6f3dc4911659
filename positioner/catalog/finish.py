"""The end of a run's recording: its figures written into it, then the catalog told.

``finish(writer)`` is what the run's logger (the logger node, the in-process runner: both
close through ``nodes.logger_logic.LoggerLogic``) calls instead of ``writer.close()``. With
every chunk on disk, the ``.part`` is read back and measured (``analysis.paper.report``, as
``positioner analyze`` does), the figures go in as the ``metrics`` metadata record
(``record``), the file is finalised, and its row enters ``catalog.duckdb`` beside it. Neither
a figure that cannot be measured nor a busy catalog costs the recording: each is a warning
line (``positioner runs`` enters a recording the catalog missed, measuring it then).
"""

from __future__ import annotations

import sys
from pathlib import Path

from positioner.analysis.report import Report, save_report
from positioner.datasets.mcap_io import RunWriter

from . import record as rc


def finish(writer: RunWriter, report_to: Path | None = None, *, catalog: bool = True
           ) -> tuple[Path, Report | None]:
    """Measure, finalise and catalogue ``writer``'s recording; returns its path and its
    report (None when it could not be measured), which the run's summary shows rather than
    measure the file again; with ``report_to``, the report is also left in that file
    (``save_report``: a launched run's logger, for its launcher). ``catalog`` False: not
    entered in the catalog (a scratch recording, removed after, as a study's runs are). A
    write error (a full disk) is raised as ``writer.close()`` raises it."""
    writer.flush()  # every chunk in the .part, readable
    rep: Report | None = None
    try:
        from positioner.analysis.paper import report

        rep = report(writer.part_path)
        figures: dict[str, str] | None = rc.run_metrics(rep).to_record()
    except Exception as e:  # noqa: BLE001 - the recording matters more than its figures
        text = str(e).strip().splitlines()
        print(f"positioner: warning: {writer.path.name}: no metrics record "
              f"({text[0] if text else type(e).__name__})", file=sys.stderr)
        figures = rep = None
    if figures is not None:
        writer.metadata(rc.NAME, figures)
    path = writer.close()
    if rep is not None:
        # the same messages, now in the finalised file: the report of it
        rep.path, rep.truncated = path, False
        if report_to is not None:
            try:
                save_report(rep, report_to)
            except Exception as e:  # noqa: BLE001 - the summary then measures the file itself
                print(f"positioner: warning: {path.name}: report not handed over ({e})",
                      file=sys.stderr)
    if catalog:
        from .store import record_run

        record_run(path)
    return path, rep


def measured(path: str | Path) -> dict[str, str]:
    """The ``metrics`` record of a recording (complete or a ``.part``)."""
    from positioner.analysis.paper import report

    return rc.run_metrics(report(path)).to_record()


__all__ = ["finish", "measured"]
