"""The report of a recording, with the paper-vs-measured table as one view of it (DESIGN.md
section 7).

``report(path)`` measures every experiment of the recording (``measure``), judges those that
reproduce one of the paper's figures against the paper's claims (``criteria``), and adds the
loop design of the model once (``criteria.loop_design_rows``). Only the recording is read:
``estimate/pose``, ``setpoint/pose``, ``truth/pose`` where the simulator wrote it,
``status/loop``, the ``events`` that delimit the experiments and the ``calibration`` records.
"""

from __future__ import annotations

import os
from collections.abc import Iterable

from positioner.datasets.reader import Recording

from .criteria import loop_design_rows, paper_rows
from .measure import measure
from .report import Report, Row


def report(path: str | os.PathLike[str] | Recording, rig: str | None = None) -> Report:
    """The report of a recording (complete or truncated)."""
    own = not isinstance(path, Recording)
    rec = Recording(path) if not isinstance(path, Recording) else path
    try:
        measured = measure(rec, rig)
        rows: list[Row] = []
        for e in measured.experiments:
            rows += paper_rows(e, measured.decoder)
        return Report(path=rec.path, measured=measured, rows=rows,
                      model_rows=loop_design_rows(), truncated=rec.truncated,
                      undecodable=rec.undecodable)
    finally:
        if own:
            rec.close()


# the paper table is the report's paper view; the old names stay for scripts that use them
PaperTable = Report
paper_table = report


def paper_tables(paths: Iterable[str | os.PathLike[str]]) -> list[Report]:
    return [report(p) for p in paths]


__all__ = ["PaperTable", "Report", "paper_table", "paper_tables", "report"]
