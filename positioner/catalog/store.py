"""The catalog of a folder of recordings: one DuckDB file beside them (``catalog.duckdb``,
DESIGN.md section 10) with two tables, ``runs`` (a row per recording) and ``metrics`` (a row
per figure of each, ``record.Metric``).

The file holds nothing the recordings do not: every row comes from a recording's metadata
(``entry``), so ``rebuild`` makes it again from the folder, and ``sync`` -- run by every
``positioner runs`` -- enters what is new or changed in the folder and drops what is gone.
A run that could not enter itself as it ended (the catalog busy for longer than the wait) is
therefore never lost: the next listing enters it.

DuckDB lets one process at a time open a database for writing (and no reader beside it), so
every open, read or write, holds an exclusive ``flock`` on ``catalog.duckdb.lock`` for the
few milliseconds it lasts; two runs that end at once take turns. The figures of a recording
are gathered before the lock is taken. A write is one transaction: a crash leaves the rows
before it or after it, never half of them.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from .entry import Entry, entry, is_recording

if TYPE_CHECKING:
    import duckdb

DB_NAME = "catalog.duckdb"
LOCK_WAIT_S = 30.0  # how long an open waits for the catalog's lock
LIVE_S = 5.0  # a .part written to this recently is a run still recording: not entered yet
SCHEMA_VERSION = "1"

# (column, DuckDB type) of the runs table, in Entry's field names
RUN_COLUMNS: tuple[tuple[str, str], ...] = (
    ("file", "VARCHAR PRIMARY KEY"), ("size", "BIGINT"), ("mtime_ns", "BIGINT"),
    ("state", "VARCHAR"), ("experiment", "VARCHAR"), ("experiments", "VARCHAR[]"),
    ("start_time", "TIMESTAMPTZ"), ("duration_s", "DOUBLE"), ("mode", "VARCHAR"),
    ("seed", "BIGINT"), ("stage_seed", "BIGINT"), ("rig", "VARCHAR"),
    ("rig_driver", "VARCHAR"), ("calibration", "VARCHAR"), ("decoder", "VARCHAR"),
    ("overshoot_pct", "DOUBLE"), ("rise_ms", "DOUBLE"), ("settling_ms", "DOUBLE"),
    ("noise_rms_um", "DOUBLE"), ("cyclic_rms_um", "DOUBLE"), ("messages", "BIGINT"),
    ("channels", "VARCHAR[]"), ("package_version", "VARCHAR"), ("metrics_from", "VARCHAR"),
    ("note", "VARCHAR"),
)
METRIC_COLUMNS: tuple[tuple[str, str], ...] = (
    ("file", "VARCHAR"), ("experiment", "VARCHAR"), ("axis", "VARCHAR"),
    ("source", "VARCHAR"), ("quantity", "VARCHAR"), ("value", "DOUBLE"), ("unit", "VARCHAR"),
)
Row = dict[str, object]


class CatalogBusy(ValueError):
    """The catalog's lock was not had within the wait (one line)."""


class Catalog:
    """The catalog of the recordings in ``folder`` (``folder/catalog.duckdb``)."""

    def __init__(self, folder: str | os.PathLike[str], lock_wait_s: float = LOCK_WAIT_S) -> None:
        self.folder = Path(folder)
        self.path = self.folder / DB_NAME
        self.lock_wait_s = lock_wait_s

    # -- the database, one process at a time ----------------------------------------------
    @contextlib.contextmanager
    def connect(self, *, write: bool = True) -> Iterator[duckdb.DuckDBPyConnection]:
        """The database under the folder's lock (created with its tables when ``write``).
        A read of a folder without a catalog yet gets an empty in-memory one."""
        import duckdb

        if not self.folder.is_dir():
            raise ValueError(f"{self.folder}: no such folder of recordings")
        with self._lock(required=write):
            if not write and not self.path.exists():
                con = duckdb.connect()
                con.execute("SET TimeZone = 'UTC'")
                _create(con)
            else:
                con = _open(self.path, read_only=not write)
            try:
                yield con
            finally:
                con.close()

    @contextlib.contextmanager
    def _lock(self, required: bool) -> Iterator[None]:
        lock = self.folder / f"{DB_NAME}.lock"
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            if required:
                raise ValueError(f"{lock}: cannot write the catalog's lock "
                                 f"({e.strerror or e})") from None
            yield  # a folder this user may only read: DuckDB's own lock still guards it
            return
        try:
            deadline = time.monotonic() + self.lock_wait_s
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise CatalogBusy(f"{self.path}: busy (another process held it for "
                                          f"{self.lock_wait_s:g} s)") from None
                    time.sleep(0.02)
            yield
        finally:
            os.close(fd)  # (releases the lock)

    # -- reading and writing ---------------------------------------------------------------
    def put(self, entries: Iterable[Entry], drop: Iterable[str] = ()) -> None:
        """Enter ``entries`` (replacing their files' rows) and drop the rows of ``drop``, in
        one transaction."""
        entries = list(entries)
        files = [e.file for e in entries] + list(drop)
        if not files:
            return
        with self.connect() as con:
            con.execute("BEGIN TRANSACTION")
            try:
                for table in ("runs", "metrics"):
                    con.executemany(f"DELETE FROM {table} WHERE file = ?",
                                    [(f,) for f in files])
                _insert(con, entries)
                con.execute("COMMIT")
            except BaseException:
                con.execute("ROLLBACK")
                raise

    def known(self) -> dict[str, tuple[int, int]]:
        """File -> (size, mtime_ns) of the rows there are."""
        with self.connect(write=False) as con:
            got = con.execute("SELECT file, size, mtime_ns FROM runs").fetchall()
        return {str(f): (int(s), int(m)) for f, s, m in got}

    def files(self) -> dict[str, Path]:
        """The recordings in the folder now, by name, a ``.part`` still being written left
        out (its run has not ended)."""
        now = time.time()
        out = {}
        for p in sorted(self.folder.iterdir()):
            if not is_recording(p):
                continue
            if p.name.endswith(".part") and now - p.stat().st_mtime < LIVE_S:
                continue
            out[p.name] = p
        return out

    def sync(self, progress: Callable[[str, int, int], None] | None = None) -> list[str]:
        """Enter the folder's new and changed recordings and drop the rows of those gone;
        returns the files entered."""
        known = self.known() if self.path.exists() else {}
        files = self.files()
        todo = []
        for name, p in files.items():
            st = p.stat()
            if known.get(name) != (st.st_size, st.st_mtime_ns):
                todo.append(p)
        gone = [f for f in known if f not in files]
        entries = []
        for i, p in enumerate(todo):
            if progress is not None:
                progress(p.name, i, len(todo))
            entries.append(entry(p))
        self.put(entries, gone)
        return [e.file for e in entries]

    def rebuild(self, progress: Callable[[str, int, int], None] | None = None) -> int:
        """The catalog made again from the folder's recordings alone (a database that does
        not open is moved aside first); returns the number of recordings entered."""
        files = self.files()
        entries = []
        for i, p in enumerate(files.values()):
            if progress is not None:
                progress(p.name, i, len(files))
            entries.append(entry(p))
        with self._lock(required=True):
            if self.path.exists():
                try:
                    _open(self.path, read_only=True).close()
                except ValueError:
                    aside = self.path.with_name(f"{DB_NAME}.unreadable-{time.time_ns()}")
                    os.replace(self.path, aside)
                    with contextlib.suppress(FileNotFoundError):
                        os.replace(f"{self.path}.wal", f"{aside}.wal")
                    print(f"positioner: warning: {self.path} did not open; moved to {aside}",
                          file=sys.stderr)
        with self.connect() as con:
            con.execute("BEGIN TRANSACTION")
            try:
                con.execute("DELETE FROM runs")
                con.execute("DELETE FROM metrics")
                _insert(con, entries)
                con.execute("COMMIT")
            except BaseException:
                con.execute("ROLLBACK")
                raise
        return len(entries)

    def runs(self) -> list[Row]:
        """The rows of ``runs``, oldest run first."""
        with self.connect(write=False) as con:
            return rows(con, "SELECT * FROM runs ORDER BY start_time NULLS LAST, file")

    def copy_into(self, con: duckdb.DuckDBPyConnection) -> None:
        """Copies of ``runs`` and ``metrics`` in another session (an in-memory one)."""
        import duckdb

        if not self.path.exists():
            _create(con)
            return
        path = "'" + str(self.path).replace("'", "''") + "'"
        with self._lock(required=False):
            try:
                con.execute(f"ATTACH {path} AS catalog_file (READ_ONLY)")
            except duckdb.Error as e:
                raise ValueError(f"{self.path}: {_first_line(e)}") from None
            try:
                con.execute("CREATE TABLE runs AS SELECT * FROM catalog_file.runs")
                con.execute("CREATE TABLE metrics AS SELECT * FROM catalog_file.metrics")
            finally:
                con.execute("DETACH catalog_file")

    def metrics(self, file: str) -> list[Row]:
        with self.connect(write=False) as con:
            return rows(con, "SELECT experiment, axis, source, quantity, value, unit "
                              "FROM metrics WHERE file = ? ORDER BY rowid", [file])


def _open(path: Path, read_only: bool) -> duckdb.DuckDBPyConnection:
    """The database file (its tables created if new), with a few tries when a process
    outside this module (the duckdb shell) holds DuckDB's own lock on it."""
    import duckdb

    for attempt in range(50):
        try:
            con = duckdb.connect(str(path), read_only=read_only)
        except duckdb.IOException as e:
            if "lock" in str(e).lower():
                if attempt == 49:
                    raise ValueError(f"{path}: {_first_line(e)}") from None
                time.sleep(0.1)
                continue
            raise ValueError(f"{path}: not a catalog DuckDB opens ({_first_line(e)}); "
                             f"`positioner runs index {path.parent}` makes it again") from None
        except duckdb.Error as e:
            raise ValueError(f"{path}: not a catalog DuckDB opens ({_first_line(e)}); "
                             f"`positioner runs index {path.parent}` makes it again") from None
        con.execute("SET TimeZone = 'UTC'")
        if not read_only:
            _create(con)
        return con
    raise AssertionError("unreachable")  # pragma: no cover


def _first_line(e: BaseException) -> str:
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


def _create(con: duckdb.DuckDBPyConnection) -> None:
    con.execute("CREATE TABLE IF NOT EXISTS catalog_info (key VARCHAR PRIMARY KEY, "
                "value VARCHAR)")
    con.execute("INSERT OR REPLACE INTO catalog_info VALUES ('schema', ?)", [SCHEMA_VERSION])
    for table, cols in (("runs", RUN_COLUMNS), ("metrics", METRIC_COLUMNS)):
        body = ", ".join(f"{name} {kind}" for name, kind in cols)
        con.execute(f"CREATE TABLE IF NOT EXISTS {table} ({body})")


def _insert(con: duckdb.DuckDBPyConnection, entries: list[Entry]) -> None:
    if not entries:
        return
    marks = ", ".join("?" * len(RUN_COLUMNS))
    con.executemany(f"INSERT INTO runs VALUES ({marks})", [e.row() for e in entries])
    rows = [(e.file, m.experiment, m.axis, m.source, m.quantity, m.value, m.unit)
            for e in entries for m in e.metrics]
    if rows:
        con.executemany("INSERT INTO metrics VALUES (?, ?, ?, ?, ?, ?, ?)", rows)


def rows(con: duckdb.DuckDBPyConnection, sql: str, params: list[object] | None = None
          ) -> list[Row]:
    cur = con.execute(sql, params or [])
    names = [d[0] for d in cur.description or []]
    return [dict(zip(names, r)) for r in cur.fetchall()]


def record_run(path: str | os.PathLike[str], lock_wait_s: float = LOCK_WAIT_S) -> bool:
    """Enter a recording that has just been finished into the catalog beside it. Never
    raises: a failure is one warning line (the next ``positioner runs`` of the folder enters
    it); returns whether it was entered."""
    path = Path(path)
    try:
        Catalog(path.parent, lock_wait_s).put([entry(path)])
        return True
    except Exception as e:  # noqa: BLE001 - the recording is written; the catalog can wait
        print(f"positioner: warning: {path.name} not entered in the catalog yet "
              f"({_first_line(e)}); `positioner runs {path.parent}` enters it", file=sys.stderr)
        return False


__all__ = ["DB_NAME", "METRIC_COLUMNS", "RUN_COLUMNS", "Catalog", "CatalogBusy", "record_run",
           "rows"]
