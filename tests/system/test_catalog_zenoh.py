"""A run launched over Zenoh (every node its own process, the logger among them) enters the
catalog beside its recording as its logger closes the file (issue 17, item 4), and the real
console script lists and queries it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import assert_one_line_error, run_cli

from positioner.catalog import record as rc
from positioner.catalog.store import DB_NAME, Catalog
from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.launch.launcher import LaunchResult

pytestmark = pytest.mark.slow


def test_the_logger_process_enters_its_run_in_the_catalog(
        clean_hold: tuple[LaunchResult, Path]) -> None:
    res, path = clean_hold  # conftest: a lockstep hold of 1 s over Zenoh, seed 0
    assert res.path == path and not res.problems
    folder = path.parent
    assert (folder / DB_NAME).exists()
    # read as the logger left it (no sync: nothing here enters the run)
    assert Catalog(folder).known() == {path.name: (path.stat().st_size,
                                                   path.stat().st_mtime_ns)}
    row = next(r for r in Catalog(folder).runs() if r["file"] == path.name)
    assert (row["experiment"], row["mode"], row["seed"], row["state"], row["metrics_from"]) \
        == ("hold", "lockstep", 0, "complete", "metadata")
    with Recording(path) as rec:
        figures = rc.RunMetrics.from_record(rec.metadata()[rc.NAME])
    assert figures.headline["noise_rms_um"] == row["noise_rms_um"] is not None
    assert row["duration_s"] == pytest.approx(1.0, abs=2e-3)


def test_the_console_script_lists_and_queries_the_launched_run(
        clean_hold: tuple[LaunchResult, Path], tmp_path: Path) -> None:
    _, path = clean_hold
    listed = run_cli(["runs", str(path.parent), "--json"])
    assert listed.returncode == 0, listed.stderr
    assert [r["file"] for r in json.loads(listed.stdout)["runs"]] == [path.name]
    sql = run_cli(["runs", "sql", "SELECT run, count(*) AS n FROM sensors_hall GROUP BY run",
                   "--dir", str(path.parent), "--json"])
    assert sql.returncode == 0, sql.stderr
    with Recording(path) as rec:
        n = rec.counts()[ch.key("sim0", ch.HALL)]
    assert json.loads(sql.stdout) == [{"run": path.name, "n": n}]
    assert_one_line_error(run_cli(["runs", str(tmp_path / "nowhere")]), "no such folder")
    assert_one_line_error(run_cli(["runs", "sql", "SELECT FROM WHERE", "--dir",
                                   str(path.parent)]), "sql: ")
