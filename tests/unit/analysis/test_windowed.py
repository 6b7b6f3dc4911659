"""A long recording measured a few chunks at a time (``analysis.windowed``, issue 17 item 6)
gives the figures of the whole-array measurement: the windowed noise (``NoiseStream``)
against ``axis_noise``, ``Recording.batches`` against ``read``, and the whole report of a
real in-process recording (a hold, a step and a staircase) with the windows forced on."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from positioner.analysis import windowed
from positioner.analysis.noise_stats import axis_noise
from positioner.analysis.noise_stream import NoiseStream
from positioner.analysis.paper import report
from positioner.analysis.reading import count_channel
from positioner.datasets import reader as rd
from positioner.datasets.reader import Recording
from positioner.launch.inprocess import run_in_process
from positioner.run import experiments
from positioner.run.config import RunSpec

FS = 1000.0
RTOL = 1e-9  # the means and the line are summed in another order: rounding, no more


def _windows(n: int, rng: np.random.Generator) -> Iterator[slice]:
    """Uneven windows over n samples: single samples, short ones, some longer than a Welch
    segment."""
    at = 0
    while at < n:
        size = int(rng.choice([1, 7, 300, 2500, 9000]))
        yield slice(at, min(n, at + size))
        at += size


def _signal(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Stamps at 1 kHz with a little jitter, and three axes: white noise on an offset and a
    drift, a random walk, a 3 Hz sine."""
    rng = np.random.default_rng(seed)
    stamp = 10**9 + np.arange(n, dtype=np.int64) * 1_000_000 + rng.integers(0, 3, n)
    t = (stamp - stamp[0]) * 1e-9
    y = np.column_stack([0.01 + 2e-7 * t + rng.normal(0, 6e-6, n),
                         np.cumsum(rng.normal(0, 1e-8, n)),
                         2e-6 * np.sin(2 * math.pi * 3.0 * t)])
    return stamp, y


def _same(a: object, b: object, what: str, scale: float) -> None:
    """Equal within rounding: relative, or against ``scale`` for a figure near 0 (the mean
    of a sine, a slope of nothing carry the rounding of the sums)."""
    if isinstance(a, np.ndarray | tuple):
        assert type(b) is type(a)
        want = np.asarray(b, dtype=float)  # (a spectrum's bins: against its peak)
        fin = np.abs(want[np.isfinite(want)])
        top = float(fin.max()) if fin.size else 0.0
        np.testing.assert_allclose(np.asarray(a), want, rtol=RTOL, atol=RTOL * top,
                                   err_msg=what)
    elif isinstance(a, float):
        assert isinstance(b, float)
        assert a == pytest.approx(b, rel=RTOL, abs=RTOL * scale) or (
            math.isnan(a) and math.isnan(b)), what
    else:
        assert a == b, what


@pytest.mark.parametrize("spill", [False, True])  # the second pass fed, or from its file
@pytest.mark.parametrize("n", [40_000, 5_000])  # a segment of 4096, and of NPERSEG
def test_the_windowed_noise_is_axis_noise_of_the_whole_arrays(n: int, spill: bool) -> None:
    stamp, y = _signal(n, seed=n)
    rng = np.random.default_rng(1)
    cuts = list(_windows(n, rng))
    s = NoiseStream(("a", "b", "c"), spill=spill)
    for w in cuts:
        s.add(stamp[w], y[w])
    if spill:
        s.replay(window=777)
    else:
        for w in cuts:
            s.add_again(stamp[w], y[w])
    got = s.result()
    fs = 1.0 / (float(np.median(np.diff(stamp))) * 1e-9)
    t = (stamp - stamp[0]) * 1e-9
    for i, a in enumerate(("a", "b", "c")):
        want = axis_noise(y[:, i], fs, t)
        for field in want.__dataclass_fields__:
            _same(getattr(got[a], field), getattr(want, field), f"{a}.{field}",
                  float(np.abs(y[:, i]).max()))


def test_a_second_pass_short_of_the_first_is_an_error() -> None:
    stamp, y = _signal(2000, seed=3)
    s = NoiseStream(("a", "b", "c"))
    s.add(stamp, y)
    s.add_again(stamp[:1000], y[:1000])
    with pytest.raises(ValueError, match="second pass saw 1000 samples, the first 2000"):
        s.result()


SHIPPED = Path(experiments.__file__).parent / "experiments"
SUITE = f"""name = "windows"
description = "a hold, a step and a staircase, measured in windows"
suite = [{", ".join(f'"{SHIPPED / n}.toml"' for n in ("hold", "step-x", "stair-x"))}]
"""


@pytest.fixture(scope="module")
def suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("windowed")
    spec = folder / "windows.toml"
    spec.write_text(SUITE)
    return run_in_process(RunSpec(str(spec), out=folder / "windows.mcap")).path


def test_batches_give_the_columns_read_gives(suite: Path) -> None:
    with Recording(suite, cache_bytes=0) as rec:
        topics = [t for t, name in rec.topics().items() if not name.startswith("json:")]
        parts: dict[str, list[dict[str, np.ndarray]]] = {t: [] for t in topics}
        n = 0
        for batch in rec.batches({t: None for t in topics}, batch_bytes=200_000):
            n += 1
            for t in topics:
                parts[t].append(batch[t])
        assert n > 3  # several batches
        for t in topics:
            whole = rec.read(t)
            for k, v in whole.items():
                got = np.concatenate([p[k] for p in parts[t]])
                assert got.dtype == v.dtype
                np.testing.assert_array_equal(got, v, err_msg=f"{t} {k}")
        (few,) = {tuple(b[topics[0]]) for b in rec.batches({topics[0]: ("stamp_ns",)})}
        assert few == ("stamp_ns",)


def _close(a: object, b: object, where: str) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _close(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        # a slope of ~0 carries the rounding of the means: compared against its scale
        assert a == pytest.approx(b, rel=1e-7, abs=1e-12), where
    else:
        assert a == b, where


def _spied(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The long holds of each windowed read (none: the windows were not used)."""
    seen: list[int] = []
    real = windowed.read

    def spy(rec: Recording, rig: str, segs: list[windowed.Segment]) -> windowed.Plan:
        plan = real(rec, rig, segs)
        seen.append(len(plan.holds))
        return plan

    monkeypatch.setattr(windowed, "read", spy)
    return seen


def test_the_report_in_windows_is_the_report_of_the_whole_channels(
        suite: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    whole = report(suite).to_json()
    monkeypatch.setattr(windowed, "LONG_SAMPLES", 300)  # every experiment is "long"
    monkeypatch.setattr(rd, "BATCH_BYTES", 200_000)  # and read in many batches
    seen = _spied(monkeypatch)
    parts = report(suite).to_json()
    assert seen == [1]  # read in windows, the hold's noise streamed
    exps = parts["experiments"]
    assert isinstance(exps, list)
    names = [e["name"] for e in exps]
    assert names == ["hold", "step-x", "stair-x"]
    _close(parts, whole, "report")


def test_a_channel_the_windows_cannot_follow_is_held_whole(
        suite: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    whole = report(suite).to_json()
    monkeypatch.setattr(windowed, "LONG_SAMPLES", 300)

    def unordered(rec: Recording, rig: str, segs: list[windowed.Segment]) -> windowed.Plan:
        raise windowed.Unordered("estimate/pose: stamps go back in file order")

    monkeypatch.setattr(windowed, "read", unordered)
    assert report(suite).to_json() == whole  # the whole-array path: the same figures exactly


def test_channel_counts_in_windows_are_count_channel_of_the_whole() -> None:
    stamp = np.arange(10, dtype=np.int64) * 1_000_000
    seq = np.array([3, 4, 5, 8, 9, 10, 11, 15, 16, 17], dtype=np.uint64)  # 2 + 3 missing
    c = windowed._Count()
    for w in (slice(0, 2), slice(2, 2), slice(2, 7), slice(7, 10)):
        c.add(stamp[w], seq[w], "t")
    assert c.result() == count_channel({"stamp_ns": stamp, "seq": seq})
    with pytest.raises(windowed.Unordered, match="t: seq does not rise"):
        c.add(stamp[:1] + 10**9, np.array([17], dtype=np.uint64), "t")


def test_a_recording_without_experiment_events_is_one_experiment_in_windows(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Its span then comes from the stamps, read in batches (``segments.stamp_span``)."""
    from positioner.datasets import channels as ch
    from positioner.datasets.codec import codec
    from positioner.datasets.mcap_io import RunWriter

    stamp, y = _signal(3000, seed=5)
    e_c, s_c = codec("EstimatePose"), codec("SetpointPose")
    path = tmp_path / "bare.mcap"
    with RunWriter(path, fsync=False, chunk_size=20_000) as w:
        est = w.channel(ch.key("sim0", ch.ESTIMATE), ch.ESTIMATE.message)
        sp = w.channel(ch.key("sim0", ch.SETPOINT), ch.SETPOINT.message)
        for k in range(len(stamp)):
            s = int(stamp[k])
            w.write(sp, s_c.pack(s, k, *[0.0] * 6), s, sequence=k)
            w.write(est, e_c.pack(s, k, *y[k], 0.0, 0.0, 0.0, 0, 0, 0, 0, 0.0), s, sequence=k)
    whole = report(path).to_json()
    monkeypatch.setattr(windowed, "LONG_SAMPLES", 300)
    monkeypatch.setattr(rd, "BATCH_BYTES", 50_000)
    seen = _spied(monkeypatch)
    parts = report(path).to_json()
    assert seen == [1]
    exps = parts["experiments"]
    assert isinstance(exps, list) and len(exps) == 1 and exps[0]["noise"] is not None
    _close(parts, whole, "report")
