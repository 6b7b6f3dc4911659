"""``positioner analyze LOG.mcap``: the report of one recording."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from .errors import user_errors


def analyze(
    log: Annotated[Path, typer.Argument(help="recording (.mcap, or a truncated .mcap.part)")],
    as_json: Annotated[bool, typer.Option("--json", help="print JSON instead of a table")] =
        False,
) -> None:
    """Paper-vs-measured figures of one recording."""
    from positioner.analysis.paper import paper_table

    with user_errors():
        if not log.exists():
            raise ValueError(f"{log}: no such file")
        table = paper_table(log)
    if as_json:
        print(json.dumps(table.to_json(), indent=2))
    else:
        Console(width=None if sys.stdout.isatty() else 120).print(table.render())
