"""``positioner runs``: the catalog of a folder of recordings (``positioner.catalog``).

``runs [DIR]`` (``runs list``) lists them, ``runs index DIR`` makes the catalog again from
the recordings alone, ``runs compare A B`` sets two runs' figures side by side, ``runs sql``
answers a query over the catalog and the runs' channels. Each first enters what is new or
changed in the folder, so a listing is never behind the files.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from typer.core import TyperGroup

from positioner.run.sections import RUNS_DIR

from . import options as opts
from .analyze import Stages
from .errors import user_errors

if TYPE_CHECKING:
    from typer._click import Context

    from positioner.catalog.store import Catalog, Row


class _DefaultList(TyperGroup):
    """``runs [DIR]`` is ``runs list [DIR]``: anything that is not a subcommand (or --help)
    goes to ``list``."""

    def parse_args(self, ctx: Context, args: list[str]) -> list[str]:
        if not args or (args[0] not in self.commands and args[0] not in ctx.help_option_names):
            args = ["list", *args]
        return super().parse_args(ctx, args)


app = typer.Typer(cls=_DefaultList, add_completion=False, rich_markup_mode=None,
                  pretty_exceptions_enable=False,
                  help="The catalog of runs: list, compare and query a folder of recordings "
                       "(catalog.duckdb beside them). `positioner runs [DIR]` lists them.")

Folder = Annotated[Path, typer.Argument(
    help=f"folder of recordings (default {RUNS_DIR}/, where `positioner run` writes)",
    show_default=False)]
DirOption = Annotated[Path, typer.Option(
    "--dir", help=f"folder of recordings (default {RUNS_DIR}/)", show_default=False)]
DirCompare = Annotated[Path | None, typer.Option(
    "--dir", help=f"folder of the runs named by file name (default {RUNS_DIR}/)",
    show_default=False)]
Json = opts.JsonRuns


def _catalog(folder: Path) -> Catalog:
    from positioner.catalog.store import Catalog

    if not folder.exists():
        raise ValueError(f"{folder}: no such folder of recordings")
    if not folder.is_dir():
        raise ValueError(f"{folder}: is a file, not a folder of recordings")
    return Catalog(folder)


@contextmanager
def _progress(what: str) -> Iterator[Callable[[str, int, int], None]]:
    """A transient bar on stderr (a terminal only) for ``(item, done, total)`` callbacks."""
    from rich.console import Console

    with Stages([what], Console(stderr=True).is_terminal) as stages:
        bar = stages.stage(what)

        def update(item: str, done: int, total: int) -> None:
            stages.note(item)
            bar(done, total)

        yield update


def _synced(folder: Path) -> Catalog:
    cat = _catalog(folder)
    with _progress("indexing") as progress:
        cat.sync(progress)
    return cat


def _print_json(doc: object) -> None:
    from positioner.catalog.views import plain

    print(json.dumps(plain(doc), indent=2))


def _num(v: object, digits: int = 3) -> str:
    if not isinstance(v, int | float) or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}g}" if isinstance(v, float) else str(v)


def _table(title: str, columns: list[str], rows: list[list[str]], right: set[str],
           no_wrap: frozenset[str] = frozenset()) -> None:
    from rich import box
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    t = Table(title=title or None, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    for c in columns:
        t.add_column(c, justify="right" if c in right else "left", overflow="fold",
                     no_wrap=c in no_wrap)
    for r in rows:
        t.add_row(*(Text(c) for c in r))  # (a unit such as "[ms]" is no markup)
    Console(width=None if sys.stdout.isatty() else 200).print(t)


# -- runs list -------------------------------------------------------------------------------
LIST_COLUMNS = ("run", "experiment", "start (UTC)", "s", "mode", "seed", "rig", "calibration",
                "decoder", "over %", "rise ms", "settle ms", "noise um", "cyclic um*",
                "state")
NUMERIC = {"s", "seed", "over %", "rise ms", "settle ms", "noise um", "cyclic um*"}


def _list_row(r: Row) -> list[str]:
    start = r["start_time"]
    return [str(r["file"]).removesuffix(".mcap"), str(r["experiment"] or "-"),
            start.strftime("%Y-%m-%d %H:%M") if start is not None else "-",  # type: ignore[attr-defined]
            _num(r["duration_s"], 4), str(r["mode"] or "-"), _num(r["seed"]),
            str(r["rig"] or "-"), _calibration(r["calibration"]), str(r["decoder"] or "-"),
            _num(r["overshoot_pct"]), _num(r["rise_ms"]), _num(r["settling_ms"]),
            _num(r["noise_rms_um"]), _num(r["cyclic_rms_um"]),
            str(r["state"]) + ("" if r["metrics_from"] != "computed" else "†")]


def _calibration(text: object) -> str:
    """The record a run began with, ``+fit`` where it fitted another on the way (the whole
    chain is in --json)."""
    names = str(text or "-").split(" -> ")
    return names[0] + (" +fit" if len(names) > 1 else "")


@app.command("list")
def list_runs(folder: Folder = RUNS_DIR, as_json: Json = False) -> None:
    """List the recordings of DIR: experiment, start, duration, mode, seed, rig, calibration
    record, decoder, headline figures and state (complete, recovered, truncated)."""
    with user_errors():
        cat = _synced(folder)
        rows = cat.runs()
    if as_json:
        _print_json({"folder": str(folder), "catalog": str(cat.path), "runs": rows})
        return
    _table(f"Runs in {folder} ({len(rows)}; catalog {cat.path.name})", list(LIST_COLUMNS),
           [_list_row(r) for r in rows], NUMERIC, frozenset({"run", "start (UTC)"}))
    print("* cyclic decoding error: estimate less the simulator's truth (simulation only); "
          "† figures measured from the data (the file has no metrics record)")
    for r in rows:
        if r["note"]:
            print(f"positioner: note: {r['file']}: {r['note']}", file=sys.stderr)


# -- runs index ------------------------------------------------------------------------------
@app.command("index")
def index(folder: Folder = RUNS_DIR, as_json: Json = False) -> None:
    """Make DIR's catalog again from its recordings' MCAP metadata alone (figures measured
    from the data only for a recording without a metrics record)."""
    import time

    with user_errors():
        cat = _catalog(folder)
        t0 = time.perf_counter()
        with _progress("indexing") as progress:
            n = cat.rebuild(progress)
        wall = time.perf_counter() - t0
        rows = cat.runs()
    measured = [str(r["file"]) for r in rows if r["metrics_from"] == "computed"]
    if as_json:
        _print_json({"folder": str(folder), "catalog": str(cat.path), "runs": n,
                     "measured_from_data": measured, "seconds": wall})
        return
    print(f"indexed {n} recording{'' if n == 1 else 's'} of {folder} into {cat.path} "
          f"in {wall:.2f} s" + (f"; figures measured from the data (no metrics record): "
                                f"{', '.join(measured)}" if measured else ""))


# -- runs compare ----------------------------------------------------------------------------
def _resolve(ref: str, folder: Path | None) -> tuple[Catalog, Row]:
    """A run by its recording's path, or by its file name (or a unique beginning of it) in
    ``folder``."""
    p = Path(ref)
    if folder is None and p.is_file():
        folder, name = p.parent, p.name
        cat = _synced(folder)
        rows = [r for r in cat.runs() if r["file"] == name]
    else:
        folder = folder or RUNS_DIR
        cat = _synced(folder)
        every = cat.runs()
        rows = [r for r in every if r["file"] == ref] or \
            [r for r in every if str(r["file"]).startswith(p.name)]
    if not rows:
        raise ValueError(f"{ref}: no such run in {folder}")
    if len(rows) > 1:
        names = ", ".join(str(r["file"]) for r in rows[:4])
        raise ValueError(f"{ref}: {len(rows)} runs in {folder} begin so ({names}"
                         f"{', ...' if len(rows) > 4 else ''}); give more of the name")
    return cat, rows[0]


DESCRIBE = ("experiment", "start_time", "duration_s", "mode", "seed", "stage_seed", "rig",
            "calibration", "decoder", "state", "metrics_from")


def compare_runs(a: tuple[Catalog, Row], b: tuple[Catalog, Row]) -> dict[str, object]:
    """Two runs' descriptions and their figures matched by experiment, axis, source and
    quantity (by axis, source and quantity alone when each run is one other experiment)."""
    ma, mb = a[0].metrics(str(a[1]["file"])), b[0].metrics(str(b[1]["file"]))
    exps = {str(m["experiment"]) for m in ma}, {str(m["experiment"]) for m in mb}
    by_name = not (len(exps[0]) == len(exps[1]) == 1 and exps[0] != exps[1])

    def key(m: Row) -> tuple[str, ...]:
        k = (str(m["axis"]), str(m["source"]), str(m["quantity"]))
        return (str(m["experiment"]), *k) if by_name else k

    ia, ib = {key(m): m for m in ma}, {key(m): m for m in mb}
    figures = []
    for k in list(ia) + [k for k in ib if k not in ia]:
        x, y = ia.get(k), ib.get(k)
        va = x["value"] if x else None
        vb = y["value"] if y else None
        diff = vb - va if isinstance(va, float) and isinstance(vb, float) else None
        figures.append({"experiment": (x or y or {}).get("experiment") if by_name else
                        f"{x['experiment'] if x else '-'} / {y['experiment'] if y else '-'}",
                        "axis": k[-3], "source": k[-2], "quantity": k[-1],
                        "unit": (x or y or {}).get("unit", ""), "a": va, "b": vb,
                        "difference": diff})
    return {"a": {"file": a[1]["file"], "folder": str(a[0].folder),
                  **{d: a[1][d] for d in DESCRIBE}},
            "b": {"file": b[1]["file"], "folder": str(b[0].folder),
                  **{d: b[1][d] for d in DESCRIBE}},
            "figures": figures}


@app.command("compare")
def compare(
    a: Annotated[str, typer.Argument(help="a run: its recording's path, or its file name "
                                          "(or the beginning of it) in --dir")],
    b: Annotated[str, typer.Argument(help="the other run, named the same way", show_default=False)],
    folder: DirCompare = None,
    as_json: Json = False,
) -> None:
    """Two runs' figures side by side, with the difference (B - A)."""
    with user_errors():
        doc = compare_runs(_resolve(a, folder), _resolve(b, folder))
    if as_json:
        _print_json(doc)
        return
    ra, rb = doc["a"], doc["b"]
    assert isinstance(ra, dict) and isinstance(rb, dict)
    rows = [[d, _text(ra[d]), _text(rb[d]), ""] for d in DESCRIBE]
    for f in doc["figures"]:  # type: ignore[attr-defined]
        name = f"{f['experiment']} {f['axis']} {f['source']} {f['quantity']}" + \
            (f" [{f['unit']}]" if f["unit"] else "")
        rows.append([name, _num(f["a"], 4), _num(f["b"], 4), _num(f["difference"], 3)])
    _table(f"A {ra['file']}  vs  B {rb['file']}", ["", "A", "B", "B - A"], rows,
           {"A", "B", "B - A"})


def _text(v: object) -> str:
    if v is None:
        return "-"
    if hasattr(v, "strftime"):
        return v.strftime("%Y-%m-%d %H:%M:%S")
    return _num(v, 6) if isinstance(v, float) else str(v)


# -- runs sql --------------------------------------------------------------------------------
@app.command("sql")
def sql(
    query: Annotated[str, typer.Argument(help="the query, e.g. \"SELECT file, overshoot_pct "
                                              "FROM runs\"", show_default=False)],
    folder: DirOption = RUNS_DIR,
    as_json: Json = False,
    max_rows: Annotated[int, typer.Option("--max-rows", min=1, help="print at most this "
                                                                    "many rows")] = 1000,
) -> None:
    """Answer a SQL query (DuckDB) over the catalog: tables runs and metrics, and a view per
    channel across every run (sensors_hall, sensors_laser, truth_pose, estimate_pose,
    setpoint_pose, command_wrench, command_currents, status_loop), each with a column run:
    the recording's file name. The channels a query names are exported to Parquet once, into
    DIR/catalog-cache/. The query runs on copies: nothing it does changes the catalog."""
    from positioner.catalog.views import query as run_query

    with user_errors():
        cat = _synced(folder)
        with _progress("exporting channels to Parquet") as progress:
            got = run_query(cat, query, max_rows, progress)
    if got.more:
        print(f"positioner: note: the first {max_rows} rows shown (--max-rows)",
              file=sys.stderr)
    if as_json:
        _print_json([dict(zip(got.columns, r)) for r in got.rows])
        return
    numeric = {c for i, c in enumerate(got.columns)
               if any(isinstance(r[i], int | float) for r in got.rows)}
    _table("", got.columns, [[_text(v) for v in r] for r in got.rows], numeric)


__all__ = ["app", "compare_runs"]
