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
    cols: dict[str, np.ndarray] = {}
    for name, values in data.items():
        cols.update(_columns(message, name, values))
    stamp = data["stamp_ns"]
    time_s = (stamp - stamp[0]) * 1e-9 if len(stamp) else np.zeros(0)
    return pd.DataFrame(cols, index=pd.Index(time_s, name="time_s"))


def to_parquet(path: Recording | str | os.PathLike[str], topic: str,
               out: str | os.PathLike[str]) -> Path:
    """Write one topic to Parquet (needs pyarrow); written to a temp name, then renamed."""
    out = Path(out)
    tmp = out.with_name(out.name + ".part")
    to_dataframe(path, topic).to_parquet(tmp)
    os.replace(tmp, out)
    return out
