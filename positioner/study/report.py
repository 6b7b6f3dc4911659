"""What a study shows when it is done: the percentile table (printed with rich, saved as CSV)
and the figures, from the results table."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import pandas as pd  # type: ignore[import-untyped]  # (no pandas-stubs among the dependencies)
from rich.table import Table

from .figures import cdf_cyclic, overshoot_against
from .results import PERCENTILES, percentiles, write_percentiles
from .spec import StudySpec

PERCENTILE_FILE = "percentiles.csv"


def groups_of(spec: StudySpec) -> list[str]:
    """The columns the percentiles are taken per: the swept parameters (the drawn rigs are
    the population, not a group), and the experiment when there are several."""
    by = [k for k in spec.swept if k != "stage_seed"]
    if len({r.experiment for r in spec.runs}) > 1:
        by.insert(0, "experiment")
    return by


def _cell(v: object) -> str:
    if isinstance(v, float):
        if not math.isfinite(v):
            return "-"
        a = abs(v)
        return f"{v:.1f}" if a >= 100 else f"{v:.2f}" if a >= 1 else f"{v:.3g}"
    return str(v)


def render(table: pd.DataFrame, by: Sequence[str], title: str) -> Table:
    """The percentile table for a terminal."""
    cols = [*by, "metric", "runs", "mean", *(f"p{p}" for p in PERCENTILES), "max"]
    out = Table(*cols, title=title)
    for rec in table.to_dict("records"):
        out.add_row(*(_cell(rec.get(c, "")) for c in cols))
    return out


def write_outputs(frame: pd.DataFrame, spec: StudySpec, out_dir: Path
                  ) -> tuple[pd.DataFrame, list[Path]]:
    """The percentile table (saved) and the figures of a study's rows."""
    by = groups_of(spec)
    table = percentiles(frame, by)
    written = [write_percentiles(table, out_dir / PERCENTILE_FILE)]
    ok = frame[frame["ok"].astype(bool)] if len(frame) else frame
    if len(ok):
        cdf = cdf_cyclic(ok, out_dir / "cdf_cyclic.png", by)
        if cdf is not None:
            written.append(cdf)
        params = [k for k in spec.swept if k != "stage_seed"] or ["stage_seed"]
        for p in params:
            fig = overshoot_against(ok, p, out_dir / f"overshoot_vs_{p}.png")
            if fig is not None:
                written.append(fig)
    return table, written
