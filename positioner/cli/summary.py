"""Print the paper-vs-measured table of a recording and write it as JSON beside it."""

from __future__ import annotations

import sys
from pathlib import Path

from rich.console import Console

from positioner.analysis.paper import paper_table
from positioner.analysis.report import Report, write_json


def print_summary(path: Path, console: Console | None = None,
                  table: Report | None = None) -> Path:
    """The table of ``path``: ``table`` where the run's logger measured it as it closed the
    file (``catalog.finish``: the figures of its metrics record), else measured now."""
    console = console or Console(width=None if sys.stdout.isatty() else 120)
    if table is None or Path(table.path) != path:
        table = paper_table(path)
    console.print(table.render())
    out = write_json(table, path)
    console.print(f"paper table written to {out}")
    return out
