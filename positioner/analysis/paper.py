"""The paper-vs-measured table (DESIGN.md section 7), from one recording.

Every figure of Section V of Yu & Kim (2010) is measured from the recorded channels only
(``estimate/pose``, ``setpoint/pose``, ``truth/pose`` when the simulator wrote it, and the
``events`` that delimit the experiments); the loop-design row is computed from the controller
design of eq. 13 and the plant model (source ``model``). A figure whose experiment is not in
the recording has no row. Each row carries an explicit pass criterion; where the paper gives
no number the row is informational (``ok`` is None).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal

from positioner.control import leadlag
from positioner.control.loops import AxisPlant, margins
from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.datasets.segments import Segment, find_rig, segments, slice_channel

from .metrics import (
    CYCLIC_LOWPASS_HZ,
    cyclic_error_rms,
    first_crossing,
    noise_rms,
    settling_time,
    staircase_metrics,
    travel_metrics,
    velocity_metrics,
)

AXES = ("x", "y", "z", "theta", "phi", "psi")
LINEAR = ("x", "y", "z")

# Step-response analysis (Fig. 4). Section V: "A 100-um step response in the x-direction and a
# 20-um step response in the y-direction are presented in Fig. 4. The results demonstrate a
# rise time of less than 25 ms, a maximum overshoot of about 20%, and a settling time of less
# than 220 ms without any steady-state errors in the x- and y-axes."
RISE_MAX_S = 0.025
OVERSHOOT_RANGE_PCT = (15.0, 25.0)  # "about 20%"
SETTLING_MAX_S = 0.220
SSE_MAX_UM = 1.0  # "without any steady-state errors": |error| below 1 um
PRE_STEP_S = 0.100  # pre-step plateau used for y_before and its noise
PEAK_FIT_HALF_S = 0.006  # quadratic fit of the peak over +-6 ms
PEAK_SEARCH_S = 0.100  # the peak is searched within 100 ms of the 90 % crossing
TAIL_FRACTION = 0.30  # steady state: the last 30 % of the window

# Section V: "the position noise is 6 um rms in both the x- and y-axes."
NOISE_PAPER_UM = 6.0
NOISE_TOL_UM = 1.5
NOISE_SKIP_S = 0.2
# DESIGN.md section 7: "position noise at most half the paper's through better decoding"
NOISE_BETTER_UM = NOISE_PAPER_UM / 2

# DESIGN.md section 7: "cyclic decoding error after a reference-free calibration at most 10 um
# rms over the whole travel"
CYCLIC_MAX_UM = 10.0

# Section IV: "The crossover frequencies in the horizontal modes are 25.27 and 22.4 Hz with the
# phase margins of 73.1 deg and 66.3 deg, respectively."
PAPER_LOOP = {"x": (25.27, 73.1), "y": (22.4, 66.3)}
# The design model of Section IV ("designed with the dynamic models"): eq. 10's M q'' = f,
# M = 1.52 kg, sampled with a zero-order hold at 1 kHz; the compute delay is not part of it.
DESIGN_PLANT = AxisPlant(inertia=1.52)
# The loop as the simulated rig runs it: air-bearing damping (stage/params.py, assumed) and the
# command delay d = 0.2 ms of DESIGN.md section 4.
LOOP_PLANT = AxisPlant(inertia=1.52, damping=2.0)
LOOP_PERIOD_S = 1e-3
LOOP_DELAY_S = 0.2e-3
LOOP_TOL = 0.10


@dataclass
class Row:
    """One line of the table: a paper claim and what the recording shows."""

    figure: str  # "step", "noise", ... or "loop_design"
    quantity: str
    paper: str  # the paper's value, as text
    measured: float | None  # None when it could not be measured (NaN in the math)
    unit: str
    ok: bool | None  # None: informational (no criterion) or not measurable
    criterion: str
    source: str  # "estimate" | "truth" | "model"
    experiment: str
    text: str = ""  # measured value as text when one number does not tell it (lists)
    detail: dict[str, Any] = field(default_factory=dict)

    def measured_text(self) -> str:
        if self.text:
            return self.text
        if self.measured is None:
            return "n/a"
        return _fmt(self.measured)


def _fmt(v: float) -> str:
    if v == 0 or not math.isfinite(v):
        return f"{v:g}"
    a = abs(v)
    if a >= 100:
        return f"{v:.1f}"
    if a >= 10:
        return f"{v:.2f}"
    if a >= 0.1:
        return f"{v:.3f}"
    return f"{v:.3g}"


def _num(v: Any) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return _num(obj)
    return obj


@dataclass
class PaperTable:
    path: Path
    rig: str
    decoder: str
    truncated: bool
    experiments: list[str]
    rows: list[Row]

    def to_json(self) -> dict[str, Any]:
        return _jsonable({
            "recording": str(self.path),
            "rig": self.rig,
            "decoder": self.decoder,
            "truncated": self.truncated,
            "experiments": self.experiments,
            "rows": [{"figure": r.figure, "quantity": r.quantity, "paper": r.paper,
                      "measured": r.measured, "measured_text": r.measured_text(),
                      "unit": r.unit, "ok": r.ok, "criterion": r.criterion,
                      "source": r.source, "experiment": r.experiment, "detail": r.detail}
                     for r in self.rows],
            "passed": sum(r.ok is True for r in self.rows),
            "failed": sum(r.ok is False for r in self.rows),
        })

    def render(self) -> Any:
        """A rich Table (columns figure, quantity, paper, measured, unit, source, ok)."""
        from rich.table import Table

        title = f"Paper vs measured: {self.path.name} (decoder {self.decoder}" + \
            (", truncated)" if self.truncated else ")")
        table = Table(title=title)
        for col in ("figure", "quantity", "paper", "measured", "unit", "source", "ok"):
            table.add_column(col, justify="right" if col == "measured" else "left")
        for r in self.rows:
            ok = {True: "[green]pass[/]", False: "[red]FAIL[/]", None: "[dim]-[/]"}[r.ok]
            table.add_row(r.figure, r.quantity, r.paper, r.measured_text(), r.unit, r.source,
                          ok)
        return table

    def failed(self) -> list[Row]:
        return [r for r in self.rows if r.ok is False]


# -- helpers ----------------------------------------------------------------------------------
def _moving_average(r: np.ndarray, n: int = 3) -> np.ndarray:
    """Centred n-sample moving average; the ends average what is there."""
    k = np.ones(n)
    return np.convolve(r, k, "same") / np.convolve(np.ones_like(r), k, "same")


def _jumps(ref: np.ndarray) -> np.ndarray:
    """Indices k where the reference jumps between samples k-1 and k (isolated changes)."""
    d = np.diff(ref)
    scale = max(float(np.max(np.abs(ref))), 1e-12) if ref.size else 1.0
    return np.flatnonzero(np.abs(d) > 1e-9 * scale) + 1


@dataclass(frozen=True)
class Ensemble:
    """Sign-normalised mean response of several steps of one axis.

    t: time from the step (s), negative over the pre-step plateau; r: mean of
    (y - y_before)/step over the steps; size: mean |step|, in the axis unit.
    """

    t: np.ndarray
    r: np.ndarray
    n_steps: int
    size: float
    sizes: np.ndarray


def ensemble(stamp_ns: np.ndarray, y: np.ndarray, step_ns: np.ndarray, steps: np.ndarray,
             ends_ns: np.ndarray, pre_ns: np.ndarray, dt: float) -> Ensemble | None:
    """Average the steps commanded at ``step_ns`` (signed sizes ``steps``), each observed from
    ``pre_ns`` before it to just before ``ends_ns`` (the next change, or the segment end), on a
    common grid of period ``dt``. Steps whose window is shorter than half the longest are
    dropped (the last step of a truncated recording)."""
    if step_ns.size == 0:
        return None
    t_s = (stamp_ns - stamp_ns[0]) * 1e-9
    avail = (ends_ns - step_ns) * 1e-9
    keep = avail >= 0.5 * avail.max()
    if not keep.any():
        return None
    post = float(avail[keep].min())
    pre = float(min(PRE_STEP_S, (pre_ns[keep] * 1e-9).min()))
    n_pre, n_post = int(math.floor(pre / dt + 1e-9)), int(math.floor(post / dt + 1e-9))
    if n_pre < 3 or n_post < 10:
        return None
    grid = np.arange(-n_pre, n_post) * dt
    rs = []
    for s_ns, size in zip(step_ns[keep], steps[keep]):
        ts = (s_ns - stamp_ns[0]) * 1e-9 + grid
        if ts[0] < t_s[0] - dt / 2 or ts[-1] > t_s[-1] + dt / 2:
            continue
        yy = np.interp(ts, t_s, y)
        before = float(np.mean(yy[:n_pre]))
        rs.append((yy - before) / size)
    if not rs:
        return None
    return Ensemble(grid, np.mean(rs, axis=0), len(rs), float(np.mean(np.abs(steps[keep]))),
                    steps[keep])


@dataclass(frozen=True)
class StepFigures:
    rise_time_s: float
    overshoot_pct: float
    peak_time_s: float
    settling_time_s: float
    band: float  # settling band, fraction of the step
    plateau_sigma: float  # of the averaged pre-step plateau, fraction of the step
    steady_state_error: float  # axis unit, mean of the tail minus target
    n_steps: int
    settling_time_raw_s: float = math.nan  # the same band on the unsmoothed mean response


def step_figures(e: Ensemble) -> StepFigures:
    """Rise, overshoot, settling and steady-state error of an averaged step response."""
    post = e.t >= 0
    t, r = e.t[post], e.r[post]
    dt = float(e.t[1] - e.t[0])
    # rise time (10-90 %) from a 3-sample centred moving average of the mean response
    smooth = _moving_average(e.r, 3)[post]
    t10, t90 = first_crossing(t, smooth, 0.1), first_crossing(t, smooth, 0.9)
    rise = t90 - t10
    # overshoot: the peak is located on a wider (9-sample) average, searched within 100 ms
    # after the 90 % crossing, then a least-squares parabola over +-6 ms of the mean response
    # gives its height -- not the max of the noise, which is biased upward.
    overshoot, t_peak = math.nan, math.nan
    if math.isfinite(t90):
        search = (t >= t90) & (t <= t90 + PEAK_SEARCH_S)
        if search.any():
            wide = _moving_average(e.r, 9)[post]
            k = int(np.flatnonzero(search)[np.argmax(wide[search])])
            h = max(2, int(round(PEAK_FIT_HALF_S / dt)))
            lo, hi = max(0, k - h), min(r.size, k + h + 1)
            tt = t[lo:hi] - t[k]
            a, b, c = np.polyfit(tt, r[lo:hi], 2)
            if a < 0 and tt[0] <= -b / (2 * a) <= tt[-1]:
                tv = -b / (2 * a)
                peak = c - b * b / (4 * a)
            else:  # no interior maximum: the fit's largest value in the window
                vals = np.polyval([a, b, c], tt)
                tv, peak = float(tt[np.argmax(vals)]), float(vals.max())
            overshoot = max(0.0, peak - 1.0) * 100.0
            t_peak = float(t[k] + tv)
    # settling: the last exit from a band of max(2 % of the step, 3 sigma) around the target,
    # taken on a 9-sample (9 ms) centred average of the mean response. Sigma is the noise of
    # that same average, from the pre-step plateau and from the tail of the window (the
    # larger: the platen's slow wander shows only over the longer tail). Without the
    # smoothing, a 3-sigma band is crossed by noise alone about once in 370 samples and one
    # stray sample would set the settling time; 9 ms is short against a 220 ms criterion.
    smooth9 = _moving_average(e.r, 9)
    pre = smooth9[e.t < 0][4:]  # drop the average's edge
    n_tail = max(1, int(round(TAIL_FRACTION * r.size)))
    tail = smooth9[post][-n_tail:-4] if n_tail > 8 else smooth9[post][-n_tail:]
    sigma = max(float(np.std(pre, ddof=1)) if pre.size > 1 else 0.0,
                float(np.std(tail, ddof=1)) if tail.size > 1 else 0.0)
    band = max(0.02, 3.0 * sigma)
    settle = settling_time(t[:-4], smooth9[post][:-4], band)
    settle_raw = settling_time(t, r, band)
    n_tail = max(1, int(round(TAIL_FRACTION * r.size)))
    sse = (float(np.mean(r[-n_tail:])) - 1.0) * e.size
    return StepFigures(rise, overshoot, t_peak, settle, band, sigma, sse, e.n_steps, settle_raw)


# -- the table -------------------------------------------------------------------------------
class _Data:
    """Channels of one recording, read once, sliced per segment."""

    def __init__(self, rec: Recording, rig: str) -> None:
        self.rec, self.rig = rec, rig
        self._topics = rec.topics()
        self._cache: dict[str, dict[str, np.ndarray] | None] = {}

    def channel(self, c: ch.Channel) -> dict[str, np.ndarray] | None:
        k = ch.key(self.rig, c)
        if k not in self._cache:
            data = self.rec.read(k) if k in self._topics else None
            if data is not None and data["stamp_ns"].size:
                order = np.argsort(data["stamp_ns"], kind="stable")
                if (np.diff(order) != 1).any():
                    data = {f: v[order] for f, v in data.items()}
            self._cache[k] = data if data is not None and data["stamp_ns"].size else None
        return self._cache[k]

    def seg(self, c: ch.Channel, s: Segment) -> dict[str, np.ndarray] | None:
        data = self.channel(c)
        if data is None:
            return None
        out = slice_channel(data, s)
        return out if out["stamp_ns"].size else None


def _scale(axis: str) -> tuple[float, str]:
    return (1e6, "um") if axis in LINEAR else (1e6, "urad")


def _step_rows(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
               truth: dict[str, np.ndarray] | None) -> list[Row]:
    rows: list[Row] = []
    stamps_sp = sp["stamp_ns"]
    dt = float(np.median(np.diff(est["stamp_ns"]))) * 1e-9 if est["stamp_ns"].size > 1 else 1e-3
    all_jumps = np.unique(np.concatenate([_jumps(sp[a]) for a in AXES]))
    for axis in AXES:
        j = _jumps(sp[axis])
        if j.size == 0:
            continue
        step_ns = stamps_sp[j]
        sizes = sp[axis][j] - sp[axis][j - 1]
        # the window runs to just before the next change of the reference (any axis)
        nxt = np.searchsorted(stamps_sp[all_jumps], step_ns, side="right")
        ends = np.where(nxt < all_jumps.size,
                        stamps_sp[all_jumps[np.minimum(nxt, all_jumps.size - 1)]],
                        min(int(seg.t1_ns), int(est["stamp_ns"][-1]) + 1))
        prv = np.searchsorted(stamps_sp[all_jumps], step_ns, side="left") - 1
        starts = np.where(prv >= 0, stamps_sp[all_jumps[np.maximum(prv, 0)]],
                          max(int(seg.t0_ns), int(est["stamp_ns"][0])))
        mult, unit = _scale(axis)
        size_txt = f"{np.mean(np.abs(sizes)) * mult:.4g} {unit}"
        for source, data in (("estimate", est), ("truth", truth)):
            if data is None:
                continue
            e = ensemble(data["stamp_ns"], data[axis], step_ns, sizes, ends, step_ns - starts,
                         dt)
            if e is None:
                continue
            scale = math.nan
            if source == "truth":
                # the platen's own step: a decoder with cyclic error makes a commanded (decoded)
                # step of the platen a different size, so the truth's shape is judged against
                # its own final level and the size ratio is reported on its own row
                n_tail = max(1, int(round(TAIL_FRACTION * int((e.t >= 0).sum()))))
                scale = float(np.mean(e.r[-n_tail:]))
                if scale > 0.2:
                    e = Ensemble(e.t, e.r / scale, e.n_steps, e.size * scale, e.sizes)
            f = step_figures(e)
            common = {"n_steps": f.n_steps, "step_size": e.size, "window_s": float(e.t[-1]),
                      "settling_band_pct": f.band * 100, "plateau_sigma_pct": f.plateau_sigma
                      * 100, "peak_time_s": f.peak_time_s,
                      "settling_time_raw_s": f.settling_time_raw_s}
            name = f"{axis} {size_txt} step, mean of {f.n_steps}"
            lo, hi = OVERSHOOT_RANGE_PCT
            sse_um = f.steady_state_error * mult
            rows += [
                Row("step", f"{name}: rise time 10-90 %", "< 25 ms", _num(f.rise_time_s * 1e3),
                    "ms", bool(f.rise_time_s < RISE_MAX_S) if math.isfinite(f.rise_time_s)
                    else False, "< 25 ms", source, seg.name, detail=common),
                Row("step", f"{name}: overshoot", "about 20 %", _num(f.overshoot_pct), "%",
                    bool(lo <= f.overshoot_pct <= hi) if math.isfinite(f.overshoot_pct)
                    else False, f"{lo:g}-{hi:g} %", source, seg.name, detail=common),
                Row("step", f"{name}: settling time (band +-{f.band * 100:.1f} %)", "< 220 ms",
                    _num(f.settling_time_s * 1e3), "ms",
                    bool(f.settling_time_s < SETTLING_MAX_S)
                    if math.isfinite(f.settling_time_s) else False, "< 220 ms", source,
                    seg.name, detail=common),
            ]
            if source == "truth":
                rows.append(Row("step", f"{name}: platen step / commanded step", "1",
                                _num(scale), "", None, "informational (decoder scale error)",
                                source, seg.name, detail=common))
            else:
                rows.append(Row("step", f"{name}: steady-state error", "none", _num(sse_um),
                                unit, bool(abs(sse_um) < SSE_MAX_UM),
                                f"|e| < {SSE_MAX_UM:g} {unit}", source, seg.name,
                                detail=common))
    return rows


def _after(data: dict[str, np.ndarray], seg: Segment, skip_s: float) -> dict[str, np.ndarray]:
    t0 = int(data["stamp_ns"][0]) if seg.t0_ns is None else seg.t0_ns
    sel = data["stamp_ns"] >= t0 + int(skip_s * 1e9)
    return {k: v[sel] for k, v in data.items()}


def _noise_rows(seg: Segment, est: dict[str, np.ndarray], truth: dict[str, np.ndarray] | None,
                decoder: str) -> list[Row]:
    rows: list[Row] = []
    for source, data in (("estimate", est), ("truth", truth)):
        if data is None:
            continue
        d = _after(data, seg, NOISE_SKIP_S)
        if d["stamp_ns"].size < 10:
            continue
        t = (d["stamp_ns"] - d["stamp_ns"][0]) * 1e-9
        for axis in ("x", "y"):
            rms = noise_rms(d[axis], detrend=True, t=t) * 1e6
            if source == "truth":
                ok, crit = None, "informational (platen motion)"
            elif decoder == "paper":
                ok, crit = bool(abs(rms - NOISE_PAPER_UM) <= NOISE_TOL_UM), \
                    f"{NOISE_PAPER_UM:g} +- {NOISE_TOL_UM:g} um"
            else:  # DESIGN.md 7: at most half the paper's noise with better decoding
                ok, crit = bool(rms <= NOISE_BETTER_UM), (f"<= {NOISE_BETTER_UM:g} um "
                                                          "(DESIGN 7: half the paper's)")
            rows.append(Row("noise", f"{axis} noise rms (detrended)", "6 um rms", _num(rms),
                            "um", ok, crit, source, seg.name,
                            detail={"samples": int(d[axis].size), "skip_s": NOISE_SKIP_S}))
        rms = noise_rms(d["psi"], detrend=True, t=t) * 1e6
        rows.append(Row("noise", "psi noise rms (detrended)", "not given", _num(rms), "urad",
                        None, "informational", source, seg.name,
                        detail={"samples": int(d["psi"].size)}))
    return rows


def _plateau_times(sp: dict[str, np.ndarray], axis: str) -> tuple[np.ndarray, np.ndarray]:
    j = _jumps(sp[axis])
    return sp["stamp_ns"][j], sp[axis][j] - sp[axis][j - 1]


def _staircase(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray], axis: str
               ) -> tuple[dict[str, Any], np.ndarray, np.ndarray, np.ndarray] | None:
    step_ns, commanded = _plateau_times(sp, axis)
    if step_ns.size == 0:
        return None
    t0 = int(est["stamp_ns"][0])
    t = (est["stamp_ns"] - t0) * 1e-9
    steps = (step_ns - t0) * 1e-9
    dwell = float(np.median(np.diff(steps))) if steps.size > 1 else float(steps[0])
    dwell = min(dwell, float(steps[0]))  # plateau 0 must fit before the first step
    # drop steps whose plateau is cut by the end of a truncated recording
    end = float(t[-1])
    keep = steps + 0.6 * dwell <= end
    steps, commanded = steps[keep], commanded[keep]
    if steps.size == 0:
        return None
    settle = 0.5 * dwell  # past the settling time (< 220 ms at a 0.3 s dwell: 150 ms)
    m = staircase_metrics(t, est[axis], steps, dwell_s=dwell, settle_s=settle)
    sg, n = m["sigmas"], m["counts"]
    stderr = np.sqrt(sg[:-1] ** 2 / n[:-1] + sg[1:] ** 2 / n[1:])
    m["dwell_s"], m["settle_s"] = dwell, settle
    return m, commanded, stderr, steps


def _resolution_rows(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray]
                     ) -> list[Row]:
    # Section V: "The resolution is better than 10 um"
    rows: list[Row] = []
    for axis in ("x", "y"):
        got = _staircase(seg, est, sp, axis)
        if got is None:
            continue
        m, commanded, stderr, _ = got
        sizes = m["step_sizes"] * 1e6
        det = {"commanded_um": commanded * 1e6, "step_sizes_um": sizes,
               "stderr_um": stderr * 1e6, "levels_um": m["levels"] * 1e6,
               "dwell_s": m["dwell_s"], "settle_s": m["settle_s"]}
        cmd = f"{np.mean(np.abs(commanded)) * 1e6:.3g} um"
        rows += [
            Row("resolution", f"{axis} {cmd} staircase: measured steps (min |step|)",
                "better than 10 um", _num(np.min(np.abs(sizes))), "um", None, "informational",
                "estimate", seg.name, text=", ".join(f"{s:+.1f}" for s in sizes), detail=det),
            Row("resolution", f"{axis} staircase: pooled plateau noise", "6 um rms",
                _num(m["sigma"] * 1e6), "um", None, "informational", "estimate", seg.name),
            Row("resolution", f"{axis} staircase: single readings distinguishable "
                "(|step| > 2*sqrt2*sigma)", "10 um steps distinguishable",
                float(m["distinguishable"]), "", None,
                f"informational; threshold {m['threshold'] * 1e6:.1f} um", "estimate",
                seg.name, text=str(m["distinguishable"]).lower()),
            Row("resolution", f"{axis} staircase: plateau means differ (|step| > 3 SE)",
                "10 um steps distinguishable", float(m["significant"]), "",
                bool(m["significant"]), "every step significant", "estimate", seg.name,
                text=str(m["significant"]).lower()),
        ]
    return rows


def _psi_rows(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray]) -> list[Row]:
    # Section V: "Staircase step responses of 0.1 deg and 0.01 deg rotations about the z-axis
    # are presented in Fig. 5."
    got = _staircase(seg, est, sp, "psi")
    if got is None:
        return []
    m, commanded, stderr, _ = got
    sizes = np.degrees(m["step_sizes"])
    cmd = np.degrees(commanded)
    rows: list[Row] = []
    groups = sorted({round(abs(c), 6) for c in cmd}, reverse=True)
    for g in groups:
        sel = np.isclose(np.abs(cmd), g, rtol=1e-3)
        within = np.abs(sizes[sel] - cmd[sel]) <= 0.2 * np.abs(cmd[sel])
        signif = np.abs(m["step_sizes"][sel]) > 3.0 * stderr[sel]
        rows.append(Row(
            "psi_staircase", f"psi {g:g} deg steps ({int(sel.sum())}): measured sizes",
            f"{g:g} deg staircase", _num(np.mean(sizes[sel])), "deg",
            bool(within.all() and signif.all()), "each within 20 % of commanded and > 3 SE",
            "estimate", seg.name, text=", ".join(f"{s:+.4f}" for s in sizes[sel]),
            detail={"commanded_deg": cmd[sel], "sizes_deg": sizes[sel],
                    "stderr_deg": np.degrees(stderr[sel]), "within_20pct": within,
                    "significant": signif, "sigma_urad": m["sigma"] * 1e6}))
    return rows


def _rotation_rows(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray] | None
                   ) -> list[Row]:
    # Section V: "Fig. 6(a) presents the large-angle rotation motion of 18.6 deg."
    tm = travel_metrics(np.degrees(est["psi"]))
    need = 18.6 * 0.99
    # a range beyond the commanded one is a runaway, not a reproduction
    cmd = float(np.degrees(np.ptp(sp["psi"]))) if sp is not None else math.inf
    return [Row("rotation", "psi range", "18.6 deg", _num(tm.range), "deg",
                bool(need <= tm.range <= 1.01 * cmd + 0.01),
                f">= {need:.2f} deg (18.6 - 1 %), <= commanded + 1 %", "estimate", seg.name,
                detail={"min_deg": tm.minimum, "max_deg": tm.maximum, "commanded_deg": cmd})]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


def _travel_rows(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray],
                 truth: dict[str, np.ndarray] | None, decoder: str) -> list[Row]:
    # Section V: "The travel ranges of 220 mm in the x-direction and 200 mm in the y-direction
    # were achieved in the x-y plane. The scanning velocity was 8 mm/s."
    axis = max(("x", "y"), key=lambda a: float(np.ptp(sp[a])))
    paper_mm = 220.0 if axis == "x" else 200.0
    need = paper_mm * 0.995
    tm = travel_metrics(est[axis] * 1e3)
    cmd = float(np.ptp(sp[axis])) * 1e3
    rows = [Row("travel", f"{axis} range", f"{paper_mm:g} mm", _num(tm.range), "mm",
                bool(need <= tm.range <= 1.01 * cmd + 0.01),
                f">= {need:.1f} mm ({paper_mm:g} - 0.5 %), <= commanded + 1 %", "estimate",
                seg.name, detail={"min_mm": tm.minimum, "max_mm": tm.maximum,
                                  "commanded_mm": cmd})]
    # scan speed: over the constant-velocity part of the longest move of the reference
    t = (sp["stamp_ns"] - sp["stamp_ns"][0]) * 1e-9
    if t.size > 3:
        v = np.gradient(sp[axis], t)
        moving = np.abs(v) > 1e-6
        runs = _runs(moving)
        if runs:
            a, b = max(runs, key=lambda r: r[1] - r[0])
            vm = float(np.median(v[a:b]))
            flat = np.zeros_like(moving)
            flat[a:b] = np.abs(v[a:b] - vm) <= 0.01 * abs(vm)
            c, d = max(_runs(flat), key=lambda r: r[1] - r[0])
            sel = (est["stamp_ns"] >= sp["stamp_ns"][c]) & (est["stamp_ns"] < sp["stamp_ns"][d - 1])
            if sel.sum() > 10:
                te = (est["stamp_ns"][sel] - est["stamp_ns"][sel][0]) * 1e-9
                speed = abs(float(np.polyfit(te, est[axis][sel], 1)[0])) * 1e3
                rows.append(Row("travel", f"{axis} scan speed (constant-velocity part)",
                                "8 mm/s", _num(speed), "mm/s", bool(abs(speed - 8.0) <= 0.16),
                                "8 mm/s +- 2 %", "estimate", seg.name,
                                detail={"window_s": float(te[-1]),
                                        "commanded_mm_s": abs(vm) * 1e3}))
    if truth is not None:
        rows.append(_cyclic_row(seg, est, truth, axis, decoder))
    return rows


def _cyclic_row(seg: Segment, est: dict[str, np.ndarray], truth: dict[str, np.ndarray],
                axis: str, decoder: str) -> Row:
    """DESIGN.md section 7: "cyclic decoding error after a reference-free calibration at most
    10 um rms over the whole travel" (estimate less the simulator's truth, sample by sample)."""
    seq, ei, ti = np.intersect1d(est["seq"], truth["seq"], return_indices=True)
    t = est["stamp_ns"][ei] * 1e-9
    rms = cyclic_error_rms(t, est[axis][ei] - truth[axis][ti]) * 1e6
    judged = decoder != "paper"  # the paper's decoder ignores the field's harmonics
    return Row("travel", f"{axis} cyclic decoding error over the travel (estimate - truth, "
               f"{CYCLIC_LOWPASS_HZ:g} Hz low-pass, mean removed)", "not given", _num(rms), "um",
               bool(rms <= CYCLIC_MAX_UM) if judged else None,
               f"<= {CYCLIC_MAX_UM:g} um (DESIGN 7)" if judged else
               "informational (the paper's decoder ignores the harmonics)", "truth", seg.name,
               detail={"samples": int(seq.size), "calibration": "see the recording's "
                       "calibration channel"})


def _velocity_rows(seg: Segment, est: dict[str, np.ndarray], sp: dict[str, np.ndarray]
                   ) -> list[Row]:
    # Section V: "a maximum velocity of 0.3 m/s was achieved between 0.2 s and 0.3 s with an
    # acceleration of 3.6 m/s^2. Less than 5% overshoot due to the abrupt velocity change
    # occurred at the ends of the steps."
    t0 = seg.t0_ns
    ref = np.interp(est["stamp_ns"], sp["stamp_ns"], sp["y"])
    t = (est["stamp_ns"] - t0) * 1e-9
    vm = velocity_metrics(t, est["y"], ref)
    over = max(vm.overshoot_pct) if vm.overshoot_pct else math.nan
    rows = [
        Row("velocity", "y max speed", "0.3 m/s", _num(vm.max_speed), "m/s",
            bool(vm.max_speed >= 0.3 * 0.98), ">= 0.294 m/s (0.3 - 2 %)", "estimate", seg.name),
        Row("velocity", "y peak acceleration (incl. the corners' transients)", "3.6 m/s^2",
            _num(vm.max_accel), "m/s^2", None, "informational: the ramp row below is the "
            "criterion", "estimate", seg.name),
        Row("velocity", "y overshoot at the move ends (max)", "< 5 %", _num(over), "%",
            bool(over < 5.0) if math.isfinite(over) else None, "< 5 %", "estimate", seg.name,
            text=", ".join(f"{o:.2f}" for o in vm.overshoot_pct),
            detail={"per_move_pct": list(vm.overshoot_pct)}),
    ]
    # the profile's acceleration, as the paper quotes it: the median |a| of the platen where
    # the reference accelerates at more than half its peak (max_accel above includes the
    # transients at the corners of the profile)
    dt = float(np.median(np.diff(t)))
    n = max(int(round(0.021 / dt)) | 1, 5)
    acc = signal.savgol_filter(est["y"], n, 3, deriv=2, delta=dt)
    acc_ref = signal.savgol_filter(ref, n, 3, deriv=2, delta=dt)
    ramp = np.abs(acc_ref) > 0.5 * np.abs(acc_ref).max() if acc_ref.size else acc_ref > 0
    if ramp.any():
        a_med = float(np.median(np.abs(acc[ramp])))
        rows.append(Row("velocity", "y acceleration on the ramps (median |a|)", "3.6 m/s^2",
                        _num(a_med), "m/s^2", bool(abs(a_med - 3.6) <= 0.36),
                        "3.6 +- 10 % m/s^2", "estimate", seg.name,
                        detail={"reference_median_m_s2": float(np.median(np.abs(
                            acc_ref[ramp])))}))
    if vm.fast_windows_s:
        a, b = vm.fast_windows_s[0]
        rows.append(Row("velocity", "first move at >= 95 % of max speed", "0.2-0.3 s",
                        _num(b - a) if math.isfinite(a) else None, "s", None, "informational",
                        "estimate", seg.name, text=f"{a:.3f}-{b:.3f}",
                        detail={"from_s": a, "to_s": b}))
    return rows


def loop_design_rows() -> list[Row]:
    """Crossover and phase margin of eq. 13 on the design model (judged against Section IV),
    and on the loop as the rig runs it (damping, 0.2 ms delay; informational)."""
    design = margins(leadlag.XY, DESIGN_PLANT, period=LOOP_PERIOD_S, delay=1e-9)
    run = margins(leadlag.XY, LOOP_PLANT, period=LOOP_PERIOD_S, delay=LOOP_DELAY_S)
    det = {"plant": {"inertia": DESIGN_PLANT.inertia, "damping": 0.0},
           "period_s": LOOP_PERIOD_S, "delay_s": 0.0, "hold": "zero-order"}
    det_run = {"plant": {"inertia": LOOP_PLANT.inertia, "damping": LOOP_PLANT.damping},
               "period_s": LOOP_PERIOD_S, "delay_s": LOOP_DELAY_S}
    rows = []
    for axis, (fc, pm) in PAPER_LOOP.items():
        rows += [
            Row("loop_design", f"{axis} crossover", f"{fc:g} Hz", design.crossover_hz, "Hz",
                bool(abs(design.crossover_hz - fc) <= LOOP_TOL * fc), f"{fc:g} Hz +- 10 %",
                "model", "", detail=det),
            Row("loop_design", f"{axis} phase margin", f"{pm:g} deg",
                design.phase_margin_deg, "deg",
                bool(abs(design.phase_margin_deg - pm) <= LOOP_TOL * pm),
                f"{pm:g} deg +- 10 %", "model", "", detail=det),
        ]
    rows += [
        Row("loop_design", "x/y crossover as run", "", run.crossover_hz, "Hz", None,
            "informational (damping, 0.2 ms delay)", "model", "", detail=det_run),
        Row("loop_design", "x/y phase margin as run", "", run.phase_margin_deg, "deg", None,
            "informational (damping, 0.2 ms delay)", "model", "", detail=det_run),
    ]
    return rows


def paper_table(path: str | os.PathLike[str] | Recording, rig: str | None = None
                ) -> PaperTable:
    """The paper-vs-measured table of a recording (complete or truncated)."""
    own = not isinstance(path, Recording)
    rec = Recording(path) if own else path  # type: ignore[arg-type]
    try:
        rig = find_rig(rec) if rig is None else rig
        decoder = rec.metadata().get("config", {}).get("decoder", "unknown")
        data = _Data(rec, rig)
        rows: list[Row] = []
        segs = segments(rec, rig)
        for seg in segs:
            figs = set(seg.figures)
            est = data.seg(ch.ESTIMATE, seg)
            sp = data.seg(ch.SETPOINT, seg)
            truth = data.seg(ch.TRUTH, seg)
            if est is None or est["stamp_ns"].size < 10:
                continue
            first = len(rows)
            if "step" in figs and sp is not None:
                rows += _step_rows(seg, est, sp, truth)
            if "noise" in figs:
                rows += _noise_rows(seg, est, truth, decoder)
            if "resolution" in figs and sp is not None:
                rows += _resolution_rows(seg, est, sp)
            if "psi_staircase" in figs and sp is not None:
                rows += _psi_rows(seg, est, sp)
            if "rotation" in figs:
                rows += _rotation_rows(seg, est, sp)
            if "travel" in figs and sp is not None:
                rows += _travel_rows(seg, est, sp, truth, decoder)
            if "velocity" in figs and sp is not None:
                rows += _velocity_rows(seg, est, sp)
            if not seg.complete:  # the recording ends inside this experiment
                for r in rows[first:]:
                    r.experiment = f"{seg.name} (incomplete)"
                    r.detail["segment_complete"] = False
        rows += loop_design_rows()
        return PaperTable(path=rec.path, rig=rig, decoder=decoder, truncated=rec.truncated,
                          experiments=[s.name for s in segs], rows=rows)
    finally:
        if own:
            rec.close()


def paper_tables(paths: Iterable[str | os.PathLike[str]]) -> list[PaperTable]:
    return [paper_table(p) for p in paths]


__all__ = ["Ensemble", "PaperTable", "Row", "StepFigures", "ensemble", "loop_design_rows",
           "paper_table", "step_figures"]
