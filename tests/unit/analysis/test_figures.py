"""The figure writer on small synthetic recordings: which PNGs appear, that they are whole,
and that recordings without experiments (or without anything) behave; and that a long
recording's figures, read a few chunks at a time (issue 17 item 6; here a small file with the
windows forced on: ``windowed.LONG_SAMPLES`` lowered, ``Recording.batches`` cut small), are
drawn from what the whole channels give: the experiments' rows equal, the noise figures equal
within rounding."""

from __future__ import annotations

import math
import struct
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from positioner.analysis import figures as fg
from positioner.analysis import windowed
from positioner.analysis.figures import write_all
from positioner.analysis.measure import measure
from positioner.analysis.noise_stats import AxisNoise
from positioner.datasets import channels as ch
from positioner.datasets import reader as rd
from positioner.datasets.codec import codec, encode_json
from positioner.datasets.mcap_io import RunWriter
from positioner.datasets.reader import Recording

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


def write_run(path: Path, experiments: bool = True, truth: bool = True,
              step_n: int = 3400) -> Path:
    """A 1 s hold then step-x (four 100 um steps up and down), at 1 kHz, with noise
    (``step_n=0``: the hold alone)."""
    rng = np.random.default_rng(2)
    hold_n = 1000
    n = hold_n + step_n
    t = np.arange(n) * 1e-3
    sp = np.zeros(n)
    platen = np.zeros(n)
    ts = t[hold_n:] - hold_n * 1e-3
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
                    [("hold", ["noise"], 0, hold_n), ("step-x", ["step"], hold_n, n)][
                        :2 if step_n else 1]):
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


# -- a long recording, read in windows ------------------------------------------------------
RTOL = 1e-9  # the streamed noise sums in another order: rounding, no more


def _windows_on(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every experiment "long", read in many batches, and no channel read whole."""
    monkeypatch.setattr(windowed, "LONG_SAMPLES", 300)
    monkeypatch.setattr(rd, "BATCH_BYTES", 60_000)

    def whole(self: Recording, topic: str, *args: object, **kw: object) -> None:
        raise AssertionError(f"{topic} read whole")

    monkeypatch.setattr(Recording, "read", whole)


def _sources(path: Path, measured: bool = False) -> fg.Sources:
    """The figures' sources; with ``measured``, from the report's measurement as ``analyze
    --plot`` draws them (a long hold's noise not streamed again)."""
    with Recording(path) as rec:
        return fg.sources(rec, "sim0", measure(rec) if measured else None)


def _same_noise(a: AxisNoise, b: AxisNoise, where: str) -> None:
    for f in fields(AxisNoise):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, tuple):
            np.testing.assert_allclose(np.asarray(x, dtype=float), np.asarray(y, dtype=float),
                                       rtol=RTOL, err_msg=f"{where}.{f.name}")
        elif isinstance(x, np.ndarray):
            top = float(np.nanmax(np.abs(y))) if y.size else 0.0
            np.testing.assert_allclose(x, y, rtol=RTOL, atol=RTOL * top,
                                       err_msg=f"{where}.{f.name}")
        elif isinstance(x, float):
            # a slope or mean of ~0 carries the rounding of the sums: against the rms
            scale = max(abs(b.rms), abs(b.mean))
            assert x == pytest.approx(y, rel=1e-7, abs=1e-7 * scale) or (
                math.isnan(x) and math.isnan(y)), f"{where}.{f.name}"
        else:
            assert x == y, f"{where}.{f.name}"


def _same_sources(got: fg.Sources, want: fg.Sources) -> None:
    assert [s.name for s, *_ in got.experiments] == [s.name for s, *_ in want.experiments]
    for (s, *cols), (s2, *cols2) in zip(got.experiments, want.experiments, strict=True):
        assert (s.t0_ns, s.t1_ns) == (s2.t0_ns, s2.t1_ns)
        for c, c2 in zip(cols, cols2, strict=True):
            assert (c is None) == (c2 is None)
            if c is not None and c2 is not None:
                # the windows keep the pose and its stamps, all a figure draws
                assert set(windowed.AXIS_FIELDS) <= c.keys() <= c2.keys()
                for k in c:
                    np.testing.assert_array_equal(c[k], c2[k], err_msg=f"{s.name} {k}")
    assert [p for p, _ in got.noise] == [p for p, _ in want.noise]
    for (part, figs), (_, figs2) in zip(got.noise, want.noise, strict=True):
        assert figs.keys() == figs2.keys()
        for sig, per in figs.items():
            assert per.keys() == figs2[sig].keys()
            for axis, n in per.items():
                _same_noise(n, figs2[sig][axis], f"{part.name}/{sig}/{axis}")


def test_the_figures_in_windows_are_drawn_from_what_the_whole_channels_give(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_run(tmp_path / "run.mcap")
    whole = _sources(path)
    assert [s.name for s, *_ in whole.experiments] == ["step-x"]
    assert [p.name for p, _ in whole.noise] == ["hold"]
    assert set(whole.noise[0][1]) == {"estimate", "platen", "decoder_error"}
    _windows_on(monkeypatch)
    parts = _sources(path)
    _same_sources(parts, whole)
    _same_sources(_sources(path, measured=True), whole)


def test_a_recording_without_experiments_in_windows_gets_its_flat_part(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_run(tmp_path / "bare.mcap", experiments=False, truth=False)
    whole = _sources(path)
    _windows_on(monkeypatch)
    parts = _sources(path)
    assert [p.name for p, _ in parts.noise] == ["flat"]
    _same_sources(parts, whole)


def test_write_all_in_windows_writes_the_same_files(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_run(tmp_path / "run.mcap")
    whole = [p.name for p in fg.write_all(path, tmp_path / "whole")]
    _windows_on(monkeypatch)
    out = tmp_path / "windows"
    paths = fg.write_all(path, out)
    assert [p.name for p in paths] == whole
    assert_whole_pngs(paths, out)


def test_an_unordered_channel_draws_from_the_whole_channels(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_run(tmp_path / "run.mcap")
    whole = _sources(path)
    monkeypatch.setattr(windowed, "LONG_SAMPLES", 300)

    def unordered(rec: Recording, rig: str, segs: list[windowed.Segment],
                  noise: bool = True) -> windowed.Plan:
        raise windowed.Unordered("estimate/pose: stamps go back in file order")

    monkeypatch.setattr(windowed, "read", unordered)
    _same_sources(_sources(path), whole)


def test_a_recording_that_is_one_long_hold_gets_its_streamed_noise_plots(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Nothing of it is gathered (no experiment to draw whole): the noise alone, streamed."""
    path = write_run(tmp_path / "hold.mcap", step_n=0)
    whole = _sources(path)
    _windows_on(monkeypatch)
    parts = _sources(path)
    assert parts.experiments == []
    assert [p.name for p, _ in parts.noise] == ["hold"]
    _same_sources(parts, whole)
    _same_sources(_sources(path, measured=True), whole)
    out = tmp_path / "figs"
    paths = fg.write_all(path, out)
    assert [p.name for p in paths] == ["noise-psd-hold.png", "noise-cumrms-hold.png",
                                       "noise-allan-hold.png"]
    assert_whole_pngs(paths, out)
