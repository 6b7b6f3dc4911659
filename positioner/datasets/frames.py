"""Recordings as pandas DataFrames and Parquet files, for analysis outside this package.

One row per message, indexed by ``time_s``: the sample's source clock (``stamp_ns``) in seconds
from the first sample of the topic, because the source clock is what the controller and the
paper's timing refer to; ``log_time_ns`` stays as a column. Doubles fields are expanded into one
column per element, named after the element where the spec says what it is.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd  # type: ignore[import-untyped]  # (no pandas-stubs among the dependencies)

from positioner.datasets.reader import Recording

# (message, doubles field) -> element names, in the order of schema.py's field docs
ELEMENT_NAMES: dict[tuple[str, str], tuple[str, ...]] = {
    ("HallSample", "volts"): ("A_x", "A_y", "B_x", "B_y", "C_x", "C_y"),
    ("LaserSample", "distances"): ("laser_1", "laser_2", "laser_3"),
    ("TruthPose", "twist"): ("vx", "vy", "vz", "wx", "wy", "wz"),
    ("Wrench", "values"): ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz"),
    ("PhaseCurrents", "currents"): tuple(f"i{a}{p}" for a in "123" for p in "ABC"),
}


def _columns(message: str, name: str, values: np.ndarray) -> dict[str, np.ndarray]:
    if values.ndim == 1:
        return {name: values}
    names = ELEMENT_NAMES.get((message, name))
    if names is None or len(names) != values.shape[1]:
        names = tuple(f"{name}_{i}" for i in range(values.shape[1]))
    return {n: values[:, i] for i, n in enumerate(names)}


def to_dataframe(recording: Recording | str | os.PathLike[str], topic: str) -> pd.DataFrame:
    """One topic of a recording as a DataFrame indexed by ``time_s`` (see module doc)."""
    rec = recording if isinstance(recording, Recording) else Recording(recording)
    try:
        message = rec.topics().get(topic, "")
        data = rec.read(topic)
    finally:
        if rec is not recording:
            rec.close()
    stamp = data["stamp_ns"]
    return _frame(message, data, int(stamp[0]) if len(stamp) else 0)


def _frame(message: str, data: dict[str, np.ndarray], first_ns: int) -> pd.DataFrame:
    cols: dict[str, np.ndarray] = {}
    for name, values in data.items():
        cols.update(_columns(message, name, values))
    time_s = (data["stamp_ns"] - first_ns) * 1e-9
    return pd.DataFrame(cols, index=pd.Index(time_s, name="time_s"))


def to_parquet(path: Recording | str | os.PathLike[str], topic: str,
               out: str | os.PathLike[str]) -> Path:
    """Write one topic to Parquet (needs pyarrow); written to a temp name, then renamed."""
    out = Path(out)
    tmp = out.with_name(out.name + ".part")
    write_parquet(path, topic, tmp)
    os.replace(tmp, out)
    return out


def write_parquet(recording: Recording | str | os.PathLike[str], topic: str,
                  out: str | os.PathLike[str]) -> int:
    """Write one topic to the Parquet file ``out`` a few chunks at a time, a row group per
    batch (``Recording.batches``: a long recording is not held whole); what pandas reads
    back is ``to_dataframe``'s frame. Returns the rows written."""
    import pyarrow as pa  # type: ignore[import-untyped]
    import pyarrow.parquet as pq  # type: ignore[import-untyped]

    rec = recording if isinstance(recording, Recording) else Recording(recording)
    writer = None
    rows = 0
    try:
        message = rec.topics().get(topic, "")
        first: int | None = None
        for batch in rec.batches({topic: None}):
            data = batch[topic]
            if not len(data["stamp_ns"]):
                continue
            first = int(data["stamp_ns"][0]) if first is None else first
            table = pa.Table.from_pandas(_frame(message, data, first), preserve_index=True)
            if writer is None:
                writer = pq.ParquetWriter(str(out), table.schema)
            writer.write_table(table)
            rows += table.num_rows
        if writer is None:  # no rows: the empty frame's file
            _frame(message, rec.read(topic), 0).to_parquet(out)
    finally:
        if writer is not None:
            writer.close()
        if rec is not recording:
            rec.close()
    return rows
