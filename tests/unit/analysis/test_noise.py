"""Noise analysis against closed forms: Parseval, the Allan variance of white noise and of a
random walk, flat-part detection and the decoder-error split on synthetic signals."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from positioner.analysis import noise as nz
from positioner.analysis import noise_stats as ns
from positioner.analysis.units import AXES
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec, encode_json
from positioner.datasets.mcap_io import RunWriter

FS = 1000.0  # DESIGN.md section 3: every sample channel at 1 kHz
SIGMA = 6e-6  # Section V: "the position noise is 6 um rms"
RIG = "sim0"


def test_white_noise_psd_integrates_back_to_its_variance() -> None:
    rng = np.random.default_rng(7)
    y = rng.normal(0.0, SIGMA, 2**15)
    n = ns.axis_noise(y, FS)
    # Parseval: the rectangle sum of the one-sided density is the variance
    assert n.cum_rms[-1] == pytest.approx(np.std(y), rel=0.02)
    assert n.rms == pytest.approx(SIGMA, rel=0.02)
    # a flat spectrum holds its variance in proportion to bandwidth: half below fs/4,
    # 90 % below 0.9 fs/2
    assert n.f50_hz == pytest.approx(FS / 4, rel=0.04)
    assert n.f90_hz == pytest.approx(0.9 * FS / 2, rel=0.03)
    # the bands tile 0 Hz..Nyquist: their squares add up to the variance, each ~ its width
    assert sum(b * b for b in n.band_rms) == pytest.approx(n.cum_rms[-1] ** 2, rel=1e-9)
    assert n.band_rms[2] == pytest.approx(SIGMA * math.sqrt(90 / 500), rel=0.05)
    assert n.band_rms[3] == pytest.approx(SIGMA * math.sqrt(400 / 500), rel=0.03)


@pytest.mark.parametrize("n, nperseg", [(2**15, None), (5000, 1024), (3001, 999), (700, None)])
def test_psd_is_scipy_welch_with_the_documented_settings(n: int, nperseg: int | None) -> None:
    """noise.psd is numpy alone (scipy.signal's import costs ~1 s); it must be the estimate
    of scipy.signal.welch with a periodic Hann window, half overlap, linear detrend."""
    from scipy import signal

    rng = np.random.default_rng(n)
    y = np.cumsum(rng.normal(0.0, SIGMA, n)) + 3e-6 * np.sin(np.arange(n) * 0.3)
    f, p = ns.psd(y, FS, nperseg)
    seg = ns.welch_segment(n) if nperseg is None else min(n, nperseg)
    f_ref, p_ref = signal.welch(y, fs=FS, window="hann", nperseg=seg, detrend="linear",
                                scaling="density")
    np.testing.assert_allclose(f, f_ref, rtol=1e-12)
    np.testing.assert_allclose(p, p_ref, rtol=1e-9, atol=1e-12 * float(p_ref.max()))


def test_white_noise_psd_is_flat_at_2_sigma2_over_fs() -> None:
    # a one-sided density of white noise of variance sigma^2 sampled at fs: 2 sigma^2 / fs
    rng = np.random.default_rng(2)
    f, p = ns.psd(rng.normal(0.0, SIGMA, 100_000), FS, 1024)
    assert f[-1] == pytest.approx(FS / 2)
    assert np.mean(p[1:-1]) == pytest.approx(2 * SIGMA**2 / FS, rel=0.02)


def test_sine_variance_sits_at_its_frequency() -> None:
    t = np.arange(2**14) / FS
    a, f0 = 5e-6, 62.5  # on a bin of the 4096-sample segment (df = 0.244 Hz)
    n = ns.axis_noise(a * np.sin(2 * math.pi * f0 * t), FS)
    assert n.cum_rms[-1] == pytest.approx(a / math.sqrt(2), rel=0.01)  # A^2/2
    assert n.f50_hz == pytest.approx(f0, abs=0.5)
    assert n.f90_hz == pytest.approx(f0, abs=0.5)


def test_rms_and_peak_to_peak_remove_a_linear_trend_or_the_mean() -> None:
    t = np.arange(1000) / FS
    y = 1e-3 + 2e-5 * t + np.where(np.arange(1000) % 2, 1e-6, -1e-6)
    rms, pp = ns.rms_pp(y, t, "linear")
    assert rms == pytest.approx(1e-6, rel=1e-3)
    assert pp == pytest.approx(2e-6, rel=1e-2)
    rms_mean, _ = ns.rms_pp(y, t, "mean")
    assert rms_mean > 5e-6  # the 20 um ramp stays in
    with pytest.raises(ValueError, match="trend"):
        ns.rms_pp(y, t, "quadratic")


def test_white_noise_allan_deviation_falls_as_tau_to_the_minus_half() -> None:
    # IEEE Std 952-1997 Annex C: white noise of variance sigma^2 at period Ts has
    # AVAR(tau) = sigma^2 Ts / tau, i.e. ADEV = sigma / sqrt(m) for m-sample clusters
    rng = np.random.default_rng(3)
    y = rng.normal(0.0, SIGMA, 200_000)
    tau, adev = ns.allan_deviation(y, FS)
    assert tau[0] == pytest.approx(1 / FS)
    assert tau[-1] <= 0.1 * y.size / FS + 1e-12
    assert ns.log_slope(tau, adev) == pytest.approx(-0.5, abs=0.03)
    m = np.round(tau * FS)
    for i in (0, len(m) // 2):
        assert adev[i] == pytest.approx(SIGMA / math.sqrt(m[i]), rel=0.05)


def test_random_walk_allan_deviation_rises_as_tau_to_the_plus_half() -> None:
    # y_k = y_{k-1} + w_k, var(w) = q^2: the difference of adjacent m-averages weighs the
    # steps triangularly (1, 2, .., m, .., 1)/m, so AVAR(m) = q^2 (2 m^2 + 1) / (6 m) -- the
    # discrete form of IEEE Std 952 Annex C's rate random walk K^2 tau / 3 (K^2 = q^2 / Ts)
    rng = np.random.default_rng(5)
    q = 1e-7
    y = np.cumsum(rng.normal(0.0, q, 400_000))
    m = np.array([10, 30, 100, 300, 1000])
    tau, adev = ns.allan_deviation(y, FS, m)
    assert ns.log_slope(tau, adev) == pytest.approx(0.5, abs=0.05)
    expect = q * np.sqrt((2 * m**2 + 1) / (6 * m))
    np.testing.assert_allclose(adev[:3], expect[:3], rtol=0.08)


def test_allan_taus_span_one_sample_to_a_tenth_of_the_record() -> None:
    m = ns.allan_taus(2000, FS)
    assert m[0] == 1 and m[-1] == 200
    assert np.all(np.diff(m) > 0)
    assert ns.allan_taus(2, FS).size == 0


def synthetic_setpoint() -> tuple[np.ndarray, np.ndarray]:
    """x: 0 until 2 s, 100 um step, ramp 3-4 s to 200 um, flat to 6 s; psi jumps at 5 s;
    a 0.4 s plateau at 6.0-6.4 s (too short once settled); flat 6.4-8 s."""
    n = 8000
    t = np.arange(n) / FS
    q = np.zeros((n, 6))
    q[:, 0] = np.where(t < 2.0, 0.0, 1e-4)
    ramp = (t >= 3.0) & (t < 4.0)
    q[ramp, 0] = 1e-4 + 1e-4 * (t[ramp] - 3.0)
    q[t >= 4.0, 0] = 2e-4
    q[t >= 5.0, 5] = 1e-3
    q[t >= 6.0, 1] = 5e-5
    q[t >= 6.4, 1] = 0.0
    return (np.arange(n) * 1_000_000).astype(np.int64), q


def test_flat_parts_start_a_settle_time_after_each_change() -> None:
    stamp, q = synthetic_setpoint()
    parts = nz.flat_parts(stamp, q, min_samples=500, settle_s=0.3)
    got = [(p.t0_ns / 1e9, p.t1_ns / 1e9, p.samples) for p in parts]
    # the ramp starts changing x at 3.001 s; its last change is at 4.000 s, +0.3 s settle
    assert got == [pytest.approx(v) for v in [
        (0.3, 2.0, 1700), (2.3, 3.001, 701), (4.3, 5.0, 700), (5.3, 6.0, 700),
        (6.7, 7.999 + 1e-9, 1300)]]
    # the 0.4 s plateau at 6.0 s is 100 samples once settled: too short
    assert not any(5.9 < p.t0_ns / 1e9 < 6.5 for p in parts)
    cols = {a: q[:, i] for i, a in enumerate(AXES)}
    assert nz.flat_parts(stamp, cols, 500, 0.3) == parts


def truth_and_estimate(n: int = 6000, seed: int = 11
                       ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
    """The platen sways at 3 Hz (2 um amplitude); the decoder adds 1.5 um rms of white error.
    Truth starts 5 samples earlier and the estimate drops seqs 100..109."""
    rng = np.random.default_rng(seed)
    seq = np.arange(-5, n)
    t = seq / FS
    truth: dict[str, np.ndarray] = {"stamp_ns": seq * 1_000_000 + 10**9, "seq": seq + 5}
    motion = 2e-6 * np.sin(2 * math.pi * 3.0 * t)
    for a in AXES:
        truth[a] = motion.copy() if a in ("x", "y") else np.zeros_like(t)
    err = rng.normal(0.0, 1.5e-6, seq.size)
    keep = (seq >= 0) & ~((seq >= 100) & (seq < 110))
    est = {k: v[keep] for k, v in truth.items()}
    est["x"] = (truth["x"] + err)[keep]
    est["y"] = (truth["y"] + err)[keep]
    return truth, est, err[keep]


def test_decoder_error_is_estimate_less_truth_on_the_common_seqs() -> None:
    truth, est, err = truth_and_estimate()
    de = nz.decoder_error(est, truth)
    np.testing.assert_array_equal(de["stamp_ns"], est["stamp_ns"])
    np.testing.assert_allclose(de["x"], err, rtol=0, atol=1e-18)
    assert np.all(de["psi"] == 0.0)


def test_platen_motion_and_decoder_error_are_told_apart() -> None:
    truth, est, _ = truth_and_estimate()
    part = nz.Part("hold", "hold", "hold", int(est["stamp_ns"][0]), int(est["stamp_ns"][-1]) + 1)
    figs = nz.signals_noise(nz.part_signals(est, truth, part), ("x",))
    platen, error = figs["platen"]["x"], figs["decoder_error"]["x"]
    assert platen.rms == pytest.approx(2e-6 / math.sqrt(2), rel=0.02)  # a sine: A / sqrt 2
    assert platen.f90_hz == pytest.approx(3.0, abs=1.0)
    assert error.rms == pytest.approx(1.5e-6, rel=0.05)
    assert error.f50_hz == pytest.approx(FS / 4, rel=0.08)  # white
    total = figs["estimate"]["x"].rms
    assert total == pytest.approx(math.hypot(platen.rms, error.rms), rel=0.03)


def write_hold(path: Path, events: bool = True) -> Path:
    """A 3 s hold (or, without events, the same samples): truth and estimate as above."""
    truth, est, _ = truth_and_estimate(n=3000)
    e_c, t_c, s_c = codec("EstimatePose"), codec("TruthPose"), codec("SetpointPose")
    with RunWriter(path, fsync=False) as w:
        ids = {c: w.channel(ch.key(RIG, c), c.message)
               for c in (ch.EVENTS, ch.ESTIMATE, ch.TRUTH, ch.SETPOINT)}
        t0 = int(truth["stamp_ns"][0])
        detail = {"name": "hold", "index": 0, "figures": ["noise"]}
        if events:
            w.write(ids[ch.EVENTS], encode_json({"stamp_ns": t0, "node": "source",
                                                 "type": "experiment_start",
                                                 "detail": detail}), t0)
        for k in range(truth["seq"].size):
            s, q = int(truth["stamp_ns"][k]), int(truth["seq"][k])
            pose = [float(truth[a][k]) for a in AXES]
            w.write(ids[ch.TRUTH], t_c.pack(s, q, *pose, [0.0] * 6), s, sequence=q)
            w.write(ids[ch.SETPOINT], s_c.pack(s, q, *[0.0] * 6), s, sequence=q)
        for k in range(est["seq"].size):
            s, q = int(est["stamp_ns"][k]), int(est["seq"][k])
            pose = [float(est[a][k]) for a in AXES]
            w.write(ids[ch.ESTIMATE], e_c.pack(s, q, *pose, 0, 0, 0, 0, 0.0), s, sequence=q)
        t1 = int(truth["stamp_ns"][-1]) + 1
        if events:
            w.write(ids[ch.EVENTS], encode_json({"stamp_ns": t1, "node": "source",
                                                 "type": "experiment_end",
                                                 "detail": detail}), t1)
    return path


def test_noise_report_of_a_hold_is_json_with_a_schema(tmp_path: Path) -> None:
    rep = nz.noise_report(write_hold(tmp_path / "hold.mcap"), spectra=True)
    json.dumps(rep, allow_nan=False)
    assert rep["schema"] == nz.SCHEMA and rep["truth"] is True
    (part,) = rep["parts"]
    assert part["kind"] == "hold" and part["name"] == "hold"
    assert set(part) >= {"estimate", "platen", "decoder_error"}
    x = part["decoder_error"]["x"]
    assert x["unit"] == "um" and x["rms"] == pytest.approx(1.5, rel=0.08)
    assert len(x["bands"]) == 4 and x["bands"][-1]["hi_hz"] is None
    assert len(x["psd"]["f_hz"]) == len(x["psd"]["psd"])
    assert part["platen"]["psi"]["unit"] == "urad"


def test_noise_report_without_experiments_uses_the_flat_parts(tmp_path: Path) -> None:
    rep = nz.noise_report(write_hold(tmp_path / "bare.mcap", events=False))
    (part,) = rep["parts"]
    assert part["kind"] == "flat" and part["experiment"] == ""
    assert part["duration_s"] == pytest.approx(3.005 - nz.FLAT_SETTLE_S, abs=0.01)
    assert "psd" not in part["estimate"]["x"]
    with pytest.raises(ValueError, match="parts"):
        nz.noise_report(tmp_path / "bare.mcap", parts="some")
