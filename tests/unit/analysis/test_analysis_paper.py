"""The paper table on small synthetic recordings with known answers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from positioner.analysis.paper import paper_table
from positioner.analysis.render import summary_text
from positioner.analysis.report import json_path, write_json
from positioner.datasets import channels as ch
from positioner.datasets.codec import codec, encode_json
from positioner.datasets.mcap_io import RunWriter
from positioner.datasets.reader import Recording
from positioner.datasets.segments import segments, slice_channel

RIG = "sim0"
ZETA = -math.log(0.2) / math.sqrt(math.pi**2 + math.log(0.2) ** 2)  # 20 % overshoot
WN = 2 * math.pi * 40.0  # rad/s


def second_order(t: np.ndarray) -> np.ndarray:
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), 0 for t < 0."""
    wd = WN * math.sqrt(1 - ZETA**2)
    tt = np.clip(t, 0, None)
    r = 1 - np.exp(-ZETA * WN * tt) * (np.cos(wd * tt) + ZETA / math.sqrt(1 - ZETA**2)
                                       * np.sin(wd * tt))
    return np.where(t >= 0, r, 0.0)


def rise_10_90() -> float:
    t = np.arange(0, 0.1, 1e-6)
    r = second_order(t)
    return float(t[np.argmax(r >= 0.9)] - t[np.argmax(r >= 0.1)])


def experiment(name: str, figures: list[str], duration_s: float, index: int = 0) -> dict:
    return {"name": name, "index": index, "duration_s": duration_s, "figures": figures,
            "paper_ref": "", "description": "", "start": [0.0] * 6}


def write_run(path: Path, parts: list[tuple[dict, np.ndarray, np.ndarray, np.ndarray]], *,
              abort_after: int | None = None) -> Path:
    """parts: (experiment detail, x_setpoint, x_estimate, y_estimate) per experiment, at 1 kHz,
    back to back with a 100 ms gap. ``abort_after``: stop (leaving ``.part``) after that many
    samples of the last experiment, without its end event."""
    est_c, sp_c = codec("EstimatePose"), codec("SetpointPose")
    w = RunWriter(path, fsync=False)
    w.metadata("config", {"decoder": "paper"})
    ev = w.channel(ch.key(RIG, ch.EVENTS), ch.EVENTS.message)
    est = w.channel(ch.key(RIG, ch.ESTIMATE), ch.ESTIMATE.message)
    sp = w.channel(ch.key(RIG, ch.SETPOINT), ch.SETPOINT.message)
    t0, seq = 0, 0
    for j, (detail, xs, xe, ye) in enumerate(parts):
        last = j == len(parts) - 1
        w.write(ev, encode_json({"stamp_ns": t0, "node": "launcher",
                                 "type": "experiment_start", "detail": detail}), t0)
        n = xs.size if abort_after is None or not last else abort_after
        for k in range(n):
            s = t0 + k * 1_000_000
            w.write(est, est_c.pack(s, seq, xe[k], ye[k], 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0.0),
                    s, sequence=seq)
            w.write(sp, sp_c.pack(s, seq, xs[k], 0.0, 0.0, 0.0, 0.0, 0.0), s, sequence=seq)
            seq += 1
        if abort_after is not None and last:
            w.flush()
            return w.abort()
        t1 = t0 + xs.size * 1_000_000
        w.write(ev, encode_json({"stamp_ns": t1, "node": "launcher", "type": "experiment_end",
                                 "detail": detail}), t1)
        t0 = t1 + 100_000_000
    return w.close()


def step_part(index: int = 0, sigma: float = 6e-6, size: float = 100e-6, seed: int = 1):
    """Sixteen alternating steps of ``size`` in x every 0.4 s from 0.2 s (as step-x.toml)."""
    n = 6600
    t = np.arange(n) * 1e-3
    times = 0.2 + 0.4 * np.arange(16)
    xs = np.zeros(n)
    xe = np.zeros(n)
    level = 0.0
    for i, ts in enumerate(times):
        new = size if i % 2 == 0 else 0.0
        xs[t >= ts - 1e-9] = new
        xe += (new - level) * second_order(t - ts)
        level = new
    rng = np.random.default_rng(seed)
    xe += rng.normal(0, sigma, n)
    ye = rng.normal(0, sigma, n)
    return experiment("step-x", ["step"], n * 1e-3, index), xs, xe, ye


def hold_part(index: int = 0, sigma: float = 6e-6, seed: int = 2):
    n = 2000
    rng = np.random.default_rng(seed)
    drift = np.linspace(0, 20e-6, n)  # removed by the linear detrend
    return (experiment("hold", ["noise"], n * 1e-3, index), np.zeros(n),
            drift + rng.normal(0, sigma, n), rng.normal(0, sigma, n))


def rows(table, figure: str, word: str = "", source: str = "estimate"):
    return [r for r in table.rows if r.figure == figure and word in r.quantity
            and r.source == source]


@pytest.fixture(scope="module")
def suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("paper") / "suite.mcap"
    return write_run(path, [hold_part(0), step_part(1)])


def test_segments_and_slices(suite: Path) -> None:
    with Recording(suite) as rec:
        segs = segments(rec)
        assert [s.name for s in segs] == ["hold", "step-x"]
        assert segs[0].t0_ns == 0 and segs[0].t1_ns == 2_000_000_000 and segs[0].complete
        assert segs[1].t0_ns == 2_100_000_000 and segs[1].figures == ["step"]
        est = rec.read(ch.key(RIG, ch.ESTIMATE))
        assert slice_channel(est, segs[0])["stamp_ns"].size == 2000
        assert slice_channel(est, segs[1])["stamp_ns"].size == 6600


def test_step_figures_recovered(suite: Path) -> None:
    table = paper_table(suite)
    over = rows(table, "step", "overshoot")
    assert len(over) == 1 and "mean of 16" in over[0].quantity
    assert over[0].measured == pytest.approx(20.0, abs=2.0)
    assert over[0].ok
    rise = rows(table, "step", "rise")[0]
    assert rise.measured == pytest.approx(rise_10_90() * 1e3, abs=1.0)
    settle = rows(table, "step", "settling")[0]
    assert settle.ok and 20 < settle.measured < 220
    assert "band" in settle.quantity and settle.detail["settling_band_pct"] >= 2.0
    sse = rows(table, "step", "steady-state")[0]
    assert abs(sse.measured) < 1.0 and sse.unit == "um"
    assert not rows(table, "step", source="truth")  # no truth channel in this recording


def test_noise_rms_of_known_sigma(suite: Path) -> None:
    table = paper_table(suite)
    x, y = rows(table, "noise", "x noise")[0], rows(table, "noise", "y noise")[0]
    # the first 0.2 s are skipped: 1800 samples, sampling error of the rms ~ 6/sqrt(3600) um
    assert x.measured == pytest.approx(6.0, abs=0.4)
    assert y.measured == pytest.approx(6.0, abs=0.4)
    assert x.ok and y.ok and x.unit == "um"


def test_loop_design_rows_always_present(suite: Path) -> None:
    table = paper_table(suite)
    # model figures, shown once apart from the recording's rows (issue 10)
    assert not [r for r in table.rows if r.figure == "loop_design"]
    loop = table.model_rows
    assert {r.quantity for r in loop} == {"x crossover", "x phase margin", "y crossover",
                                          "y phase margin", "x/y crossover as run",
                                          "x/y phase margin as run"}
    assert all(r.source == "model" for r in loop)
    judged = {r.quantity: r for r in loop if r.ok is not None}
    # Section IV: 25.27 / 22.4 Hz crossover, 73.1 / 66.3 deg phase margin (+- 10 %). The x
    # margin is out of reach of eq. 13 on eq. 10's plant (tests/unit/control/test_control.py)
    assert judged["x crossover"].ok and judged["y crossover"].ok
    assert judged["y phase margin"].ok and not judged["x phase margin"].ok
    # DESIGN.md section 7: "Report it beside the paper's figure as the paper's inconsistency"
    assert "inconsistency" in judged["x phase margin"].note
    assert not any(r.note for q, r in judged.items() if q != "x phase margin")
    assert table.failed() == [r for r in table.rows if r.ok is False]


def test_without_step_experiment_no_step_rows(tmp_path: Path) -> None:
    table = paper_table(write_run(tmp_path / "hold.mcap", [hold_part()]))
    assert not [r for r in table.rows if r.figure == "step"]
    assert rows(table, "noise", "x noise")
    assert table.experiments == ["hold"]


def test_truncated_part_file(tmp_path: Path) -> None:
    part = write_run(tmp_path / "cut.mcap", [hold_part(0), step_part(1)], abort_after=4000)
    assert part.name.endswith(".mcap.part")
    with Recording(part) as rec:
        assert rec.truncated
        segs = segments(rec)
        assert not segs[-1].complete and segs[-1].t1_ns > segs[-1].t0_ns
    table = paper_table(part)
    assert table.truncated
    over = rows(table, "step", "overshoot")[0]
    assert "mean of" in over.quantity and over.measured == pytest.approx(20.0, abs=3.0)
    assert rows(table, "noise", "x noise")


def test_report_json_and_text(suite: Path, tmp_path: Path) -> None:
    table = paper_table(suite)
    out = write_json(table)
    assert out == json_path(suite) == suite.with_name("suite.paper.json")
    data = json.loads(out.read_text())
    assert data["decoder"] == "paper" and data["rows"]
    assert {"figure", "quantity", "paper", "measured", "unit", "ok", "source",
            "experiment"} <= data["rows"][0].keys()
    assert json_path(tmp_path / "a.mcap.part").name == "a.paper.json"
    text = summary_text(table)
    assert len(text.splitlines()) == len(table.rows) + len(table.model_rows) + 1
    from rich.console import Console

    with open(tmp_path / "t.txt", "w") as f:
        Console(file=f, width=160).print(table.render())
