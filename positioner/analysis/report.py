"""The report of one recording: its model, its JSON (schema ``positioner.report/1``,
documented in docs/report-schema.md) and the file it is written to; ``render`` shows it on a
terminal and as plain lines.

A report holds what every experiment of the recording shows (``measure.MeasuredExperiment``),
the paper-vs-measured rows (one view of those measurements, ``criteria``), and the
loop-design figures of the model, once (they are not figures of the recording).
"""

from __future__ import annotations

import json
import math
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from positioner.atomic import write_bytes, write_text

from .measure import Measured, MeasuredExperiment
from .responses import Motion, Staircase, StepSet
from .steps import Spread
from .units import motion_units, num, speed_scale, unit

if TYPE_CHECKING:
    from rich.console import Group

SCHEMA = "positioner.report/1"
# a JSON object of the report as it is built (numpy values and NaN in it: ``jsonable`` makes
# it JSON)
Json = dict[str, object]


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
    detail: Json = field(default_factory=dict)
    note: str = ""  # e.g. why a model figure cannot meet the paper's

    def measured_text(self) -> str:
        if self.text:
            return self.text
        if self.measured is None:
            return "n/a"
        return fmt(self.measured)

    def to_json(self) -> Json:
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


def jsonable(obj: object) -> object:
    """``obj`` as JSON takes it: numpy arrays and scalars as lists and numbers, NaN and
    infinities as None."""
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


def _spread(s: Spread, scale: float = 1.0) -> Json:
    return {"mean": s.mean * scale, "std": s.std * scale, "min": s.minimum * scale,
            "max": s.maximum * scale, "n": s.n}


def steps_json(s: StepSet) -> Json:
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


def staircase_json(s: Staircase) -> Json:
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


def motion_json(m: Motion) -> Json:
    r, units = motion_units(m.axis)
    v = speed_scale(m.axis)
    out: Json = {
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


def experiment_json(e: MeasuredExperiment) -> Json:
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
    # chunks salvaged in part (``Recording.damage``): what each kept and lost, per topic
    damage: list[Json] | None = None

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

    def to_json(self) -> Json:
        m = self.measured
        doc: Json = {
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
            # keys of the schema (docs/report-schema.md), not event kinds: the source's
            # run_end event and its realtime event's detail, as they came
            "run_end": m.run_end,
            "realtime": m.realtime,
            "accounting": {k: {"published": a.published, "received": a.received,
                               "recorded": a.recorded, "lost": a.lost}
                           for k, a in m.accounts.items()},
            "rows": [r.to_json() for r in self.rows],
            "model": [r.to_json() for r in self.model_rows],
            "passed": sum(r.ok is True for r in self.rows),
            "failed": sum(r.ok is False for r in self.rows),
        }
        if self.damage:  # only a damaged recording has the key (docs/report-schema.md)
            doc["damage"] = self.damage
        return {k: jsonable(v) for k, v in doc.items()}

    def render(self) -> Group:
        """Rich renderables: the experiments, the paper table, the model's loop design."""
        from .render import renderables

        return renderables(self)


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



def save_report(rep: Report, path: Path) -> None:
    """Leave a report for the process that started this one (a launched run's logger for
    its launcher, in the launcher's own scratch directory, mode 0700): pickled, written
    atomically."""
    write_bytes(path, pickle.dumps(rep, protocol=pickle.HIGHEST_PROTOCOL))


def load_report(path: Path, recording: Path) -> Report | None:
    """The report ``save_report`` left in ``path`` (a file of this run's own scratch
    directory) if it is of ``recording``; None when there is none, or it is of another."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    rep = pickle.loads(data)  # written by this run's own logger, in a mode 0700 directory
    return rep if isinstance(rep, Report) and Path(rep.path) == recording else None


__all__ = ["SCHEMA", "Json", "Report", "Row", "experiment_json", "fmt", "json_path",
           "jsonable", "load_report", "save_report", "write_json"]
