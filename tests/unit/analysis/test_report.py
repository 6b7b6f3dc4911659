"""The report of any recording (issue 10, part 1) on small synthetic recordings: whatever an
experiment's setpoint shows is measured, with or without the paper's figures named."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from positioner.analysis.paper import report
from positioner.analysis.render import experiment_lines
from positioner.analysis.report import SCHEMA
from positioner.control.trajectory import Trapezoid
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec, encode_json
from positioner.datasets.mcap_io import RunWriter

RIG = "sim0"
MS = 1_000_000


class Run:
    """A recording written sample by sample: estimate and setpoint of six axes at 1 kHz."""

    def __init__(self, path: Path) -> None:
        self.w = RunWriter(path, fsync=False)
        self.ids = {c: self.w.channel(ch.key(RIG, c), c.message)
                    for c in (ch.ESTIMATE, ch.SETPOINT, ch.LOOP, ch.EVENTS, ch.CALIBRATION)}
        self.w.metadata("config", {"decoder": "quadrature"})
        self.w.metadata("run", {"experiment": "mine"})

    def samples(self, t0_ns: int, sp: np.ndarray, est: np.ndarray, skip: set[int] = frozenset()
                ) -> None:
        """sp, est: (n, 6) poses from t0_ns at 1 kHz; seqs from t0 / 1 ms; ``skip`` drops
        those sample indices from the estimate (a gap)."""
        e, s = codec("EstimatePose"), codec("SetpointPose")
        for k in range(sp.shape[0]):
            t, seq = t0_ns + k * MS, t0_ns // MS + k
            self.w.write(self.ids[ch.SETPOINT], s.pack(t, seq, *sp[k]), t, sequence=seq)
            if k not in skip:
                self.w.write(self.ids[ch.ESTIMATE], e.pack(t, seq, *est[k], 0, 0, 0, 0, 0.0), t,
                             sequence=seq)

    def loop(self, t_ns: int, seq: int, samples: int, misses: int, p50: int, p99: int,
             mx: int) -> None:
        self.w.write(self.ids[ch.LOOP], codec("LoopStatus").pack(t_ns, seq, samples, misses,
                                                                 p50, p99, mx), t_ns)

    def event(self, t_ns: int, type_: str, detail: dict, node: str = "source") -> None:
        self.w.write(self.ids[ch.EVENTS], encode_json({"stamp_ns": t_ns, "node": node,
                                                       "type": type_, "detail": detail}), t_ns)

    def calibration(self, t_ns: int, record: dict) -> None:
        self.w.write(self.ids[ch.CALIBRATION], encode_json({**record, "stamp_ns": t_ns}), t_ns)

    def close(self) -> Path:
        return self.w.close()


def first_order_steps(n: int, axis: int, at: list[int], sizes: list[float], tau_ms: float,
                      sigma: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    sp, est = np.zeros((n, 6)), np.zeros((n, 6))
    k = np.arange(n)
    for a, s in zip(at, sizes):
        sp[a:, axis] += s
        est[:, axis] += np.where(k >= a, s * (1 - np.exp(-(k - a) / tau_ms)), 0.0)
    est += np.random.default_rng(seed).normal(0.0, sigma, est.shape)
    return sp, est


def test_an_own_experiment_without_events_gets_steps_counts_and_latency(tmp_path: Path) -> None:
    """No experiment events, no paper figure named: the whole file is one experiment and what
    its setpoint shows is measured -- four 50 um y steps up and down (a first-order response
    of 5 ms: no overshoot, rise time tau ln 9 = 11.0 ms) and a staircase in x."""
    run = Run(tmp_path / "mine.mcap")
    n = 4000
    sp, est = first_order_steps(n, 1, [200, 600, 1000, 1400], [50e-6, -50e-6, 50e-6, -50e-6],
                                5.0, 0.1e-6, 1)
    sp2, est2 = first_order_steps(n, 0, [2000, 2500, 3000], [20e-6] * 3, 5.0, 0.1e-6, 2)
    run.samples(0, sp + sp2, est + est2, skip={3500, 3501, 3502})
    for w in range(40):  # 10 Hz windows of 100 samples, one miss in window 7
        run.loop((w * 100 + 99) * MS, w, (w + 1) * 100, int(w >= 7), 150_000, 300_000,
                 400_000 + 1000 * w)
    path = run.close()
    rep = report(path)
    assert rep.experiments == ["mine"] and not rep.rows  # nothing of the paper's asked for
    (e,) = rep.measured.experiments
    assert e.segment.detail["found_from"].startswith("setpoints")
    y = next(s for s in e.steps if s.axis == "y")
    assert y.figures.n_steps == 4
    assert y.figures.rise_time_s == pytest.approx(5e-3 * math.log(9), abs=1.0e-3)
    assert y.figures.overshoot_pct == pytest.approx(0.0, abs=0.5)
    assert y.spreads()["rise_time_s"].n == 4
    (stair,) = e.staircases
    assert stair.axis == "x"
    np.testing.assert_allclose(stair.metrics["step_sizes"], [20e-6] * 3, atol=0.2e-6)
    # three estimate samples dropped: three seq gaps there, none on the setpoint
    assert e.channels["estimate/pose"].seq_gaps == 3
    assert e.channels["setpoint/pose"].seq_gaps == 0
    assert e.channels["estimate/pose"].messages == n - 3
    lat = e.latency
    assert lat is not None and lat.windows == 40 and lat.misses == 1
    assert lat.p50_s == pytest.approx(150e-6) and lat.p99_s == pytest.approx(300e-6)
    assert lat.max_s == pytest.approx(439e-6)
    # p99.9 from the windows' maxima: their 0.999**100 = 90.5 % quantile
    assert lat.p999_s == pytest.approx(np.quantile(400e-6 + 1e-6 * np.arange(40),
                                                   0.999 ** 100))
    doc = rep.to_json()
    assert doc["schema"] == SCHEMA
    ej = doc["experiments"][0]
    assert ej["latency"]["misses"] == 1 and ej["channels"]["estimate/pose"]["seq_gaps"] == 3
    sj = next(s for s in ej["steps"] if s["axis"] == "y")
    assert sj["unit"] == "um" and sj["size"] == pytest.approx(50.0, rel=0.01)
    assert sj["spread"]["rise_time_ms"]["n"] == 4
    assert ej["staircases"][0]["steps"][0]["commanded"] == pytest.approx(20.0)
    json.dumps(doc, allow_nan=False)  # no NaN literals


def test_a_hold_gets_noise_faults_and_the_calibration_in_use(tmp_path: Path) -> None:
    run = Run(tmp_path / "two.mcap")
    rng = np.random.default_rng(3)
    n = 1500
    run.calibration(0, {"name": "datasheet", "fit": {}})
    run.event(0, "experiment_start", {"name": "a", "index": 0, "figures": []})
    run.samples(0, np.zeros((n, 6)), rng.normal(0.0, 2e-6, (n, 6)))
    run.event(n * MS, "experiment_end", {"name": "a", "index": 0})
    resid = [1e-4, 2e-4, 3e-4, 4e-4, 5e-4, 6e-4]
    run.calibration(n * MS, {"name": "fitted", "fit": {"rich": {"residual_rms_v": resid}}})
    t0 = (n + 100) * MS
    run.event(t0, "calibration_loaded", {"name": "fitted", "from": "bus"}, node="controller")
    run.event(t0, "experiment_start", {"name": "b", "index": 1, "figures": []})
    run.samples(t0, np.zeros((n, 6)), rng.normal(0.0, 2e-6, (n, 6)))
    run.event(t0 + 700 * MS, "safe_state", {"why": "watchdog"})
    run.event(t0 + n * MS, "experiment_end", {"name": "b", "index": 1})
    rep = report(run.close())
    a, b = rep.measured.experiments
    # a hold: the noise of every axis of the estimate after the first 0.2 s
    assert a.noise["estimate"]["x"].rms == pytest.approx(2e-6, rel=0.06)
    assert a.noise["estimate"]["x"].samples == n - 200
    assert not a.steps and not a.motions and not a.faults
    # the record decoded with: the one on the bus before the experiment (a scan's fit comes
    # after its scan), and for b the fitted one the controller loaded, with its residuals
    assert a.calibration is not None and a.calibration["name"] == "datasheet"
    assert b.calibration is not None and b.calibration["name"] == "fitted"
    assert b.calibration["residual_rms_v"] == resid and b.calibration["from"] == "bus"
    assert [f["type"] for f in b.faults] == ["safe_state"]
    lines = dict(experiment_lines(b))
    assert "safe_state" in lines["fault"] and "0.700 s" in lines["fault"]


def test_moves_get_range_speed_and_end_overshoot(tmp_path: Path) -> None:
    """A 20 mm trapezoidal move in y at 40 mm/s and 0.5 m/s^2, followed without lag: range,
    peak speed and acceleration as commanded, no overshoot."""
    run = Run(tmp_path / "move.mcap")
    n = 1500
    t = np.arange(n) * 1e-3
    sp = np.zeros((n, 6))
    sp[:, 1] = Trapezoid(0.02, 0.04, 0.5, 0.2).sample(t)[0]
    est = sp.copy()
    run.samples(0, sp, est)
    (e,) = report(run.close()).measured.experiments
    (mo,) = e.motions
    assert mo.axis == "y" and mo.travel.range == pytest.approx(0.02, rel=1e-9)
    assert mo.commanded_range == pytest.approx(0.02, rel=1e-9)
    assert mo.velocity is not None and mo.velocity.max_speed == pytest.approx(0.04, rel=0.02)
    assert mo.velocity.overshoot_pct[0] == pytest.approx(0.0, abs=1e-9)
    assert mo.scan_speed == pytest.approx(0.04, rel=1e-3)
    assert mo.ramp_accel == pytest.approx(0.5, rel=0.05)


def test_accounting_shows_a_loss_between_publisher_logger_and_file(tmp_path: Path) -> None:
    """Issue 11, part 5: published (the nodes' own counts), received (the logger's), recorded
    (the file's) per channel, so a loss anywhere is visible."""
    run = Run(tmp_path / "acc.mcap")
    n = 300
    run.samples(0, np.zeros((n, 6)), np.zeros((n, 6)), skip={5, 6})
    run.event(n * MS, "node_counts", {"node": "controller",
                                      "published": {"estimate/pose": n},
                                      "received": {"sensors/hall": n}}, node="controller")
    run.event(n * MS, "run_end", {"published": {"setpoint/pose": n, "sensors/hall": n}})
    run.w.metadata("logger_stats", {
        ch.key(RIG, ch.ESTIMATE): json.dumps({"count": n - 2, "gaps": 1}),
        ch.key(RIG, ch.SETPOINT): json.dumps({"count": n, "gaps": 0})})
    rep = report(run.close())
    acc = rep.measured.accounts
    assert acc["estimate/pose"].published == n and acc["estimate/pose"].received == n - 2
    assert acc["estimate/pose"].recorded == n - 2 and acc["estimate/pose"].lost == 2
    assert acc["setpoint/pose"].lost == 0
    # published but never recorded: the whole channel lost
    assert acc["sensors/hall"].recorded == 0 and acc["sensors/hall"].lost == n
    assert acc["events"].published is None and acc["events"].lost is None
    doc = rep.to_json()["accounting"]
    assert doc["estimate/pose"] == {"published": n, "received": n - 2, "recorded": n - 2,
                                    "lost": 2}


def test_each_experiment_counts_its_own_misses(tmp_path: Path) -> None:
    """status/loop counts samples and misses from the run's start: an experiment's are what
    its windows added to the last window before it."""
    run = Run(tmp_path / "two.mcap")
    n = 1000
    for i, name in enumerate(("a", "b")):
        t0 = i * n * MS
        run.event(t0, "experiment_start", {"name": name, "index": i, "figures": []})
        run.samples(t0, np.zeros((n, 6)), np.zeros((n, 6)))
        run.event(t0 + n * MS, "experiment_end", {"name": name, "index": i})
    for w in range(20):  # 3 misses in the first window of each experiment
        run.loop((w * 100 + 99) * MS, w, (w + 1) * 100, 3 * (1 + (w >= 10)), 1, 2, 3)
    a, b = report(run.close()).measured.experiments
    assert (a.latency.samples, a.latency.misses) == (1000, 3)
    assert (b.latency.samples, b.latency.misses) == (1000, 3)


def test_a_realtime_run_shows_the_machines_wake_up_beside_the_loop_latency(
        tmp_path: Path) -> None:
    """The source's ``realtime`` event says how late its CPU woke before sample 0
    (nodes/realtime.wakeup_overshoot): the report carries it, in JSON and beside the loop
    latency, so misses can be told from the machine; a lockstep run has none."""
    run = Run(tmp_path / "rt.mcap")
    floor = {"granted": "pinned to CPU 0, SCHED_FIFO priority 60", "wakeup_p50_ns": 31_000,
             "wakeup_p99_ns": 1_762_000, "wakeup_max_ns": 3_984_000, "wakeup_sleeps": 400}
    run.event(0, "realtime", {"granted": "pinned to CPU 0"}, node="controller")
    run.event(0, "realtime", floor)
    run.samples(0, np.zeros((500, 6)), np.zeros((500, 6)))
    for w in range(5):
        run.loop((w * 100 + 99) * MS, w, (w + 1) * 100, 7 * w, 400_000, 900_000, 999_000)
    rep = report(run.close())
    assert rep.measured.realtime == floor  # the source's, not the controller's
    assert rep.to_json()["realtime"] == floor
    lines = dict(experiment_lines(rep.measured.experiments[0], rep.measured.realtime))
    assert lines["machine wake-up"].startswith("p50 31 us, p99 1762 us, max 3.98 ms over 400")
    plain = Run(tmp_path / "lockstep.mcap")
    plain.samples(0, np.zeros((200, 6)), np.zeros((200, 6)))
    plain.loop(99 * MS, 0, 100, 0, 200_000, 200_000, 200_000)
    rep = report(plain.close())
    assert rep.measured.realtime is None and rep.to_json()["realtime"] is None
    lines = dict(experiment_lines(rep.measured.experiments[0], rep.measured.realtime))
    assert "loop latency" in lines and "machine wake-up" not in lines


def test_windows_without_an_answered_sample_are_not_latency_figures(tmp_path: Path) -> None:
    """A controller that stopped leaves status/loop windows of misses only, whose latency
    fields are 0: they count as misses, not as a p50 of 0."""
    run = Run(tmp_path / "stopped.mcap")
    run.samples(0, np.zeros((1000, 6)), np.zeros((1000, 6)))
    for w in range(10):  # answered for 3 windows (p50 400 us), then every sample missed
        answered = w < 3
        run.loop((w * 100 + 99) * MS, w, (w + 1) * 100, 2 * min(w + 1, 3) + 100 * max(0, w - 2),
                 400_000 if answered else 0, 900_000 if answered else 0,
                 950_000 if answered else 0)
    lat = report(run.close()).measured.experiments[0].latency
    assert lat.misses == 6 + 700 and lat.samples == 1000
    assert lat.p50_s == pytest.approx(400e-6) and lat.p99_s == pytest.approx(900e-6)
    assert lat.max_s == pytest.approx(950e-6)
