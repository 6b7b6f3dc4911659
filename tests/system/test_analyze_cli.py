"""``positioner run`` then ``positioner analyze --parquet --rerun --plot --json`` and
``positioner recover`` through the real console script, on a real (short) in-process run."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from conftest import assert_one_line_error, run_cli
from mcap.reader import make_reader

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("analyze") / "hold.mcap"
    # the first in-process run after a source edit compiles the kernels (about 90 s)
    res = run_cli(["run", "hold", "--in-process", "--duration", "2", "--out", str(out)],
                  timeout=240)
    assert res.returncode == 0, res.stderr
    return out


def test_analyze_writes_parquet_rerun_and_figures_beside_the_json(recording: Path,
                                                                  tmp_path: Path) -> None:
    tables, rrd, figs = tmp_path / "tables", tmp_path / "hold.rrd", tmp_path / "figs"
    res = run_cli(["analyze", str(recording), "--parquet", str(tables), "--rerun", str(rrd),
                   "--plot", str(figs), "--json"], timeout=120)
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)  # stdout is the JSON alone
    assert [e["name"] for e in doc["experiments"]] == ["hold"] and doc["truncated"] is False

    with Recording(recording) as rec:
        counts = rec.counts()
        samples = {t for t, m in rec.topics().items() if not m.startswith("json:")}
    written = {p.name: len(pd.read_parquet(p)) for p in tables.iterdir()}
    assert written == {f"{ch.split_key(t)[1].replace('/', '-')}.parquet": counts[t]
                       for t in samples}
    assert written["sensors-hall.parquet"] == 2000  # 2 s at 1 kHz

    assert rrd.stat().st_size > 0
    assert doc["outputs"]["rerun"]["counts"]["estimate"] == counts[ch.key("sim0", ch.ESTIMATE)]

    pngs = sorted(p.name for p in figs.iterdir())
    assert pngs and all(n.endswith(".png") for n in pngs)
    assert sorted(Path(p).name for p in doc["outputs"]["plots"]) == pngs
    # one report line per output on stderr, nothing else
    assert [ln.split(":")[1].strip() for ln in res.stderr.splitlines()] == [
        "figures", "rerun", "parquet"]


def test_recover_repairs_a_cut_run_for_the_stock_reader(recording: Path, tmp_path: Path
                                                        ) -> None:
    # what a killed logger leaves: its chunks, no summary; cut inside the data end record
    with open(recording, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        last = max(c.chunk_start_offset + c.chunk_length + c.message_index_length
                   for c in summary.chunk_indexes)
        total = summary.statistics.message_count
    part = tmp_path / "hold.mcap.part"
    part.write_bytes(recording.read_bytes()[:last + 5])
    fixed = tmp_path / "fixed.mcap"
    res = run_cli(["recover", str(part), str(fixed)])
    assert res.returncode == 0, res.stderr
    assert len(res.stdout.splitlines()) == 1 and " messages saved, " in res.stdout
    assert "torn tail" in res.stdout
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        n = sum(1 for _ in reader.iter_messages())
        summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert n == summary.statistics.message_count == total
    assert res.stdout.split(": ", 1)[1].startswith(f"{n} messages saved, 0 lost, 0 chunks")
    # and the repaired file analyses like any other
    assert run_cli(["analyze", str(fixed), "--json"], timeout=120).returncode == 0
    assert_one_line_error(run_cli(["recover", str(part), str(fixed)]), "exists", "--force")
