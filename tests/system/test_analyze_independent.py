"""The figures ``positioner analyze --json`` prints for ``step-x``, ``step-y``, ``hold`` and
``stair-x`` recordings agree with an independent computation from the same file (issue 10,
"Agrees with independent readers").

The reference side reads the recording with the stock reader only (``mcap.reader.make_reader``,
protobuf through ``mcap_protobuf``, the JSON events through ``json.loads``) and computes each
figure with numpy/scipy from its definition -- never through ``positioner.datasets`` (reader,
codec, segments) or ``positioner.analysis``. Where analyze refines a definition on purpose
(smoothing before a crossing, a parabola through the peak, a noise-widened settling band), the
comparison either reproduces the refinement from its stated definition or takes the plain
definition with a tolerance argued beside the assertion.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import finish_cli, start_cli
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from scipy import signal

from positioner.launch.inprocess import run_in_process
from positioner.run.config import RunSpec

pytestmark = pytest.mark.slow

RIG = "sim0"
POSE_FIELDS = ("x", "y", "z", "theta", "phi", "psi")
PRE_STEP_SAMPLES = 100  # the level before a step: the mean of the 100 ms before it (1 kHz)
TAIL_FRACTION = 0.3  # steady state: the last 30 % of a step's window
NOISE_SKIP_NS = 200_000_000  # hold noise from 0.2 s after the experiment starts


# -- the stock reader -------------------------------------------------------------------------
class JsonDecoderFactory(DecoderFactory):
    """``events`` and ``calibration`` are JSON messages (DESIGN.md section 3)."""

    def decoder_for(self, message_encoding: str, schema: Schema | None
                    ) -> Callable[[bytes], Any] | None:
        return json.loads if message_encoding == "json" else None


@dataclass(frozen=True)
class StockRead:
    counts: dict[str, int]  # messages per topic, as the stock reader iterates them
    events: list[dict[str, Any]]
    poses: dict[str, dict[str, np.ndarray]]  # "estimate" | "setpoint" | "truth" -> columns

    def window(self) -> tuple[str, int, int]:
        """The one experiment of the recording: name, first and end stamp (ns, source clock)."""
        starts = [e for e in self.events if e["type"] == "experiment_start"]
        ends = [e for e in self.events if e["type"] == "experiment_end"]
        assert len(starts) == 1 and len(ends) == 1, self.events
        return starts[0]["detail"]["name"], int(starts[0]["stamp_ns"]), int(ends[0]["stamp_ns"])

    def pose(self, which: str) -> dict[str, np.ndarray]:
        """A pose channel within the experiment (``t0 <= stamp_ns < t1``), in stamp order."""
        _, t0, t1 = self.window()
        d = self.poses[which]
        order = np.argsort(d["stamp_ns"], kind="stable")
        d = {k: v[order] for k, v in d.items()}
        sel = (d["stamp_ns"] >= t0) & (d["stamp_ns"] < t1)
        return {k: v[sel] for k, v in d.items()}


def read_stock(path: Path) -> StockRead:
    topics = {f"positioner/{RIG}/{w}/pose": w for w in ("estimate", "setpoint", "truth")}
    events_topic = f"positioner/{RIG}/events"
    counts: dict[str, int] = {}
    events: list[dict[str, Any]] = []
    cols: dict[str, dict[str, list[float]]] = {w: {} for w in topics.values()}
    factories: list[DecoderFactory] = [ProtobufDecoderFactory(), JsonDecoderFactory()]
    decoders: dict[int, Callable[[bytes], Any]] = {}
    with open(path, "rb") as f:
        # one pass: every message counted, the wanted ones decoded as iter_decoded_messages
        # does it (the first factory with a decoder for the channel's encoding and schema)
        for schema, channel, message in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic != events_topic and channel.topic not in topics:
                continue
            decode = decoders.get(channel.id)
            if decode is None:
                decode = next(d for d in (fac.decoder_for(channel.message_encoding, schema)
                                          for fac in factories) if d is not None)
                decoders[channel.id] = decode
            msg = decode(message.data)
            if channel.topic == events_topic:
                events.append(msg)
                continue
            c = cols[topics[channel.topic]]
            for name in ("stamp_ns", "seq", *POSE_FIELDS):
                c.setdefault(name, []).append(getattr(msg, name))
    poses = {w: {k: np.asarray(v, dtype=np.int64 if k in ("stamp_ns", "seq") else float)
                 for k, v in c.items()} for w, c in cols.items() if c}
    return StockRead(counts, events, poses)


# -- the recordings and what analyze says of them --------------------------------------------
@dataclass(frozen=True)
class Case:
    path: Path
    doc: dict[str, Any]  # what `positioner analyze --json` printed
    stock: StockRead

    @property
    def rows(self) -> list[dict[str, Any]]:
        return list(self.doc["rows"])

    def row(self, figure: str, source: str, axis: str, quantity: str) -> dict[str, Any]:
        """The one row of this figure and source whose quantity names ``axis`` first and
        contains ``quantity``."""
        name, _, _ = self.stock.window()
        got = [r for r in self.rows if r["figure"] == figure and r["source"] == source
               and r["experiment"] == name and r["quantity"].startswith(f"{axis} ")
               and quantity in r["quantity"]]
        assert len(got) == 1, (figure, source, axis, quantity,
                               [r["quantity"] for r in self.rows])
        return got[0]


class Cases:
    """Every experiment recorded and analysed once per module, when a test first asks: the
    ``positioner analyze`` processes run side by side, and beside them this process reads
    each recording with the stock reader (each is a few seconds of one core)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self._done: dict[str, Case] = {}

    def __getitem__(self, experiment: str) -> Case:
        if not self._done:
            self._make_all()
        return self._done[experiment]

    def _make_all(self) -> None:
        paths = {e: self.tmp / f"{e}.mcap" for e in EXPERIMENTS}
        for experiment, path in paths.items():
            # The shipped experiment at its shipped length: the step runs average 16 (x) and
            # 32 (y) steps so that the mean response shows its overshoot and settling above
            # the 1 um noise; each simulates in under a second. Noise seed 0, stage seed 0,
            # the datasheet calibration (no calibrations/ directory is read): deterministic.
            run_in_process(RunSpec(experiment, seed=0, out=path))
        analyses = {e: start_cli(["analyze", str(path), "--json"]) for e, path in paths.items()}
        try:
            stock = {e: read_stock(path) for e, path in paths.items()}
            for e, proc in analyses.items():
                res = finish_cli(proc, timeout=120)
                assert res.returncode == 0, res.stderr
                self._done[e] = Case(paths[e], json.loads(res.stdout), stock[e])
        finally:
            for proc in analyses.values():
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()


@pytest.fixture(scope="module")
def cases(tmp_path_factory: pytest.TempPathFactory) -> Cases:
    return Cases(tmp_path_factory.mktemp("independent"))


# -- the reference figures, from their definitions -------------------------------------------
def changes(sp: dict[str, np.ndarray], axis: str) -> np.ndarray:
    """Indices k of the setpoint samples where the reference of ``axis`` changes (it is
    piecewise constant in these experiments)."""
    return np.flatnonzero(np.diff(sp[axis]) != 0.0) + 1


@dataclass(frozen=True)
class MeanStep:
    """The mean over all steps of one axis of (y - level before) / commanded step, on samples
    from 100 ms before each step to just before the reference next changes."""

    t: np.ndarray  # s from the step
    r: np.ndarray
    n_steps: int
    size: float  # mean |commanded step|, SI
    error: float  # mean over the steps of the tail's distance past the setpoint, SI


def mean_step(data: dict[str, np.ndarray], sp: dict[str, np.ndarray], axis: str, t1: int
              ) -> MeanStep:
    k = changes(sp, axis)
    any_axis = np.unique(np.concatenate([changes(sp, a) for a in POSE_FIELDS]))
    step_ns = sp["stamp_ns"][k]
    sizes = sp[axis][k] - sp[axis][k - 1]
    stamps, y = data["stamp_ns"], data[axis]
    starts = np.searchsorted(stamps, step_ns)
    assert (stamps[starts] == step_ns).all(), "a step without a sample at its instant"
    ends = [np.searchsorted(stamps, sp["stamp_ns"][any_axis[any_axis > j][0]])
            if (any_axis > j).any() else np.searchsorted(stamps, t1) for j in k]
    n_post = int(min(e - s for s, e in zip(starts, ends)))
    assert starts.min() >= PRE_STEP_SAMPLES
    n_tail = int(round(TAIL_FRACTION * n_post))
    rs, errors = [], []
    for s, size, target in zip(starts, sizes, sp[axis][k]):
        seg = y[s - PRE_STEP_SAMPLES:s + n_post]
        rs.append((seg - seg[:PRE_STEP_SAMPLES].mean()) / size)
        errors.append(np.sign(size) * (seg[-n_tail:].mean() - target))
    dt = float(np.median(np.diff(stamps))) * 1e-9  # the sample period (1 ms)
    t = (np.arange(PRE_STEP_SAMPLES + n_post) - PRE_STEP_SAMPLES) * dt
    return MeanStep(t, np.mean(rs, axis=0), int(k.size), float(np.mean(np.abs(sizes))),
                    float(np.mean(errors)))


def first_crossing(t: np.ndarray, r: np.ndarray, level: float) -> float:
    i = int(np.argmax(r >= level))
    assert i > 0 and r[i] >= level
    return float(t[i - 1] + (level - r[i - 1]) / (r[i] - r[i - 1]) * (t[i] - t[i - 1]))


def last_exit(t: np.ndarray, r: np.ndarray, band: float) -> float:
    """The time after which |r - 1| stays within ``band`` (interpolated; 0 if always)."""
    excess = np.abs(r - 1.0) - band
    outside = np.flatnonzero(excess > 0)
    if outside.size == 0:
        return 0.0
    i = int(outside[-1])
    assert i < r.size - 1, "outside the band at the end of the window"
    return float(t[i] + excess[i] / (excess[i] - excess[i + 1]) * (t[i + 1] - t[i]))


@dataclass(frozen=True)
class StepReference:
    n_steps: int
    size: float
    scale: float  # final level of the mean response (1: the step as commanded)
    rise_ms: float
    overshoot_pct: float
    band_pct: float
    settling_ms: float
    level_error_um: float  # tail less (level before + commanded step)
    setpoint_error_um: float  # tail less the setpoint, the textbook one, as analyze has it


def step_reference(case: Case, source: str, axis: str) -> StepReference:
    _, _, t1 = case.stock.window()
    m = mean_step(case.stock.pose(source), case.stock.pose("setpoint"), axis, t1)
    post = m.t >= 0
    n_tail = int(round(TAIL_FRACTION * post.sum()))
    scale = float(np.mean(m.r[-n_tail:]))
    # the platen's own step (truth) is judged against its own final level: a decoder's scale
    # error makes the platen's step differ from the commanded one (reported as the ratio)
    r = m.r / scale if source == "truth" else m.r
    t, rp = m.t[post], r[post]
    # 10-90 % rise on the plain mean response
    rise = first_crossing(t, rp, 0.9) - first_crossing(t, rp, 0.1)
    # overshoot: the plain largest value of the mean response past the target
    overshoot = max(0.0, float(rp.max()) - 1.0) * 100.0
    # settling: the band is 2 % of the step, widened to 3 sigma of the response's own noise
    # where that is larger, on a centred 9-sample (9 ms) mean; sigma from the plateau before
    # the step and from the tail, the larger (analyze's definition, reproduced)
    smooth = np.convolve(r, np.ones(9) / 9, mode="valid")
    ts = m.t[4:-4]
    tail = smooth[ts >= 0][-(n_tail - 4):]
    sigma = max(float(np.std(smooth[ts < 0], ddof=1)), float(np.std(tail, ddof=1)))
    band = max(0.02, 3.0 * sigma)
    settling = last_exit(ts[ts >= 0], smooth[ts >= 0], band)
    return StepReference(
        n_steps=m.n_steps, size=m.size, scale=scale, rise_ms=rise * 1e3,
        overshoot_pct=overshoot, band_pct=band * 100, settling_ms=settling * 1e3,
        level_error_um=(scale - 1.0) * m.size * 1e6, setpoint_error_um=m.error * 1e6)


EXPERIMENTS = ("step-x", "step-y", "hold", "stair-x")
STEPS = [("step-x", "x", "estimate"), ("step-x", "x", "truth"),
         ("step-y", "y", "estimate"), ("step-y", "y", "truth")]
STEP_IDS = [f"{e}-{s}" for e, _, s in STEPS]


# -- Fig. 4: the steps ------------------------------------------------------------------------
# Section V: "A 100-um step response in the x-direction and a 20-um step response in the
# y-direction are presented in Fig. 4. The results demonstrate a rise time of less than 25 ms,
# a maximum overshoot of about 20%, and a settling time of less than 220 ms without any
# steady-state errors in the x- and y-axes."
@pytest.mark.parametrize(("experiment", "axis", "source"), STEPS, ids=STEP_IDS)
def test_the_mean_step_holds_every_commanded_step(cases: Cases, experiment: str, axis: str,
                                                  source: str) -> None:
    case = cases[experiment]
    ref = step_reference(case, source, axis)
    row = case.row("step", source, axis, "rise time")
    assert row["detail"]["n_steps"] == ref.n_steps  # 16 (x), 32 (y): every up and down step
    assert f"mean of {ref.n_steps}" in row["quantity"]
    # the estimate's mean step is the commanded one; the truth's is the platen's own
    want = ref.size * (ref.scale if source == "truth" else 1.0)
    assert row["detail"]["step_size"] == pytest.approx(want, rel=1e-3)


@pytest.mark.parametrize(("experiment", "axis", "source"), STEPS, ids=STEP_IDS)
def test_rise_time_10_90_agrees_within_one_sample(cases: Cases, experiment: str, axis: str,
                                                  source: str) -> None:
    # "a rise time of less than 25 ms". analyze takes the crossings on a 3-sample centred
    # mean of the mean response, here on the plain one: the average moves a crossing by a
    # fraction of a sample (the curvature over +-1 ms), so they agree within 1 sample, 1 ms.
    case = cases[experiment]
    row = case.row("step", source, axis, "rise time")
    ref = step_reference(case, source, axis)
    assert row["unit"] == "ms"
    assert abs(row["measured"] - ref.rise_ms) <= 1.0, (row["measured"], ref.rise_ms)


@pytest.mark.parametrize(("experiment", "axis", "source"), STEPS, ids=STEP_IDS)
def test_overshoot_agrees_within_two_points(cases: Cases, experiment: str, axis: str,
                                            source: str) -> None:
    # "a maximum overshoot of about 20%". analyze fits a parabola over +-6 ms through the peak
    # of the mean response; here it is the plain largest sample. The two differ by the noise
    # of the mean response at the peak (sigma 0.6-0.7 % of the step for x, 0.8-1.1 % for y, see
    # plateau_sigma_pct) that the sample maximum picks up and the fit averages away: within
    # 2 percentage points, a fifth of the 15-25 % criterion's width.
    case = cases[experiment]
    row = case.row("step", source, axis, "overshoot")
    ref = step_reference(case, source, axis)
    assert row["unit"] == "%"
    assert abs(row["measured"] - ref.overshoot_pct) <= 2.0, (row["measured"], ref.overshoot_pct)


@pytest.mark.parametrize(("experiment", "axis", "source"), STEPS, ids=STEP_IDS)
def test_settling_time_agrees_within_one_sample(cases: Cases, experiment: str, axis: str,
                                                source: str) -> None:
    # "a settling time of less than 220 ms". The band is analyze's max(2 %, 3 sigma) on a 9 ms
    # mean, reproduced (the plain 2 % band on the raw mean of the 20 um y steps is crossed
    # by the noise itself, 0.8 % of the step per sample, until the end of the window). The
    # same definition on the same samples: the band within 0.05 points and the time within
    # one sample, 1 ms.
    case = cases[experiment]
    row = case.row("step", source, axis, "settling time")
    ref = step_reference(case, source, axis)
    assert row["unit"] == "ms"
    assert abs(row["detail"]["settling_band_pct"] - ref.band_pct) <= 0.05, (
        row["detail"]["settling_band_pct"], ref.band_pct)
    assert f"band +-{ref.band_pct:.1f} %" in row["quantity"]
    assert abs(row["measured"] - ref.settling_ms) <= 1.0, (row["measured"], ref.settling_ms)


@pytest.mark.parametrize(("experiment", "axis"), [("step-x", "x"), ("step-y", "y")])
def test_steady_state_error_agrees(cases: Cases, experiment: str, axis: str) -> None:
    # "without any steady-state errors" (analyze: |e| < 1 um). analyze measures each step's
    # tail less the setpoint, signed beyond it in the step's direction, averaged over the
    # steps: the textbook error, the same here within 0.01 um (the tail's edge may fall one
    # sample apart, which moves its mean by about that). Against the level before the step
    # plus the commanded step the two differ by the estimate's mean distance from the
    # setpoint before each step, noise averaged over 100 samples x 16 or 32 steps (about
    # 0.1 um): within 0.25 um, a quarter of the criterion.
    case = cases[experiment]
    row = case.row("step", "estimate", axis, "steady-state error")
    ref = step_reference(case, "estimate", axis)
    assert row["unit"] == "um"
    assert abs(row["measured"] - ref.setpoint_error_um) <= 0.01, (row["measured"],
                                                                  ref.setpoint_error_um)
    assert abs(row["measured"] - ref.level_error_um) <= 0.25, (row["measured"],
                                                               ref.level_error_um)


@pytest.mark.parametrize(("experiment", "axis"), [("step-x", "x"), ("step-y", "y")])
def test_platen_step_over_commanded_step_agrees(cases: Cases, experiment: str, axis: str
                                                ) -> None:
    # The truth rows' scale: the platen's mean step (tail less the level before) over the
    # commanded one. Means over about 120 samples x 16 or 32 steps of the platen's 1.3 um
    # wander: within 0.1 % (0.1 um of a 100 um step, 0.02 um of a 20 um one).
    case = cases[experiment]
    row = case.row("step", "truth", axis, "platen step / commanded step")
    ref = step_reference(case, "truth", axis)
    assert row["measured"] == pytest.approx(ref.scale, abs=1e-3)


# -- Section V: the position noise ------------------------------------------------------------
# Section V: "the position noise is 6 um rms in both the x- and y-axes."
@pytest.mark.parametrize("source", ["estimate", "truth"])
@pytest.mark.parametrize("axis", ["x", "y", "psi"])
def test_hold_noise_rms_agrees(cases: Cases, source: str, axis: str) -> None:
    # rms about the least-squares line (population rms, divides by N) from 0.2 s after the
    # experiment starts to its end: the same statistic on the same samples, so the samples
    # must be the same ones (count) and the rms equal within 0.1 % (a window one sample
    # shorter at either end already shows as ~0.05 %; the count catches that).
    case = cases["hold"]
    _, t0, _ = case.stock.window()
    d = case.stock.pose(source)
    y = d[axis][d["stamp_ns"] >= t0 + NOISE_SKIP_NS]
    rms = float(np.sqrt(np.mean(signal.detrend(y, type="linear") ** 2))) * 1e6  # um | urad
    row = case.row("noise", source, axis, "noise rms (detrended)")
    assert row["unit"] == ("urad" if axis == "psi" else "um")
    assert row["detail"]["samples"] == y.size == 1800  # 2 s at 1 kHz less 0.2 s
    assert row["measured"] == pytest.approx(rms, rel=1e-3)


# -- Section V: the resolution (a 10 um staircase) --------------------------------------------
@dataclass(frozen=True)
class Plateaus:
    commanded_um: np.ndarray
    levels_um: np.ndarray
    sigmas_um: np.ndarray
    counts: np.ndarray

    @property
    def steps_um(self) -> np.ndarray:
        return np.diff(self.levels_um)

    @property
    def pooled_sigma_um(self) -> float:
        n = self.counts
        return float(np.sqrt(np.sum((n - 1) * self.sigmas_um ** 2) / np.sum(n - 1)))

    @property
    def stderr_um(self) -> np.ndarray:
        v = self.sigmas_um ** 2 / self.counts
        return np.sqrt(v[:-1] + v[1:])


def staircase_plateaus(case: Case, axis: str) -> Plateaus:
    """Each plateau's level is the mean of its second half (past the settling time, < 220 ms
    at a 0.3 s dwell); plateau 0 ends at the first step and is as long as the others."""
    _, _, t1 = case.stock.window()
    est, sp = case.stock.pose("estimate"), case.stock.pose("setpoint")
    k = changes(sp, axis)
    step_ns = sp["stamp_ns"][k]
    dwell = int(np.median(np.diff(step_ns)))
    bounds = np.concatenate([[step_ns[0] - dwell], step_ns, [t1]])
    levels, sigmas, counts = [], [], []
    for begin, nxt in itertools.pairwise(bounds):
        lo, hi = begin + dwell // 2, min(begin + dwell, nxt)
        y = est[axis][(est["stamp_ns"] >= lo) & (est["stamp_ns"] < hi)] * 1e6
        levels.append(y.mean())
        sigmas.append(y.std(ddof=1))
        counts.append(y.size)
    return Plateaus((sp[axis][k] - sp[axis][k - 1]) * 1e6, np.array(levels), np.array(sigmas),
                    np.array(counts))


# Section V: "The resolution is better than 10 um"
def test_staircase_levels_and_steps_agree(cases: Cases) -> None:
    # Plateau means of 150 samples: analyze takes its plateau bounds on float seconds, so a
    # bound can take or leave one sample, which moves a mean by about sigma / 150 = 0.01 um;
    # within 0.1 um, 1 % of the 10 um step.
    case = cases["stair-x"]
    ref = staircase_plateaus(case, "x")
    row = case.row("resolution", "estimate", "x", "measured steps")
    det = row["detail"]
    np.testing.assert_allclose(det["commanded_um"], ref.commanded_um, atol=1e-6)
    assert len(det["levels_um"]) == ref.levels_um.size == 11  # five up, five down
    np.testing.assert_allclose(det["levels_um"], ref.levels_um, atol=0.1)
    np.testing.assert_allclose(det["step_sizes_um"], ref.steps_um, atol=0.1)
    assert row["measured"] == pytest.approx(np.min(np.abs(ref.steps_um)), abs=0.1)


def test_staircase_noise_and_distinguishability_agree(cases: Cases) -> None:
    # the pooled per-sample noise of the plateaus (ddof 1) within 1 %; the two verdicts from
    # it: single readings tell adjacent plateaus apart when every |step| > 2 sqrt(2) sigma,
    # their means differ when every |step| > 3 standard errors of the difference
    case = cases["stair-x"]
    ref = staircase_plateaus(case, "x")
    noise = case.row("resolution", "estimate", "x", "pooled plateau noise")
    assert noise["measured"] == pytest.approx(ref.pooled_sigma_um, rel=0.01)
    steps = np.abs(ref.steps_um)
    single = case.row("resolution", "estimate", "x", "single readings distinguishable")
    assert single["measured"] == float(np.all(steps > 2 * np.sqrt(2) * ref.pooled_sigma_um))
    means = case.row("resolution", "estimate", "x", "plateau means differ")
    verdict = bool(np.all(steps > 3 * ref.stderr_um))
    assert means["measured"] == float(verdict) and means["ok"] is verdict


# -- what was recorded ------------------------------------------------------------------------
@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_message_counts_agree_with_the_stock_reader(cases: Cases, experiment: str) -> None:
    # every channel's messages, as analyze counts them and as the stock reader iterates them;
    # within the experiment, the pose channels the figures come from
    case = cases[experiment]
    assert {t: c["messages"] for t, c in case.doc["channels"].items()} == case.stock.counts
    name, _, _ = case.stock.window()
    (exp,) = [e for e in case.doc["experiments"] if e["name"] == name]
    for which in ("estimate", "setpoint", "truth"):
        assert exp["channels"][f"{which}/pose"]["messages"] == \
            case.stock.pose(which)["stamp_ns"].size
