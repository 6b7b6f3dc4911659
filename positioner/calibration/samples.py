"""The samples a calibration is fitted to: one scan's Hall voltages and laser distances,
paired by seq (``Scan``), and the one-line error of a scan that cannot be calibrated from.

``scans`` finds a scan in a recording; the calibrator node collects one from the bus; both
build the ``Scan`` with ``scan_from_channels``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np


class CalibrationError(ValueError):
    """A scan that cannot be calibrated from; the message is one line."""


@dataclass(frozen=True)
class Scan:
    """The samples of one calibration scan: Hall voltages and laser distances paired by seq."""

    seq: np.ndarray  # (N,)
    stamp_ns: np.ndarray  # (N,)
    hall_v: np.ndarray  # (N, 6)
    laser_m: np.ndarray  # (N, 3)
    start: np.ndarray  # (6,) the homed pose the scan began from (decoders start there)
    source: str = ""

    @property
    def t0_ns(self) -> int:
        return int(self.stamp_ns[0])

    @property
    def t1_ns(self) -> int:
        return int(self.stamp_ns[-1])

    def digest(self) -> str:
        """sha256 of the data (seq, stamps, voltages, distances, little-endian): the same
        samples give the same digest however they were collected."""
        h = hashlib.sha256()
        for a, dt in ((self.seq, "<u8"), (self.stamp_ns, "<i8"), (self.hall_v, "<f8"),
                      (self.laser_m, "<f8")):
            h.update(np.ascontiguousarray(a, dtype=dt).tobytes())
        return h.hexdigest()


def scan_from_channels(hall: dict[str, np.ndarray], laser: dict[str, np.ndarray],
                       t0_ns: int, t1_ns: int, start: np.ndarray, source: str = "") -> Scan:
    """The scan between two stamps (inclusive) from decoded ``sensors/hall`` and
    ``sensors/laser`` columns; samples are paired by seq."""
    hs = (hall["stamp_ns"] >= t0_ns) & (hall["stamp_ns"] <= t1_ns)
    ls = (laser["stamp_ns"] >= t0_ns) & (laser["stamp_ns"] <= t1_ns)
    common, hi, li = np.intersect1d(hall["seq"][hs], laser["seq"][ls], return_indices=True)
    if common.size == 0:
        raise CalibrationError("no paired Hall and laser samples in the scan's time range")
    h_idx, l_idx = np.flatnonzero(hs)[hi], np.flatnonzero(ls)[li]
    return Scan(common.astype(np.uint64), hall["stamp_ns"][h_idx].astype(np.int64),
                np.asarray(hall["volts"][h_idx], dtype=float),
                np.asarray(laser["distances"][l_idx], dtype=float),
                np.asarray(start, dtype=float), source)
