"""A topic's Parquet file is written a few chunks at a time (issue 17 item 6: a 30-minute
recording is not held whole), a row group per batch, and reads back as ``to_dataframe``'s
frame of the whole topic."""

from __future__ import annotations

from pathlib import Path

import pandas as pd  # type: ignore[import-untyped]
import pyarrow.parquet as pq  # type: ignore[import-untyped]
import pytest

from positioner.datasets import reader as rd
from positioner.datasets.frames import to_dataframe, write_parquet
from positioner.datasets.reader import Recording

DATA = Path(__file__).parents[2] / "data"


@pytest.mark.parametrize("topic", ["positioner/sim0/sensors/hall",
                                   "positioner/sim0/estimate/pose"])
def test_parquet_in_row_groups_reads_back_as_the_whole_frame(
        topic: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(rd, "BATCH_BYTES", 1)  # a batch per chunk
    out = tmp_path / "t.parquet"
    with Recording(DATA / "reference-step-x.mcap") as rec:
        n = write_parquet(rec, topic, out)
        whole = to_dataframe(rec, topic)
    assert n == len(whole) == 1800
    pd.testing.assert_frame_equal(pd.read_parquet(out), whole)


def test_a_long_topic_gets_several_row_groups(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    from positioner.launch.inprocess import run_in_process
    from positioner.run.config import RunSpec

    path = run_in_process(RunSpec("hold", duration_s=3.0, out=tmp_path / "h.mcap")).path
    monkeypatch.setattr(rd, "BATCH_BYTES", 100_000)
    topic = "positioner/sim0/truth/pose"
    out = tmp_path / "t.parquet"
    with Recording(path) as rec:
        write_parquet(rec, topic, out)
        whole = to_dataframe(rec, topic)
    assert pq.ParquetFile(out).num_row_groups > 1
    pd.testing.assert_frame_equal(pd.read_parquet(out), whole)
