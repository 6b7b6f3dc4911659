"""SQL over a folder of runs: the catalog's tables and every run's channels in one query.

A query runs in an in-memory DuckDB session holding copies of the catalog's ``runs`` and
``metrics`` tables (the catalog file is locked only while they are copied, so a long query
never keeps a finishing run out of it) and one view per sample channel, named after its key
below the rig (``sensors/hall`` -> ``sensors_hall``, ``estimate/pose`` -> ``estimate_pose``):
the channel of every run that has it, as the Parquet export of ``datasets.frames`` (a row per
message, ``time_s`` from the channel's first sample, ``stamp_ns``, ``seq``, the fields) with
the recording's file name as ``run``. Only the views a query names are made.

The exports are cached under ``catalog-cache/<file>/<size>-<mtime_ns>/`` beside the
recordings: a recording that changes (recovered in place, say) gets a new key and is exported
again; the old key's files go, as do those of recordings no longer there.
"""

from __future__ import annotations

import datetime as _dt
import decimal
import math
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from positioner.datasets import channels as ch
from positioner.datasets.frames import to_parquet
from positioner.datasets.reader import Recording
from positioner.datasets.schema import SPECS

from .store import Catalog, Row, rows

if TYPE_CHECKING:
    import duckdb

CACHE = "catalog-cache"
# view name -> channel, for every sample channel (JSON channels have no fixed columns)
VIEWS: dict[str, ch.Channel] = {c.suffix.replace("/", "_"): c for c in ch.CHANNELS
                                if c.message in SPECS}
MAX_ROWS = 1000  # rows a query prints unless told otherwise

Progress = Callable[[str, int, int], None]  # (what, done, total)


@dataclass
class Result:
    columns: list[str]
    rows: list[tuple[object, ...]]
    more: bool  # rows beyond ``max_rows`` were left out


def views_named(sql: str) -> list[str]:
    """The channel views a query mentions (a word of the query, any case)."""
    return [v for v in VIEWS if re.search(rf"\b{v}\b", sql, re.IGNORECASE)]


def cached_parquet(folder: Path, run: Row, suffix: str) -> Path:
    """The Parquet export of one channel of one run, made if not cached under its key."""
    file, key = str(run["file"]), f"{run['size']}-{run['mtime_ns']}"
    base = folder / CACHE / file
    out = base / key / f"{suffix.replace('/', '-')}.parquet"
    if out.exists():
        return out
    if base.is_dir():
        for old in base.iterdir():
            if old.name != key:
                shutil.rmtree(old, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    # no chunk kept for a next read: one channel is read once (a 30-minute run's chunks
    # would hold the reader's whole cache)
    with Recording(folder / file, cache_bytes=0) as rec:
        return to_parquet(rec, ch.key(str(run["rig"]), ch.BY_SUFFIX[suffix]), out)


def drop_stale(folder: Path, files: set[str]) -> None:
    """The cached exports of recordings no longer in the folder go."""
    cache = folder / CACHE
    if cache.is_dir():
        for d in cache.iterdir():
            if d.name not in files:
                shutil.rmtree(d, ignore_errors=True)


def _quoted(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def session(catalog: Catalog, views: list[str], progress: Progress | None = None
            ) -> duckdb.DuckDBPyConnection:
    """An in-memory session with ``runs``, ``metrics`` and the channel ``views``."""
    import duckdb

    con = duckdb.connect()
    con.execute("SET TimeZone = 'UTC'")
    catalog.copy_into(con)
    every = rows(con, "SELECT file, size, mtime_ns, rig, channels, state FROM runs")
    drop_stale(catalog.folder, {str(r["file"]) for r in every})
    runs = [r for r in every if r["state"] != "unreadable"]
    todo = [(v, r) for v in views for r in runs
            if VIEWS[v].suffix in (r["channels"] or [])]  # type: ignore[operator]
    parts: dict[str, list[str]] = {v: [] for v in views}
    for i, (v, r) in enumerate(todo):
        if progress is not None:
            progress(f"{r['file']} {VIEWS[v].suffix}", i, len(todo))
        path = cached_parquet(catalog.folder, r, VIEWS[v].suffix)
        parts[v].append(f"SELECT {_quoted(str(r['file']))} AS run, * "
                        f"FROM read_parquet({_quoted(str(path))})")
    for v, selects in parts.items():
        if not selects:
            raise ValueError(f"no recording in {catalog.folder} has {VIEWS[v].suffix} "
                             f"(view {v})")
        con.execute(f"CREATE VIEW {v} AS " + " UNION ALL BY NAME ".join(selects))
    return con


def query(catalog: Catalog, sql: str, max_rows: int = MAX_ROWS,
          progress: Progress | None = None) -> Result:
    """Run ``sql`` over the catalog (``session``); ValueError with DuckDB's first line when
    it does not run."""
    import duckdb

    if not sql.strip():
        raise ValueError("sql: empty query")
    con = session(catalog, views_named(sql), progress)
    try:
        cur = con.execute(sql)
        columns = [d[0] for d in cur.description or []]
        got = cur.fetchmany(max_rows + 1) if cur.description else []
    except duckdb.Error as e:
        text = str(e).strip().splitlines()
        raise ValueError(f"sql: {text[0] if text else type(e).__name__}") from None
    finally:
        con.close()
    return Result(columns, got[:max_rows], len(got) > max_rows)


def plain(v: object) -> object:
    """A value of a result as JSON takes it."""
    if isinstance(v, _dt.datetime | _dt.date | _dt.time):
        return v.isoformat()
    if isinstance(v, _dt.timedelta):
        return v.total_seconds()
    if isinstance(v, decimal.Decimal):
        return float(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, list | tuple):
        return [plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items()}
    if isinstance(v, bytes):
        return v.hex()
    return v


__all__ = ["CACHE", "MAX_ROWS", "VIEWS", "Result", "cached_parquet", "plain", "query",
           "session", "views_named"]
