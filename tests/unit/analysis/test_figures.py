"""The figure writer on small synthetic recordings: which PNGs appear, that they are whole,
and that recordings without experiments (or without anything) behave."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np

from positioner.analysis.figures import write_all
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec, encode_json
from positioner.datasets.mcap_io import RunWriter

RIG = "sim0"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
WN, ZETA = 2 * math.pi * 40.0, 0.456  # about 20 % overshoot (Section V, Fig. 4)


def response(t: np.ndarray) -> np.ndarray:
    """Unit step response of a second-order loop, 0 before the step."""
    wd = WN * math.sqrt(1 - ZETA**2)
    tt = np.clip(t, 0, None)
    r = 1 - np.exp(-ZETA * WN * tt) * (np.cos(wd * tt) + ZETA / math.sqrt(1 - ZETA**2)
                                       * np.sin(wd * tt))
    return np.where(t >= 0, r, 0.0)


def write_run(path: Path, experiments: bool = True, truth: bool = True) -> Path:
    """A 1 s hold then step-x (four 100 um steps up and down), at 1 kHz, with noise."""
    rng = np.random.default_rng(2)
    hold_n, step_n = 1000, 3400
    n = hold_n + step_n
    t = np.arange(n) * 1e-3
    sp = np.zeros(n)
    platen = np.zeros(n)
    ts = t[hold_n:] - t[hold_n]
    for k in range(4):
        up, down = 0.2 + 0.8 * k, 0.6 + 0.8 * k
        sp[hold_n:] += 100e-6 * ((ts >= up).astype(float) - (ts >= down))
        platen[hold_n:] += 100e-6 * (response(ts - up) - response(ts - down))
    platen += rng.normal(0, 0.5e-6, n)
    est = platen + rng.normal(0, 1e-6, n)
    stamps = (np.arange(n) * 1_000_000).astype(np.int64)
    e_c, t_c, s_c = codec("EstimatePose"), codec("TruthPose"), codec("SetpointPose")
    with RunWriter(path, fsync=False) as w:
        ids = {c: w.channel(ch.key(RIG, c), c.message)
               for c in (ch.EVENTS, ch.ESTIMATE, ch.TRUTH, ch.SETPOINT)}
        for i in range(n):
            s = int(stamps[i])
            w.write(ids[ch.ESTIMATE], e_c.pack(s, i, est[i], 0.0, 0.0, 0.0, 0.0, 0.0,
                                               0, 0, 0, 0, 0.0), s, sequence=i)
            w.write(ids[ch.SETPOINT], s_c.pack(s, i, sp[i], 0.0, 0.0, 0.0, 0.0, 0.0), s,
                    sequence=i)
            if truth:
                w.write(ids[ch.TRUTH], t_c.pack(s, i, platen[i], 0.0, 0.0, 0.0, 0.0, 0.0,
                                                [0.0] * 6), s, sequence=i)
        if experiments:
            for index, (name, figures, a, b) in enumerate(
                    [("hold", ["noise"], 0, hold_n), ("step-x", ["step"], hold_n, n)]):
                detail = {"name": name, "index": index, "figures": figures}
                for kind, k in (("experiment_start", a), ("experiment_end", b)):
                    s = int(stamps[k]) if k < n else int(stamps[-1]) + 1_000_000
                    w.write(ids[ch.EVENTS], encode_json({"stamp_ns": s, "node": "source",
                                                         "type": kind, "detail": detail}), s)
    return path


def assert_whole_pngs(paths: list[Path], out: Path) -> None:
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == PNG_MAGIC, p
        assert data[12:16] == b"IHDR" and data[-8:-4] == b"IEND", p  # not cut short
        width, height = struct.unpack(">II", data[16:24])
        assert 600 <= width <= 2000 and 300 <= height <= 1400, (p, width, height)
        assert 10_000 < len(data) < 2_000_000, p
    # nothing half-written or temporary is left beside them
    assert sorted(out.iterdir()) == sorted(paths)


def test_a_hold_and_a_step_experiment_give_fig4_and_the_noise_plots(tmp_path: Path) -> None:
    out = tmp_path / "figs"
    seen: list[str] = []
    paths = write_all(write_run(tmp_path / "run.mcap"), out, progress=seen.append)
    assert [p.name for p in paths] == [
        "fig4-step-x.png", "noise-psd-hold.png", "noise-cumrms-hold.png",
        "noise-allan-hold.png"]
    assert seen == [p.name for p in paths]
    assert_whole_pngs(paths, out)


def test_a_recording_without_experiments_gets_noise_plots_of_its_flat_part(
        tmp_path: Path) -> None:
    out = tmp_path / "figs"
    paths = write_all(write_run(tmp_path / "bare.mcap", experiments=False, truth=False), out)
    assert [p.name for p in paths] == ["noise-psd-flat.png", "noise-cumrms-flat.png",
                                       "noise-allan-flat.png"]
    assert_whole_pngs(paths, out)


def test_an_empty_recording_writes_nothing(tmp_path: Path) -> None:
    with RunWriter(tmp_path / "empty.mcap", fsync=False):
        pass
    out = tmp_path / "figs"
    assert write_all(tmp_path / "empty.mcap", out) == []
    assert list(out.iterdir()) == []
