"""A study's results: one Parquet table, a row per run (its inputs, then its metrics), and
the percentile table of its metrics.

The table is written whole after every run (a temporary name, then a rename), so at any
moment it is a complete Parquet file of the runs done so far: a study that is stopped keeps
every finished run, and on a restart the runs whose rows are there are not run again. Rows
are keyed by the run's identity (``run_id``); a second row of one run is dropped.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd  # type: ignore[import-untyped]  # (no pandas-stubs among the dependencies)

from positioner.atomic import write_text

from .columns import METRICS, STATUS, TIMINGS, Row

TABLE = "runs.parquet"
PERCENTILES = (5, 50, 90, 95)


class ResultsTable:
    """The rows of a study's table, read from ``path`` if it exists."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._rows: dict[str, Row] = {}
        if path.exists():
            try:
                frame = pd.read_parquet(path)
            except (OSError, ValueError) as e:  # pyarrow's errors are both
                raise ValueError(f"{path}: not a study's results table "
                                 f"({' '.join(str(e).split())})") from None
            if "run_id" not in frame.columns:
                raise ValueError(f"{path}: not a study's results table (no run_id column)")
            for rec in frame.to_dict("records"):
                self._rows[str(rec["run_id"])] = {str(k): v for k, v in rec.items()}

    def __contains__(self, run_id: object) -> bool:
        return run_id in self._rows

    def __len__(self) -> int:
        return len(self._rows)

    def add(self, row: Row) -> bool:
        """Add a run's row and rewrite the table; False (nothing written) if the run has one
        already."""
        key = str(row["run_id"])
        if key in self._rows:
            return False
        self._rows[key] = row
        self.write()
        return True

    def rows_of(self, ids: Iterable[str]) -> list[Row]:
        return [self._rows[i] for i in ids if i in self._rows]

    def frame(self, order: Sequence[str] | None = None) -> pd.DataFrame:
        """The table as a DataFrame: the rows of ``order`` first, in that order, then any
        others (runs of an earlier version of the spec) as they came."""
        ids = list(self._rows)
        if order is not None:
            first = [i for i in order if i in self._rows]
            ids = first + [i for i in ids if i not in set(first)]
        frame = pd.DataFrame([self._rows[i] for i in ids])
        return frame[[c for c in _columns(frame.columns)]] if len(frame) else frame

    def write(self, order: Sequence[str] | None = None) -> Path:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp",
                                   dir=self.path.parent)
        os.close(fd)
        try:
            self.frame(order).to_parquet(tmp, index=False)
            os.chmod(tmp, 0o644)
            os.replace(tmp, self.path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return self.path


def _columns(have: Iterable[object]) -> list[str]:
    """run_id, the inputs, the metrics, the status, the timings (as they exist)."""
    names = [str(c) for c in have]
    tail = [*METRICS, *STATUS, *TIMINGS]
    inputs = [c for c in names if c != "run_id" and c not in tail]
    return ["run_id", *inputs, *[c for c in tail if c in names]]


def numeric_metrics(frame: pd.DataFrame) -> list[str]:
    """The metric columns that hold numbers, with at least one finite value."""
    out = []
    for c in METRICS:
        if c in frame.columns and pd.api.types.is_numeric_dtype(frame[c]) and c != "steps" \
                and np.isfinite(frame[c].to_numpy(dtype=float)).any():
            out.append(c)
    return out


def percentiles(frame: pd.DataFrame, by: Sequence[str] = ()) -> pd.DataFrame:
    """Per group of ``by`` (the swept parameters) and metric: the completed runs counted, the
    mean and the ``PERCENTILES`` and the maximum of the runs that measured it."""
    ok = frame[frame["ok"].astype(bool)] if "ok" in frame.columns else frame
    groups = [((), ok)] if not by else list(ok.groupby(list(by), sort=True))
    rows = []
    for key, part in groups:
        key = key if isinstance(key, tuple) else (key,)
        for m in numeric_metrics(ok):
            v = part[m].to_numpy(dtype=float)
            v = v[np.isfinite(v)]
            row: dict[str, object] = dict(zip(by, key))
            row.update(metric=m, runs=int(v.size),
                       mean=float(v.mean()) if v.size else math.nan)
            for p in PERCENTILES:
                row[f"p{p}"] = float(np.percentile(v, p)) if v.size else math.nan
            row["max"] = float(v.max()) if v.size else math.nan
            rows.append(row)
    return pd.DataFrame(rows)


def write_percentiles(table: pd.DataFrame, path: Path) -> Path:
    """The percentile table as CSV, atomically."""
    return write_text(path, table.to_csv(index=False, float_format="%.6g"), 0o644)
