"""``positioner analyze``: the table and its JSON stay as they were; ``--parquet`` and
``--rerun`` write whole files; every mistake a user can make is one line and exit code 2
(DESIGN.md section 8), and a truncated recording is analysed after one warning line."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from typer.testing import CliRunner

from positioner.cli.analyze import Stages
from positioner.cli.main import app
from positioner.datasets.reader import Recording

GOLDEN = Path(__file__).parents[2] / "data" / "golden-small.mcap"
FIRST_CHUNK = (5344, 399)  # (offset, length) of the golden file's first chunk (its index)


def _analyze(*args: str) -> Any:
    return CliRunner().invoke(app, ["analyze", *args])


def _one_error_line(res: Any, *needles: str) -> str:
    assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("positioner: error: "), res.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    assert res.stdout == ""
    return str(lines[0])


def test_json_output_keeps_its_keys_and_adds_nothing_unasked() -> None:
    res = _analyze(str(GOLDEN), "--json")
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    # the documented schema (docs/report-schema.md), versioned
    assert doc["schema"] == "positioner.report/1"
    assert set(doc) == {"schema", "recording", "rig", "decoder", "truncated", "undecodable",
                        "experiments", "channels", "run_end", "accounting", "rows", "model",
                        "passed", "failed", "realtime"}
    assert doc["rig"] == "golden" and doc["truncated"] is False and res.stderr == ""


def test_table_output_names_the_recording() -> None:
    res = _analyze(str(GOLDEN))
    assert res.exit_code == 0, res.stderr
    assert "Paper vs measured: golden-small.mcap" in res.stdout


def test_parquet_writes_one_whole_file_per_sample_channel(tmp_path: Path) -> None:
    out = tmp_path / "tables"
    res = _analyze(str(GOLDEN), "--parquet", str(out), "--json")
    assert res.exit_code == 0, res.stderr
    names = {"sensors-hall.parquet": "sensors/hall", "estimate-pose.parquet": "estimate/pose",
             "status-loop.parquet": "status/loop"}
    assert sorted(p.name for p in out.iterdir()) == sorted(names)  # no temporary left
    with Recording(GOLDEN) as rec:
        counts = rec.counts()
    for name, suffix in names.items():
        assert len(pd.read_parquet(out / name)) == counts[f"positioner/golden/{suffix}"]
    hall = pd.read_parquet(out / "sensors-hall.parquet")
    assert {"A_x", "C_y", "seq", "log_time_ns"} <= set(hall.columns)
    assert json.loads(res.stdout)["outputs"]["parquet"] == {
        str(out / n): counts[f"positioner/golden/{s}"] for n, s in sorted(names.items())}
    line = res.stderr.strip()
    assert line.startswith("positioner: parquet: 3 files written to ") and "\n" not in line


def test_rerun_writes_the_rrd_and_prints_its_counts(tmp_path: Path) -> None:
    rrd = tmp_path / "golden.rrd"
    res = _analyze(str(GOLDEN), "--rerun", str(rrd))
    assert res.exit_code == 0, res.stderr
    assert rrd.stat().st_size > 0
    assert f"positioner: rerun: {rrd} written (" in res.stderr and "6 estimate" in res.stderr


def test_a_truncated_recording_gets_one_warning_line_and_is_analysed(tmp_path: Path) -> None:
    part = tmp_path / "run.mcap.part"
    part.write_bytes(GOLDEN.read_bytes()[:sum(FIRST_CHUNK) + 60])  # first chunk and its index
    res = _analyze(str(part), "--json")
    assert res.exit_code == 0, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("positioner: warning: "), res.stderr
    assert "truncated" in lines[0] and "positioner recover" in lines[0]
    assert json.loads(res.stdout)["truncated"] is True


@pytest.mark.parametrize(("make", "needle"), [
    (lambda d: d / "missing.mcap", "no such file"),
    (lambda d: d, "is a directory"),
    (lambda d: _write(d / "notes.mcap", b"not a recording\n"), "not an MCAP file"),
    (lambda d: _write(d / "empty.mcap", b""), "not an MCAP file"),
])
def test_a_bad_recording_path_is_one_error_line(tmp_path: Path, make: Any, needle: str) -> None:
    _one_error_line(_analyze(str(make(tmp_path))), needle)


def test_a_corrupt_chunk_is_analysed_around_with_one_warning_that_points_to_recover(
        tmp_path: Path) -> None:
    blob = bytearray(GOLDEN.read_bytes())
    blob[FIRST_CHUNK[0] + FIRST_CHUNK[1] // 2] ^= 0x40
    blob[FIRST_CHUNK[0] + FIRST_CHUNK[1] // 2 + 100] ^= 0x40  # two bytes: not repairable
    bad = _write(tmp_path / "bad.mcap", bytes(blob))
    res = _analyze(str(bad), "--json")
    assert res.exit_code == 0, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("positioner: warning: "), lines
    assert "1 damaged chunk" in lines[0] and "positioner recover" in lines[0]
    doc = json.loads(res.stdout)
    assert doc["damage"][0]["offset"] == FIRST_CHUNK[0] and doc["damage"][0]["kept"] == 0
    with Recording(GOLDEN) as rec:
        total = sum(rec.counts().values())
    assert sum(c["messages"] for c in doc["channels"].values()) == total - doc["damage"][0]["lost"]


def test_one_wrong_byte_is_repaired_and_said(tmp_path: Path) -> None:
    blob = bytearray(GOLDEN.read_bytes())
    blob[FIRST_CHUNK[0] + FIRST_CHUNK[1] // 2] ^= 0x40
    bad = _write(tmp_path / "bad.mcap", bytes(blob))
    res, ref = _analyze(str(bad), "--json"), _analyze(str(GOLDEN), "--json")
    assert res.exit_code == 0, res.stderr
    assert "repaired" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    got, want = json.loads(res.stdout), json.loads(ref.stdout)
    assert got["rows"] == want["rows"] and got["channels"] == want["channels"]


def test_an_unusable_output_place_is_one_error_line_before_any_work(tmp_path: Path) -> None:
    a_file = _write(tmp_path / "a-file", b"x")
    _one_error_line(_analyze(str(GOLDEN), "--parquet", str(a_file)), "--parquet",
                    "not a directory")
    _one_error_line(_analyze(str(GOLDEN), "--plot", str(a_file / "figs")), "--plot",
                    "cannot write", "Not a directory")
    _one_error_line(_analyze(str(GOLDEN), "--rerun", str(tmp_path)), "--rerun",
                    "is a directory")
    _one_error_line(_analyze(str(GOLDEN), "--rerun", str(a_file / "x.rrd")), "--rerun")
    _one_error_line(_analyze(str(GOLDEN), "--rerun", str(tmp_path / "x.mcap")), ".rrd")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through mode bits")
def test_a_read_only_output_directory_is_one_error_line(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    _one_error_line(_analyze(str(GOLDEN), "--parquet", str(ro)), "cannot write")


def test_the_progress_bar_fills_each_stage_in_its_share() -> None:
    seen: list[tuple[str, float]] = []
    stages = Stages(["read", "plot", "export"], show=True)
    assert stages._bar is not None

    def spy(task: Any, **kw: Any) -> None:
        seen.append((kw.get("description", ""), kw.get("completed", -1.0)))

    stages._bar.update = spy  # type: ignore[method-assign]
    stages.stage("read")(0.5, 1.0)
    stages.stage("export")(3, 4)
    assert seen == [("read", 0), ("", 0.5), ("export", 2), ("", 2.75)]
    silent = Stages(["read"], show=False)
    silent.stage("read")(1, 2)  # no bar: nothing drawn, nothing raised
    assert silent._bar is None


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def test_a_long_recording_is_plotted_and_exported_in_windows_and_says_its_decimation(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A real in-process hold with the windows forced on (issue 17 item 6): the noise PNGs,
    and a Rerun file whose series are the envelope of every N samples, N in the output."""
    import math

    from positioner.analysis import rerun_windowed, windowed

    hold = Path(__file__).parents[2] / "data" / "reference-hold.mcap"
    monkeypatch.setattr(windowed, "LONG_SAMPLES", 300)
    monkeypatch.setattr(rerun_windowed, "ENVELOPE_PAIRS", 100)
    with Recording(hold) as rec:
        n = max(v for k, v in rec.counts().items()
                if k.endswith(("/truth/pose", "/estimate/pose", "/setpoint/pose")))
    every = math.ceil(n / 100)
    figs, rrd = tmp_path / "figs", tmp_path / "hold.rrd"
    res = _analyze(str(hold), "--json", "--plot", str(figs), "--rerun", str(rrd))
    assert res.exit_code == 0, res.stderr
    out = json.loads(res.stdout)["outputs"]
    assert sorted(p.name for p in figs.iterdir()) == [
        "noise-allan-hold.png", "noise-cumrms-hold.png", "noise-psd-hold.png"]
    counts = out["rerun"]["counts"]
    assert every > 1 and counts["decimation"] == every
    assert counts["estimate"] <= 2 * math.ceil(n / every)
    assert (f"a long recording: each series the min and max of every {every} samples"
            in res.stderr)
