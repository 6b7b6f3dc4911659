"""How well a calibration decodes: a recording's Hall and laser samples decoded again
offline with any decoder parameters, and scored against the simulator's ``truth/pose``.

This is the only place a calibration meets the truth, and only to score it (DESIGN.md section
6): the fits never see it. The error is ``metrics.cyclic_error_rms`` of decoded less true x,
y (um) and psi (urad).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.segments import Segment, find_rig, segments
from positioner.sensing.decoder import DECODERS
from positioner.sensing.params import DecoderParams

from .metrics import cyclic_error_rms


@dataclass(frozen=True)
class DecodingError:
    label: str  # e.g. "datasheet", or the record's name
    decoder: str
    x_um: float
    y_um: float
    psi_urad: float
    samples: int


def decode_samples(decoder: str, params: DecoderParams, hall_v: np.ndarray,
                   laser_m: np.ndarray, start: np.ndarray) -> np.ndarray:
    """(N, 6) poses: every sample through a fresh decoder started at ``start`` (homed)."""
    dec = DECODERS[decoder](params, start_pose=np.asarray(start, dtype=float))
    out = np.empty((hall_v.shape[0], 6))
    for i in range(hall_v.shape[0]):
        out[i] = dec.decode(hall_v[i], laser_m[i]).pose
    return out


def decoding_errors(path: str | os.PathLike[str], models: Mapping[str, DecoderParams],
                    decoders: tuple[str, ...] = ("quadrature", "paper"),
                    segment: Segment | None = None, rig: str | None = None,
                    progress: Callable[[str], None] | None = None) -> list[DecodingError]:
    """Each model through each decoder over one experiment of a recording (by default its last
    calibration scan), against the truth; [] when the recording has no truth."""
    with Recording(path) as rec:
        rig = find_rig(rec) if rig is None else rig
        topics = rec.topics()
        truth_key = ch.key(rig, ch.TRUTH)
        if truth_key not in topics:
            return []
        if segment is None:
            scans = [s for s in segments(rec, rig) if s.is_calibration_scan]
            if not scans:
                raise ValueError(f"{path}: no calibration scan to score")
            segment = scans[-1]
        hall, laser, truth = (rec.read(ch.key(rig, c)) for c in (ch.HALL, ch.LASER, ch.TRUTH))
    sel = [(d["stamp_ns"] >= segment.t0_ns) & (d["stamp_ns"] <= segment.t1_ns)
           for d in (hall, laser, truth)]
    seq, hi, li = np.intersect1d(hall["seq"][sel[0]], laser["seq"][sel[1]],
                                 return_indices=True)
    seq, ti, keep = np.intersect1d(truth["seq"][sel[2]], seq, return_indices=True)
    h = hall["volts"][sel[0]][hi][keep]
    lz = laser["distances"][sel[1]][li][keep]
    t = truth["stamp_ns"][sel[2]][ti] * 1e-9
    true = np.column_stack([truth[a][sel[2]][ti] for a in ("x", "y", "psi")])
    start = np.asarray(segment.detail.get("start", [0.0] * 6), dtype=float)
    out = []
    for label, params in models.items():
        for decoder in decoders:
            if progress:
                progress(f"decoding {segment.name} with {label} ({decoder} decoder)")
            got = decode_samples(decoder, params, h, lz, start)[:, [0, 1, 5]]
            err = got - true
            out.append(DecodingError(label, decoder, cyclic_error_rms(t, err[:, 0]) * 1e6,
                                     cyclic_error_rms(t, err[:, 1]) * 1e6,
                                     cyclic_error_rms(t, err[:, 2]) * 1e6, int(seq.size)))
    return out
