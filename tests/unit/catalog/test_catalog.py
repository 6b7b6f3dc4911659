"""The catalog of runs (DESIGN.md section 10): a run enters ``catalog.duckdb`` beside its
recording as it ends, with its figures written into the recording's metadata; the catalog is
made again from the metadata alone; truncated and recovered files are listed as such; two
runs ending at once both land; SQL spans the runs' channels through cached Parquet views."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from positioner.analysis.paper import report
from positioner.catalog import record as rc
from positioner.catalog.entry import entry
from positioner.catalog.store import DB_NAME, Catalog, record_run
from positioner.catalog.views import CACHE, query
from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.recover import recover
from positioner.launch.inprocess import run_in_process
from positioner.run.config import RunSpec


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Three in-process runs in one folder: step-x with seeds 5 and 6, a short hold."""
    folder = tmp_path_factory.mktemp("runs")
    out = {}
    for name, target, seed, duration in (("a", "step-x", 5, 1.2), ("b", "step-x", 6, 1.2),
                                         ("hold", "hold", 1, 1.0)):
        out[name] = run_in_process(RunSpec(target, seed=seed, duration_s=duration,
                                           out=folder / f"{name}.mcap")).path
    return out


def _copy(src: Path, folder: Path, name: str | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    dst = folder / (name or src.name)
    shutil.copyfile(src, dst)
    return dst


def test_a_finished_run_holds_its_reports_figures_in_a_metrics_record(runs: dict[str, Path]
                                                                      ) -> None:
    with Recording(runs["a"]) as rec:
        record = rec.metadata()[rc.NAME]
    got = rc.RunMetrics.from_record(record)
    steps = report(runs["a"]).to_json()["experiments"][0]["steps"]  # type: ignore[index]
    first = next(s for s in steps if s["source"] == "estimate")
    assert got.headline["overshoot_pct"] == pytest.approx(first["overshoot_pct"], rel=1e-12)
    assert got.headline["rise_ms"] == pytest.approx(first["rise_time_ms"], rel=1e-12)
    assert got.headline["settling_ms"] == pytest.approx(first["settling_time_ms"], rel=1e-12)
    assert got.headline["noise_rms_um"] is None  # a step run has no hold
    assert got.duration_s == pytest.approx(1.2, abs=2e-3)
    # readable as text by any MCAP tool: "<value> <unit>"
    assert record["step-x/x/estimate/overshoot_pct"].endswith(" %")
    assert rc.RunMetrics.from_record(got.to_record()).metrics == got.metrics


def test_a_hold_has_its_noise_as_headline_the_larger_of_x_and_y(runs: dict[str, Path]) -> None:
    e = entry(runs["hold"])
    noise = {m.axis: m.value for m in e.metrics
             if m.quantity == "noise_rms" and m.source == "estimate"}
    assert e.noise_rms_um == max(noise["x"], noise["y"]) and e.overshoot_pct is None


def test_the_run_entered_the_catalog_beside_it_as_it_ended(runs: dict[str, Path]) -> None:
    folder = runs["a"].parent
    assert (folder / DB_NAME).exists()
    rows = {r["file"]: r for r in Catalog(folder).runs()}
    assert set(rows) == {"a.mcap", "b.mcap", "hold.mcap"}
    a = rows["a.mcap"]
    assert (a["experiment"], a["seed"], a["mode"], a["rig"], a["decoder"], a["state"],
            a["metrics_from"], a["calibration"]) == (
        "step-x", 5, "in-process", "sim0", "quadrature", "complete", "metadata", "datasheet")
    assert a["overshoot_pct"] == entry(runs["a"]).overshoot_pct
    assert ch.HALL.suffix in a["channels"]  # type: ignore[operator]


def test_a_scratch_run_stays_out_of_the_catalog_and_keeps_its_metrics(tmp_path: Path) -> None:
    """``run_in_process(..., catalog=False)`` (a study's runs, whose recordings are removed
    with the run): no catalog beside the recording, the metrics record still in it."""
    path = run_in_process(RunSpec("hold", seed=1, duration_s=0.3, out=tmp_path / "s.mcap"),
                          catalog=False).path
    assert path.exists() and not (tmp_path / DB_NAME).exists()
    with Recording(path) as rec:
        assert rc.NAME in rec.metadata()


def test_index_makes_the_same_catalog_from_the_metadata_alone(
        runs: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    folder = tmp_path / "copy"
    for p in runs.values():
        _copy(p, folder)
    os.utime(folder / "a.mcap", ns=(os.stat(runs["a"]).st_atime_ns,
                                    os.stat(runs["a"]).st_mtime_ns))
    want = {r["file"]: r for r in Catalog(runs["a"].parent).runs()}

    def no_data(*_: object, **__: object) -> None:
        raise AssertionError("read the data: the metadata should have sufficed")

    monkeypatch.setattr("positioner.analysis.paper.report", no_data)
    assert Catalog(folder).rebuild() == 3
    got = {r["file"]: r for r in Catalog(folder).runs()}
    skip = {"mtime_ns"}  # copies are new files
    assert {f: {k: v for k, v in r.items() if k not in skip} for f, r in got.items()} == \
        {f: {k: v for k, v in r.items() if k not in skip} for f, r in want.items()}
    assert Catalog(folder).metrics("b.mcap") == Catalog(runs["a"].parent).metrics("b.mcap")


def test_a_catalog_that_does_not_open_is_moved_aside_and_made_again(
        runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _copy(runs["a"], tmp_path)
    (tmp_path / DB_NAME).write_bytes(b"not a database" * 100)
    with pytest.raises(ValueError, match="runs index"):
        Catalog(tmp_path).runs()
    assert Catalog(tmp_path).rebuild() == 1
    assert [r["file"] for r in Catalog(tmp_path).runs()] == ["a.mcap"]
    assert len(list(tmp_path.glob(f"{DB_NAME}.unreadable-*"))) == 1
    assert "moved to" in capsys.readouterr().err


def test_a_torn_part_is_truncated_measured_from_its_data_and_its_recovery_is_recovered(
        runs: dict[str, Path], tmp_path: Path) -> None:
    data = runs["a"].read_bytes()
    part = tmp_path / "killed.mcap.part"
    part.write_bytes(data[:len(data) * 7 // 10])  # a killed logger's file: no summary
    os.utime(part, (1e9, 1e9))  # (not one still being written)
    recover(part, tmp_path / "saved.mcap")
    Catalog(tmp_path).sync()
    rows = {r["file"]: r for r in Catalog(tmp_path).runs()}
    killed, saved = rows["killed.mcap.part"], rows["saved.mcap"]
    assert (killed["state"], saved["state"]) == ("truncated", "recovered")
    # the metrics record is written as the logger closes: the .part has none, so its
    # figures are measured from what it holds, once, as it is entered
    assert killed["metrics_from"] == saved["metrics_from"] == "computed"
    assert killed["overshoot_pct"] == pytest.approx(saved["overshoot_pct"])
    assert killed["experiment"] == "step-x" and killed["seed"] == 5


def test_a_part_still_being_written_is_not_entered_until_its_run_ends(
        runs: dict[str, Path], tmp_path: Path) -> None:
    _copy(runs["a"], tmp_path, "live.mcap.part")  # mtime now: a logger is writing it
    assert Catalog(tmp_path).sync() == []


def test_sync_enters_new_and_changed_files_and_drops_gone_ones(runs: dict[str, Path],
                                                               tmp_path: Path) -> None:
    cat = Catalog(tmp_path)
    a = _copy(runs["a"], tmp_path)
    assert cat.sync() == ["a.mcap"] and cat.sync() == []
    _copy(runs["b"], tmp_path, "a.mcap")  # replaced by another run
    assert cat.sync() == ["a.mcap"] and cat.runs()[0]["seed"] == 6
    a.unlink()
    assert cat.sync() == [] and cat.runs() == [] and cat.metrics("a.mcap") == []


def test_a_busy_catalog_costs_the_run_nothing_the_next_listing_enters_it(
        runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = _copy(runs["a"], tmp_path)
    fd = os.open(tmp_path / f"{DB_NAME}.lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # another process holds the catalog
        assert record_run(p, lock_wait_s=0.2) is False
    finally:
        os.close(fd)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not entered in the catalog yet" in err[0] and "busy" in err[0]
    assert Catalog(tmp_path).sync() == ["a.mcap"]


_ENTER = """
import sys, time
from positioner.catalog.store import record_run
start = float(sys.argv[1])
while time.time() < start:
    pass
sys.exit(0 if record_run(sys.argv[2]) else 1)
"""


def test_runs_ending_at_once_all_land_and_the_catalog_stays_whole(runs: dict[str, Path],
                                                                 tmp_path: Path) -> None:
    import time

    paths = [_copy(runs[k], tmp_path, f"{k}{i}.mcap") for i in range(3) for k in ("a", "hold")]
    start = time.time() + 3.0  # every process past its imports, then all at once
    procs = [subprocess.Popen([sys.executable, "-c", _ENTER, repr(start), str(p)],
                              stderr=subprocess.PIPE, text=True) for p in paths]
    errs = [p.communicate(timeout=60)[1] for p in procs]
    assert [p.returncode for p in procs] == [0] * len(paths), errs
    rows = Catalog(tmp_path).runs()
    assert sorted(r["file"] for r in rows) == sorted(p.name for p in paths)
    n = {r["file"]: len(Catalog(tmp_path).metrics(str(r["file"]))) for r in rows}
    assert n["a0.mcap"] == n["a2.mcap"] > 0 and n["hold1.mcap"] > 0


def test_sql_spans_the_runs_channels(runs: dict[str, Path]) -> None:
    cat = Catalog(runs["a"].parent)
    got = query(cat, "SELECT run, count(*) AS n, max(seq) - min(seq) + 1 AS span "
                     "FROM estimate_pose GROUP BY run ORDER BY run")
    want = []
    for name in ("a", "b", "hold"):
        with Recording(runs[name]) as rec:
            n = rec.counts()[ch.key("sim0", ch.ESTIMATE)]
        want.append((f"{name}.mcap", n, n))
    assert got.columns == ["run", "n", "span"] and got.rows == want
    joined = query(cat, "SELECT r.seed, avg(h.A_x) FROM sensors_hall h JOIN runs r "
                        "ON r.file = h.run GROUP BY r.seed ORDER BY r.seed")
    assert [row[0] for row in joined.rows] == [1, 5, 6]


def test_the_parquet_cache_is_keyed_by_the_file_and_made_again_when_it_changes(
        runs: dict[str, Path], tmp_path: Path) -> None:
    a = _copy(runs["a"], tmp_path)
    cat = Catalog(tmp_path)
    cat.sync()
    q = "SELECT count(*) FROM command_wrench"
    first = query(cat, q).rows
    cached = list((tmp_path / CACHE / "a.mcap").glob("*/command-wrench.parquet"))
    assert len(cached) == 1
    made = cached[0].stat().st_mtime_ns
    assert query(cat, q).rows == first and cached[0].stat().st_mtime_ns == made  # reused
    shutil.copyfile(runs["hold"], a)  # the same name, another recording
    cat.sync()
    again = query(cat, q).rows
    now = list((tmp_path / CACHE / "a.mcap").glob("*/command-wrench.parquet"))
    assert len(now) == 1 and now[0] != cached[0] and again != first


def test_bad_sql_is_one_line_naming_duckdbs_complaint(runs: dict[str, Path]) -> None:
    cat = Catalog(runs["a"].parent)
    for sql, needle in (("SELEC 1", "syntax error"), ("SELECT * FROM nope", "nope"),
                        ("  ", "empty")):
        with pytest.raises(ValueError) as e:
            query(cat, sql)
        assert str(e.value).startswith("sql: ") and "\n" not in str(e.value)
        assert needle in str(e.value)


def test_a_metrics_record_that_does_not_parse_names_its_key() -> None:
    with pytest.raises(ValueError, match="step-x/x/estimate/rise_time_ms"):
        rc.RunMetrics.from_record({"schema": rc.SCHEMA,
                                   "step-x/x/estimate/rise_time_ms": "fast ms"})
    with pytest.raises(ValueError, match="schema"):
        rc.RunMetrics.from_record({"schema": "other/9"})


# -- the CLI ---------------------------------------------------------------------------------
def _cli(*args: str) -> Any:
    from typer.testing import CliRunner

    from positioner.cli.main import app

    return CliRunner().invoke(app, ["runs", *args])


def _one_error_line(res: Any, needle: str) -> None:
    assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("positioner: error: ") and needle in lines[0]
    assert res.stdout == ""


def test_cli_lists_a_folder_and_its_json(runs: dict[str, Path]) -> None:
    folder = str(runs["a"].parent)
    res = _cli(folder, "--json")
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    assert [r["file"] for r in doc["runs"]] == ["a.mcap", "b.mcap", "hold.mcap"]
    table = _cli(folder)
    assert table.exit_code == 0 and "step-x" in table.stdout and "complete" in table.stdout
    assert _cli("list", folder, "--json").stdout == res.stdout


def test_cli_compare_prints_the_difference(runs: dict[str, Path]) -> None:
    res = _cli("compare", str(runs["a"]), str(runs["b"]), "--json")
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    assert (doc["a"]["seed"], doc["b"]["seed"]) == (5, 6)
    over = next(f for f in doc["figures"] if f["quantity"] == "overshoot_pct"
                and f["source"] == "estimate")
    assert over["difference"] == pytest.approx(over["b"] - over["a"])
    assert over["a"] == entry(runs["a"]).overshoot_pct
    named = _cli("compare", "a", "b.mcap", "--dir", str(runs["a"].parent), "--json")
    assert json.loads(named.stdout)["figures"] == doc["figures"]


def test_cli_sql_and_index_json(runs: dict[str, Path], tmp_path: Path) -> None:
    res = _cli("sql", "SELECT file, seed FROM runs ORDER BY file", "--dir",
               str(runs["a"].parent), "--json")
    assert res.exit_code == 0, res.stderr
    assert json.loads(res.stdout) == [{"file": "a.mcap", "seed": 5},
                                      {"file": "b.mcap", "seed": 6},
                                      {"file": "hold.mcap", "seed": 1}]
    _copy(runs["b"], tmp_path)
    idx = _cli("index", str(tmp_path), "--json")
    assert idx.exit_code == 0 and json.loads(idx.stdout)["runs"] == 1


def test_cli_mistakes_are_one_line_and_exit_2(runs: dict[str, Path], tmp_path: Path) -> None:
    folder = str(runs["a"].parent)
    _one_error_line(_cli(str(tmp_path / "nope")), "no such folder")
    _one_error_line(_cli("index", str(runs["a"])), "is a file")
    _one_error_line(_cli("sql", "SELEC 1", "--dir", folder), "syntax error")
    _one_error_line(_cli("sql", "SELECT 1", "--dir", str(tmp_path / "nope")), "no such folder")
    _one_error_line(_cli("compare", "zzz", "a", "--dir", folder), "zzz: no such run")
    _one_error_line(_cli("compare", "", "a", "--dir", folder), "3 runs")
    assert not (tmp_path / "nope").exists()
