"""The report of a recording on a terminal (rich tables: each experiment, each channel's
messages, the paper table, the model's loop design) and as plain lines."""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING

from .bookkeeping import CalibrationInUse
from .measure import MeasuredExperiment
from .reading import Doc, stamp_of
from .steps import Spread
from .units import motion_units, speed_scale, unit

if TYPE_CHECKING:
    from rich.console import Group
    from rich.table import Table

    from .report import Report, Row


def _pm(value: float, s: Spread, digits: int = 1) -> str:
    if not math.isfinite(value):
        return "n/a"
    text = f"{value:.{digits}f}"
    if s.n > 1 and math.isfinite(s.std):
        text += f" ± {s.std:.{digits}f}"
    return text


def _response_lines(e: MeasuredExperiment) -> list[tuple[str, str]]:
    """The steps, staircases, hold noise and moves of an experiment."""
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
        v = speed_scale(mo.axis)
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
    return out


def _latency_lines(e: MeasuredExperiment, realtime: Doc | None) -> list[tuple[str, str]]:
    """The loop's latency, and the machine's wake-up beside it (a realtime run's)."""
    if e.latency is None:
        return []
    lat = e.latency
    out = [("loop latency", (f"p50 {lat.p50_s * 1e3:.3f} ms, p99 {lat.p99_s * 1e3:.3f}"
            f" ms, p99.9 ~{lat.p999_s * 1e3:.3f} ms, max {lat.max_s * 1e3:.3f} ms; "
            f"{lat.misses} misses in {lat.samples} samples"))]
    if realtime:
        wake = [realtime.get(k) for k in ("wakeup_p50_ns", "wakeup_p99_ns", "wakeup_max_ns")]
        ns = [float(v) for v in wake if isinstance(v, int | float)]
        if len(ns) == len(wake):  # older runs: none
            p50, p99, mx = ns
            out.append(("machine wake-up", (
                f"p50 {p50 * 1e-3:.0f} us, p99 {p99 * 1e-3:.0f} us, max {mx * 1e-6:.2f} ms over "
                f"{realtime.get('wakeup_sleeps')} sleeps of the source before sample 0 "
                f"({realtime.get('granted')}): the floor under the loop latency")))
    return out


def _calibration_line(c: CalibrationInUse) -> tuple[str, str]:
    txt = f"{c.get('name')} (from {c.get('from')})"
    if "residual_rms_v" in c:
        txt += ("; fit residual rms " + ", ".join(f"{v * 1e3:.2f}" for v in c["residual_rms_v"])
                + " mV")
    return "calibration", txt


def experiment_lines(e: MeasuredExperiment, realtime: Doc | None = None
                     ) -> list[tuple[str, str]]:
    """(what, figures) lines describing an experiment; ``realtime``: the run's source's
    ``realtime`` event detail, whose wake-up figures go beside the loop latency."""
    out = _response_lines(e) + _latency_lines(e, realtime)
    gaps = {k: c.seq_gaps for k, c in e.channels.items() if c.seq_gaps}
    n = sum(c.messages for c in e.channels.values())
    out.append(("messages", f"{n} on {len(e.channels)} channels; "
                + (", ".join(f"{k}: {g} seq gaps" for k, g in gaps.items()) if gaps
                   else "no seq gaps")))
    if e.calibration is not None:
        out.append(_calibration_line(e.calibration))
    for f in e.faults:
        out.append(("fault", (f"{f.get('type')} from {f.get('node')} at "
                    f"{(stamp_of(f) - e.segment.t0_ns) * 1e-9:.3f} s: "
                    f"{json.dumps(f.get('detail'))[:120]}")))
    return out


def _scaled(s: Spread, k: float) -> Spread:
    return Spread(s.mean * k, s.std * k, s.minimum * k, s.maximum * k, s.n)


def experiment_tables(report: Report) -> list[Table]:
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


def accounting_rich(report: Report) -> Table:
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


def _rows_table(title: str, rows: list[Row], notes: bool = False) -> Table:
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


def paper_rich(report: Report) -> Table:
    title = f"Paper vs measured: {report.path.name} (decoder {report.decoder}" + \
        (", truncated)" if report.truncated else ")")
    return _rows_table(title, report.rows)


def model_rich(report: Report) -> Group:
    from rich.console import Group
    from rich.text import Text

    notes = [Text(f"* {r.quantity}: {r.note}", style="yellow") for r in report.model_rows
             if r.note]
    return Group(_rows_table("Loop design of the model (eq. 13 on eq. 10; not a figure of "
                             "the recording)", report.model_rows, notes=True), *notes)


def renderables(report: Report) -> Group:
    """The experiments, each channel's messages, the paper table, the model's loop design."""
    from rich.console import Group

    return Group(*experiment_tables(report), accounting_rich(report), paper_rich(report),
                 model_rich(report))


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


__all__ = ["accounting_rich", "experiment_lines", "experiment_tables", "model_rich",
           "paper_rich", "renderables", "summary_text"]
