"""Position noise of a recording: the stretches it is read over, the signals of each, and the
noise report (schema ``positioner.noise/1``).

A stretch (``Part``) is a hold experiment (one with the ``noise`` figure, less its first
``HOLD_SKIP_S``) or a flat part of the setpoint. Its signals are the estimate (what the
controller sees) and, where the simulator recorded ``truth/pose``, the platen's own motion
and the decoder's error; each gets every figure of ``noise_stats.axis_noise``.
``noise_report`` returns them JSON-able in um / urad (the report is an edge, STYLE.md
habit 4).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.segments import Segment, find_rig, segments, slice_channel

from .noise_stats import BANDS_HZ, NPERSEG, AxisNoise, axis_noise
from .reading import Channels, Columns
from .units import AXES, unit

SCHEMA = "positioner.noise/1"
HOLD_SKIP_S = 0.2  # as the paper table: the first 200 ms of a hold may still carry a transient
FLAT_MIN_SAMPLES = 500  # a flat part shorter than 0.5 s at 1 kHz says little about < 2 Hz
FLAT_SETTLE_S = 0.3  # past the settling time (< 220 ms, Section V) after a setpoint change
FLAT_ATOL = 1e-12  # m or rad: a setpoint that moves less than this between samples is flat


def align(estimate: Columns, truth: Columns
          ) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into estimate, into truth) of the samples both hold: by ``seq`` when both
    carry it (the estimate answers the sensor sample of the same seq), else by ``stamp_ns``."""
    key = "seq" if "seq" in estimate and "seq" in truth else "stamp_ns"
    a, b = np.asarray(estimate[key]), np.asarray(truth[key])
    if a.shape == b.shape and (a == b).all() and (np.diff(a) > 0).all():
        return np.arange(a.size), np.arange(b.size)  # the usual case: the same samples
    _, ie, it = np.intersect1d(np.asarray(estimate[key]), np.asarray(truth[key]),
                               assume_unique=False, return_indices=True)
    return ie, it


def decoder_error(estimate: Columns, truth: Columns,
                  axes: Sequence[str] = AXES) -> Columns:
    """estimate - truth per axis on the aligned samples, with the estimate's ``stamp_ns``;
    ``truth`` comes back on the same samples as ``platen`` is what the platen did."""
    ie, it = align(estimate, truth)
    out = {"stamp_ns": np.asarray(estimate["stamp_ns"])[ie]}
    for a in axes:
        out[a] = np.asarray(estimate[a], dtype=float)[ie] - np.asarray(truth[a], dtype=float)[it]
    return out


@dataclass(frozen=True)
class FlatPart:
    """Samples ``t0_ns <= stamp_ns < t1_ns`` over which the setpoint was constant (after the
    settle time)."""

    t0_ns: int
    t1_ns: int
    samples: int  # setpoint samples in the part


def flat_parts(stamp_ns: np.ndarray, setpoint: Columns | np.ndarray,
               min_samples: int = FLAT_MIN_SAMPLES, settle_s: float = FLAT_SETTLE_S,
               atol: float = FLAT_ATOL) -> list[FlatPart]:
    """Parts where the setpoint is constant in all axes for at least ``min_samples`` samples,
    each begun ``settle_s`` after the change before it (and after the record's start: the
    platen may still be settling from whatever came before). ``setpoint``: the columns of
    ``setpoint/pose`` (the six axes are used) or an (N, k) array."""
    stamp = np.asarray(stamp_ns, dtype=np.int64)
    if isinstance(setpoint, dict):
        q = np.column_stack([np.asarray(setpoint[a], dtype=float) for a in AXES])
    else:
        q = np.asarray(setpoint, dtype=float).reshape(stamp.size, -1)
    if stamp.size == 0:
        return []
    change = np.any(np.abs(np.diff(q, axis=0)) > atol, axis=1)
    # run k starts at sample starts[k] (first sample at the new value) and ends before ends[k]
    starts = np.concatenate([[0], np.flatnonzero(change) + 1])
    ends = np.concatenate([starts[1:], [stamp.size]])
    settle_ns = int(round(settle_s * 1e9))
    out = []
    for a, b in zip(starts, ends):
        t0 = int(stamp[a]) + settle_ns
        first = int(np.searchsorted(stamp[a:b], t0)) + a
        n = int(b - first)
        if n >= min_samples:
            t1 = int(stamp[b]) if b < stamp.size else int(stamp[-1]) + 1
            out.append(FlatPart(int(stamp[first]), t1, n))
    return out


# -- the stretches of a recording ---------------------------------------------------------
def _fs(stamp_ns: np.ndarray) -> float:
    return 1.0 / (float(np.median(np.diff(stamp_ns))) * 1e-9)


def _window(data: Columns | None, t0_ns: int, t1_ns: int
            ) -> Columns | None:
    if data is None:
        return None
    out = slice_channel(data, Segment("", 0, t0_ns, t1_ns))
    return out if out["stamp_ns"].size else None


@dataclass(frozen=True)
class Part:
    """A stretch analysed for noise: a hold experiment or a flat part of the setpoint."""

    name: str
    kind: str  # "hold" | "flat"
    experiment: str  # the experiment it lies in ("" outside any)
    t0_ns: int
    t1_ns: int


def part_signals(estimate: Columns, truth: Columns | None,
                 part: Part) -> dict[str, Columns]:
    """The signals whose noise a part shows: ``estimate`` (what the controller sees), and with
    truth ``platen`` (the truth: the platen's own motion) and ``decoder_error`` (estimate -
    truth on the same samples)."""
    est = _window(estimate, part.t0_ns, part.t1_ns)
    if est is None:
        return {}
    out = {"estimate": est}
    tru = _window(truth, part.t0_ns, part.t1_ns)
    if tru is not None:
        ie, it = align(est, tru)
        if ie.size >= 4:
            out["platen"] = {k: np.asarray(v)[it] for k, v in tru.items() if k in (*AXES,
                                                                                    "stamp_ns")}
            out["decoder_error"] = decoder_error(est, tru)
    return out


def signals_noise(signals: dict[str, Columns], axes: Sequence[str] = AXES,
                  trend: str = "linear") -> dict[str, dict[str, AxisNoise]]:
    """``axis_noise`` of every axis of every signal of a part (``part_signals``)."""
    out: dict[str, dict[str, AxisNoise]] = {}
    for name, d in signals.items():
        stamp = np.asarray(d["stamp_ns"])
        if stamp.size < 4:
            continue
        fs = _fs(stamp)
        t = (stamp - stamp[0]) * 1e-9
        out[name] = {a: axis_noise(d[a], fs, t, trend) for a in axes if a in d}
    return out


def find_parts(rec: Recording, rig: str, setpoint: Columns | None,
               which: str = "auto", min_samples: int = FLAT_MIN_SAMPLES,
               settle_s: float = FLAT_SETTLE_S) -> list[Part]:
    """The stretches to analyse. ``which``: ``holds`` (experiments with the ``noise``
    figure, less their first ``HOLD_SKIP_S``), ``flat`` (flat parts of the setpoint over the
    whole run), ``all`` (both), ``auto`` (the holds, else the flat parts)."""
    if which not in ("auto", "holds", "flat", "all"):
        raise ValueError(f"parts must be one of auto, holds, flat, all; not {which!r}")
    segs = segments(rec, rig)
    holds = [Part(s.name, "hold", s.name, s.t0_ns + int(HOLD_SKIP_S * 1e9), s.t1_ns)
             for s in segs if "noise" in s.figures and s.t1_ns > s.t0_ns]
    flats: list[Part] = []
    if setpoint is not None and (which in ("flat", "all") or (which == "auto" and not holds)):
        for k, fp in enumerate(flat_parts(setpoint["stamp_ns"], setpoint, min_samples,
                                          settle_s)):
            inside = [s.name for s in segs if s.t0_ns <= fp.t0_ns < s.t1_ns]
            flats.append(Part(f"flat-{k}", "flat", inside[0] if inside else "",
                              fp.t0_ns, fp.t1_ns))
    return (holds if which != "flat" else []) + flats


def noise_report(recording: str | os.PathLike[str] | Recording, parts: str = "auto",
                 rig: str | None = None, trend: str = "linear", spectra: bool = False,
                 min_samples: int = FLAT_MIN_SAMPLES, settle_s: float = FLAT_SETTLE_S
                 ) -> dict[str, object]:
    """Noise figures of a recording's holds or flat parts (``find_parts``), for
    ``estimate/pose`` and, where the simulator recorded ``truth/pose``, for the platen's own
    motion and the decoder's error. JSON-able; values in um (x, y, z) and urad (angles)."""
    own = not isinstance(recording, Recording)
    rec = recording if isinstance(recording, Recording) else Recording(recording)
    try:
        rig = find_rig(rec) if rig is None else rig
        chans = Channels(rec, rig)
        est, truth, sp = chans.read(ch.ESTIMATE), chans.read(ch.TRUTH), chans.read(ch.SETPOINT)
        out_parts = []
        if est is not None:
            for part in find_parts(rec, rig, sp, parts, min_samples, settle_s):
                sig = part_signals(est, truth, part)
                if not sig or sig["estimate"]["stamp_ns"].size < 4:
                    continue
                figures = signals_noise(sig, AXES, trend)
                entry: dict[str, object] = {
                    "name": part.name, "kind": part.kind, "experiment": part.experiment,
                    "t0_ns": part.t0_ns, "t1_ns": part.t1_ns,
                    "duration_s": (part.t1_ns - part.t0_ns) * 1e-9,
                    "samples": int(sig["estimate"]["stamp_ns"].size),
                }
                for name, per_axis in figures.items():
                    entry[name] = {a: {"unit": unit(a)[1], **n.to_json(unit(a)[0], spectra)}
                                   for a, n in per_axis.items()}
                out_parts.append(entry)
        return {
            "schema": SCHEMA,
            "recording": str(rec.path),
            "rig": rig,
            "decoder": rec.metadata().get("config", {}).get("decoder", "unknown"),
            "truth": truth is not None,
            "trend": trend,
            "psd": {"method": "welch", "window": "hann", "nperseg_min": NPERSEG,
                    "nperseg": "max(nperseg_min, 2**floor(log2(N/8))), at most N",
                    "detrend": "linear", "scaling": "density", "one_sided": True},
            "allan": {"estimator": "overlapping", "tau_max_fraction": 0.1},
            "bands_hz": [[lo, None if math.isinf(hi) else hi] for lo, hi in BANDS_HZ],
            "flat": {"min_samples": min_samples, "settle_s": settle_s, "atol": FLAT_ATOL},
            "hold_skip_s": HOLD_SKIP_S,
            "parts": out_parts,
        }
    finally:
        if own:
            rec.close()


def report_path(recording: str | os.PathLike[str]) -> Path:
    """Where a report of ``run.mcap`` goes by default: ``run.noise.json`` beside it."""
    p = Path(recording)
    return p.with_name(p.name.removesuffix(".part").removesuffix(".mcap") + ".noise.json")


__all__ = ["FLAT_ATOL", "FLAT_MIN_SAMPLES", "FLAT_SETTLE_S", "HOLD_SKIP_S", "SCHEMA",
           "FlatPart", "Part", "align", "decoder_error", "find_parts", "flat_parts",
           "noise_report", "part_signals", "report_path", "signals_noise"]
