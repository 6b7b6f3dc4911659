"""The report of one recording: its model, its JSON (schema ``positioner.report/1``, documented
in docs/report-schema.md), its terminal rendering and its plain-text lines.

A report holds what every experiment of the recording shows (``measure.Experiment``), the
paper-vs-measured rows (one view of those measurements, ``criteria``), and the loop-design
figures of the model, once (they are not figures of the recording).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from positioner.atomic import write_text

from .measure import Experiment, Measured, Motion, Staircase, StepSet
from .steps import Spread

SCHEMA = "positioner.report/1"
LINEAR = ("x", "y", "z")


@dataclass
class Row:
    """One line of the paper table: a paper claim and what the recording (or the model)
    shows."""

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
    note: str = ""  # e.g. why a model figure cannot meet the paper's

    def measured_text(self) -> str:
        if self.text:
            return self.text
        if self.measured is None:
            return "n/a"
        return fmt(self.measured)

    def to_json(self) -> dict[str, Any]:
        return {"figure": self.figure, "quantity": self.quantity, "paper": self.paper,
                "measured": self.measured, "measured_text": self.measured_text(),
                "unit": self.unit, "ok": self.ok, "criterion": self.criterion,
                "source": self.source, "experiment": self.experiment, "detail": self.detail,
                **({"note": self.note} if self.note else {})}


def fmt(v: float) -> str:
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


def num(v: Any) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return num(obj)
    return obj


def unit(axis: str) -> tuple[float, str]:
    """(scale, unit) of small displacements: um for x, y, z, urad for the angles."""
    return (1e6, "um") if axis in LINEAR else (1e6, "urad")


def _spread(s: Spread, scale: float = 1.0) -> dict[str, Any]:
    return {"mean": s.mean * scale, "std": s.std * scale, "min": s.minimum * scale,
            "max": s.maximum * scale, "n": s.n}


def steps_json(s: StepSet) -> dict[str, Any]:
    k, u = unit(s.axis)
    f = s.figures
    sp = s.spreads()
    return {"axis": s.axis, "source": s.source, "unit": u, "size": s.ensemble.size * k,
            "n_steps": f.n_steps, "rise_time_ms": f.rise_time_s * 1e3,
            "overshoot_pct": f.overshoot_pct, "peak_time_ms": f.peak_time_s * 1e3,
            "settling_time_ms": f.settling_time_s * 1e3, "settling_band_pct": f.band * 100,
            "steady_state_error": f.steady_state_error * k,
            "scale": s.scale if s.source == "truth" else None,
            "spread": {"rise_time_ms": _spread(sp["rise_time_s"], 1e3),
                       "overshoot_pct": _spread(sp["overshoot_pct"]),
                       "settling_time_ms": _spread(sp["settling_time_s"], 1e3),
                       "steady_state_error": _spread(sp["steady_state_error"], k)}}


def staircase_json(s: Staircase) -> dict[str, Any]:
    k, u = unit(s.axis)
    m = s.metrics
    return {"axis": s.axis, "unit": u, "dwell_s": s.dwell_s, "settle_s": s.settle_s,
            "sigma": m["sigma"] * k, "threshold": m["threshold"] * k,
            "distinguishable": m["distinguishable"], "significant": m["significant"],
            "plateaus": [{"level": lv * k, "sigma": sg * k, "samples": int(n)}
                         for lv, sg, n in zip(m["levels"], m["sigmas"], m["counts"])],
            "steps": [{"at_s": float(t), "commanded": c * k, "measured": d * k,
                       "stderr": e * k, "significant": bool(abs(d) > 3 * e)}
                      for t, c, d, e in zip(s.step_times_s, s.commanded, m["step_sizes"],
                                            s.stderr)]}


def motion_units(axis: str) -> tuple[float, dict[str, str]]:
    """(scale of ranges, units) of a move: mm and m/s, or deg and deg/s."""
    if axis in LINEAR:
        return 1e3, {"range": "mm", "velocity": "m/s", "acceleration": "m/s^2",
                     "cyclic_error": "um"}
    return math.degrees(1.0), {"range": "deg", "velocity": "deg/s",
                               "acceleration": "deg/s^2", "cyclic_error": "urad"}


def motion_json(m: Motion) -> dict[str, Any]:
    r, units = motion_units(m.axis)
    v = 1.0 if m.axis in LINEAR else math.degrees(1.0)
    out: dict[str, Any] = {
        "axis": m.axis, "units": units, "range": m.travel.range * r,
        "min": m.travel.minimum * r, "max": m.travel.maximum * r,
        "commanded_range": m.commanded_range * r,
        "peak_velocity": m.velocity.max_speed * v if m.velocity else None,
        "peak_acceleration": m.velocity.max_accel * v if m.velocity else None,
        "end_overshoot_pct": list(m.velocity.overshoot_pct) if m.velocity else [],
        "scan_speed": m.scan_speed * v, "scan_commanded": m.scan_commanded * v,
        "scan_window_s": m.scan_window_s,
        "ramp_acceleration": m.ramp_accel * v,
        "ramp_acceleration_commanded": m.ramp_accel_commanded * v,
        "first_fast_s": list(m.first_fast_s),
        "cyclic_error_rms": m.cyclic_error_rms * 1e6, "cyclic_samples": m.cyclic_samples}
    return out


def experiment_json(e: Experiment) -> dict[str, Any]:
    s = e.segment
    lat = e.latency
    return {
        "name": s.name, "index": s.index, "t0_ns": s.t0_ns, "t1_ns": s.t1_ns,
        "duration_s": s.duration_s, "complete": s.complete, "figures": s.figures,
        "paper_ref": s.detail.get("paper_ref"), "samples": e.samples,
        "steps": [steps_json(x) for x in e.steps],
        "staircases": [staircase_json(x) for x in e.staircases],
        "noise": None if not e.noise else {
            "skip_s": e.noise_skip_s,
            **{src: {a: {"unit": unit(a)[1], **n.to_json(unit(a)[0])} for a, n in per.items()}
               for src, per in e.noise.items()}},
        "motion": [motion_json(m) for m in e.motions],
        "latency": None if lat is None else {
            "windows": lat.windows, "samples": lat.samples, "misses": lat.misses,
            "miss_rate": lat.misses / lat.samples if lat.samples else None,
            "p50_ms": lat.p50_s * 1e3, "p99_ms": lat.p99_s * 1e3, "p999_ms": lat.p999_s * 1e3,
            "p999_estimated": True, "max_ms": lat.max_s * 1e3},
        "channels": {k: {"messages": c.messages, "seq_gaps": c.seq_gaps}
                     for k, c in e.channels.items()},
        "calibration": e.calibration,
        "faults": e.faults,
    }


@dataclass
class Report:
    """The report of one recording (complete or truncated)."""

    path: Path
    measured: Measured
    rows: list[Row]  # the paper view: figures of the recording beside the paper's
    model_rows: list[Row]  # the loop design, from the model (not from the recording)
    truncated: bool = False
    undecodable: int = 0

    @property
    def rig(self) -> str:
        return self.measured.rig

    @property
    def decoder(self) -> str:
        return self.measured.decoder

    @property
    def experiments(self) -> list[str]:
        """The names of the recording's experiments, in order."""
        return [s.name for s in self.measured.segments]

    def failed(self) -> list[Row]:
        """The recording's rows that miss the paper's criterion (the model's are apart)."""
        return [r for r in self.rows if r.ok is False]

    def to_json(self) -> dict[str, Any]:
        m = self.measured
        return jsonable({
            "schema": SCHEMA,
            "recording": str(self.path),
            "rig": m.rig,
            "decoder": m.decoder,
            "truncated": self.truncated,
            "undecodable": self.undecodable,
            "experiments": [experiment_json(e) for e in m.experiments],
            "channels": {t: {"messages": n, **({"logger": m.logger_stats[t]}
                                               if t in m.logger_stats else {})}
                         for t, n in sorted(m.counts.items())},
            "run_end": m.run_end,
            "realtime": m.realtime,
            "accounting": {k: {"published": a.published, "received": a.received,
                               "recorded": a.recorded, "lost": a.lost}
                           for k, a in m.accounts.items()},
            "rows": [r.to_json() for r in self.rows],
            "model": [r.to_json() for r in self.model_rows],
            "passed": sum(r.ok is True for r in self.rows),
            "failed": sum(r.ok is False for r in self.rows),
        })

    def render(self) -> Any:
        """Rich renderables: the experiments, the paper table, the model's loop design."""
        from rich.console import Group

        return Group(*experiment_tables(self), accounting_rich(self), paper_rich(self),
                     model_rich(self))


# -- rendering ----------------------------------------------------------------------------
def _pm(value: float, s: Spread, digits: int = 1) -> str:
    if not math.isfinite(value):
        return "n/a"
    text = f"{value:.{digits}f}"
    if s.n > 1 and math.isfinite(s.std):
        text += f" ± {s.std:.{digits}f}"
    return text


def experiment_lines(e: Experiment, realtime: dict[str, Any] | None = None
                     ) -> list[tuple[str, str]]:
    """(what, figures) lines describing an experiment; ``realtime``: the run's source's
    ``realtime`` event detail, whose wake-up figures go beside the loop latency."""
    out: list[tuple[str, str]] = []
    for s in e.steps:
        k, u = unit(s.axis)
        f, sp = s.figures, s.spreads()
        what = f"{s.axis} steps {s.ensemble.size * k:.4g} {u} x{f.n_steps} ({s.source})"
        out.append((what, (f"rise {_pm(f.rise_time_s * 1e3, _scaled(sp['rise_time_s'], 1e3))}"
                    f" ms, overshoot {_pm(f.overshoot_pct, sp['overshoot_pct'])} %, settling "
                    f"{_pm(f.settling_time_s * 1e3, _scaled(sp['settling_time_s'], 1e3), 0)}"
                    f" ms, steady-state error {f.steady_state_error * k:+.2f} {u}"
                    " (mean response; ± the spread of single steps)")))
    for st in e.staircases:
        k, u = unit(st.axis)
        m = st.metrics
        sizes = ", ".join(f"{v * k:+.1f}" for v in m["step_sizes"])
        out.append((f"{st.axis} staircase, {st.commanded.size} steps",
                    (f"steps {sizes} {u}; plateau noise {m['sigma'] * k:.2f} {u}; "
                    f"{'every' if m['significant'] else 'not every'} step > 3 SE")))
    for src, per in e.noise.items():
        parts = [f"{a} {n.rms * unit(a)[0]:.2f} {unit(a)[1]}" for a, n in per.items()]
        label = {"platen": "platen (truth)", "decoder_error": "decoder error"}.get(src, src)
        out.append((f"hold noise rms, {label}", ", ".join(parts)))
    for mo in e.motions:
        r, units = motion_units(mo.axis)
        v = 1.0 if mo.axis in LINEAR else math.degrees(1.0)
        txt = (f"range {mo.travel.range * r:.3f} {units['range']} (commanded "
               f"{mo.commanded_range * r:.3f})")
        if mo.velocity is not None:
            over = max(mo.velocity.overshoot_pct) if mo.velocity.overshoot_pct else 0.0
            txt += (f", peak {mo.velocity.max_speed * v:.3g} {units['velocity']}, "
                    f"{mo.velocity.max_accel * v:.3g} {units['acceleration']}, end "
                    f"overshoot {over:.2f} %")
        if math.isfinite(mo.cyclic_error_rms):
            txt += f", cyclic error {mo.cyclic_error_rms * 1e6:.2f} {units['cyclic_error']}"
        out.append((f"{mo.axis} move", txt))
    if e.latency is not None:
        lat = e.latency
        out.append(("loop latency", (f"p50 {lat.p50_s * 1e3:.3f} ms, p99 {lat.p99_s * 1e3:.3f}"
                    f" ms, p99.9 ~{lat.p999_s * 1e3:.3f} ms, max {lat.max_s * 1e3:.3f} ms; "
                    f"{lat.misses} misses in {lat.samples} samples")))
        wake = [realtime.get(k) for k in ("wakeup_p50_ns", "wakeup_p99_ns",
                                          "wakeup_max_ns")] if realtime else []
        if wake and all(isinstance(v, int | float) for v in wake):  # older runs: none
            p50, p99, mx = (float(v) for v in wake)
            out.append(("machine wake-up", (
                f"p50 {p50 * 1e-3:.0f} us, p99 {p99 * 1e-3:.0f} us, max {mx * 1e-6:.2f} ms over "
                f"{realtime.get('wakeup_sleeps')} sleeps of the source before sample 0 "
                f"({realtime.get('granted')}): the floor under the loop latency")))
    gaps = {k: c.seq_gaps for k, c in e.channels.items() if c.seq_gaps}
    n = sum(c.messages for c in e.channels.values())
    out.append(("messages", f"{n} on {len(e.channels)} channels; "
                + (", ".join(f"{k}: {g} seq gaps" for k, g in gaps.items()) if gaps
                   else "no seq gaps")))
    if e.calibration is not None:
        c = e.calibration
        txt = f"{c.get('name')} (from {c.get('from')})"
        if "residual_rms_v" in c:
            txt += ("; fit residual rms " + ", ".join(f"{v * 1e3:.2f}"
                                                      for v in c["residual_rms_v"]) + " mV")
        out.append(("calibration", txt))
    for f in e.faults:
        out.append(("fault", (f"{f.get('type')} from {f.get('node')} at "
                    f"{(int(f.get('stamp_ns', 0)) - e.segment.t0_ns) * 1e-9:.3f} s: "
                    f"{json.dumps(f.get('detail'))[:120]}")))
    return out


def _scaled(s: Spread, k: float) -> Spread:
    return Spread(s.mean * k, s.std * k, s.minimum * k, s.maximum * k, s.n)


def experiment_tables(report: Report) -> list[Any]:
    from rich.table import Table

    tables = []
    for e in report.measured.experiments:
        s = e.segment
        title = (f"{s.name}: {s.duration_s:.2f} s, {e.samples} samples"
                 + ("" if s.complete else ", incomplete (the recording ends inside it)"))
        t = Table(title=title, show_header=False, title_justify="left")
        t.add_column("what", style="bold")
        t.add_column("figures")
        for what, text in experiment_lines(e, report.measured.realtime):
            t.add_row(what, text)
        tables.append(t)
    return tables


def accounting_rich(report: Report) -> Any:
    """Messages per channel: published by their node, received by the logger, recorded."""
    from rich.table import Table

    t = Table(title="Messages per channel (published by its node, received by the logger, "
                    "in the file)", title_justify="left")
    for col in ("channel", "published", "received", "recorded", "lost", "seq gaps"):
        t.add_column(col, justify="left" if col == "channel" else "right")

    def cell(v: int | None) -> str:
        return "-" if v is None else str(v)

    for suffix, a in report.measured.accounts.items():
        topic = f"positioner/{report.rig}/{suffix}"
        gaps = report.measured.logger_stats.get(topic, {}).get("gaps")
        lost = a.lost
        t.add_row(suffix, cell(a.published), cell(a.received), str(a.recorded),
                  "-" if lost is None else f"[red]{lost}[/]" if lost else "0",
                  cell(gaps if isinstance(gaps, int) else None))
    return t


def _rows_table(title: str, rows: list[Row], notes: bool = False) -> Any:
    from rich.table import Table

    table = Table(title=title)
    for col in ("figure", "quantity", "paper", "measured", "unit", "source", "ok"):
        table.add_column(col, justify="right" if col == "measured" else "left")
    for r in rows:
        ok = {True: "[green]pass[/]", False: "[red]FAIL[/]", None: "[dim]-[/]"}[r.ok]
        if notes and r.note:
            ok = "[yellow]paper[/]"
        table.add_row(r.figure, r.quantity, r.paper, r.measured_text(), r.unit, r.source, ok)
    return table


def paper_rich(report: Report) -> Any:
    title = f"Paper vs measured: {report.path.name} (decoder {report.decoder}" + \
        (", truncated)" if report.truncated else ")")
    return _rows_table(title, report.rows)


def model_rich(report: Report) -> Any:
    from rich.console import Group
    from rich.text import Text

    notes = [Text(f"* {r.quantity}: {r.note}", style="yellow") for r in report.model_rows
             if r.note]
    return Group(_rows_table("Loop design of the model (eq. 13 on eq. 10; not a figure of "
                             "the recording)", report.model_rows, notes=True), *notes)


# -- files --------------------------------------------------------------------------------
def json_path(recording: str | os.PathLike[str]) -> Path:
    """``<dir>/<stem>.paper.json`` for ``<dir>/<stem>.mcap`` (and for ``<stem>.mcap.part``)."""
    p = Path(recording)
    name = p.name.removesuffix(".part")
    stem = name[:-len(".mcap")] if name.endswith(".mcap") else Path(name).stem
    return p.with_name(f"{stem}.paper.json")


def write_json(report: Report, path: str | os.PathLike[str] | None = None) -> Path:
    """Write ``report.to_json()`` atomically (temp file in the same directory, then rename).

    ``path`` is the recording (the JSON goes next to it as ``<stem>.paper.json``) or, if it
    ends in ``.json``, the output file itself; default: next to ``report.path``."""
    target = Path(path) if path is not None else report.path
    out = target if target.suffix == ".json" else json_path(target)
    text = json.dumps(report.to_json(), indent=2, sort_keys=False, allow_nan=False) + "\n"
    return write_text(out, text)


def summary_text(report: Report) -> str:
    """One plain line per paper row, e.g. ``PASS step  x 100 um step ...: overshoot = 20.4 %
    (paper about 20 %; 15-25 %) [estimate, step-x]``, after a header line; then the model's
    rows."""
    ok = {True: "PASS", False: "FAIL", None: "info"}
    head = (f"{report.path.name}: decoder {report.decoder}, experiments "
            f"{', '.join(report.experiments) or 'none'}"
            + (" (truncated)" if report.truncated else "")
            + f"; {sum(r.ok is True for r in report.rows)} pass, "
            f"{sum(r.ok is False for r in report.rows)} fail")
    lines = [head]
    for r in [*report.rows, *report.model_rows]:
        u = f" {r.unit}" if r.unit else ""
        where = f"{r.source}, {r.experiment}" if r.experiment else r.source
        mark = "note" if r.note else ok[r.ok]
        lines.append(f"{mark} {r.figure:<13} {r.quantity} = {r.measured_text()}{u} "
                     f"(paper {r.paper}; {r.criterion}) [{where}]")
    return "\n".join(lines)


__all__ = ["SCHEMA", "Report", "Row", "experiment_json", "fmt", "json_path", "jsonable",
           "num", "summary_text", "write_json"]
