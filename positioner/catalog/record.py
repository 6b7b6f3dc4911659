"""A recording's figures as one MCAP metadata record (``metrics``), so that a catalog of runs
is rebuilt from the recordings' metadata alone.

The figures are the report's (``analysis.paper.report``, its JSON ``positioner.report/1``),
not measured again here: per experiment, the step responses, staircases, hold noise, moves
and loop latency, each a :class:`Metric` keyed ``experiment/axis/source/quantity`` with its
value and unit as text (``"19.94 %"``), readable by any MCAP tool. The run's headline
figures (what ``positioner runs`` shows in one line) are chosen from them once, here, and
stored beside them as ``run/<name>``:

- ``overshoot_pct``, ``rise_ms``, ``settling_ms``: the first step response of the estimate;
- ``noise_rms_um``: the first hold's estimate noise, the larger of x and y;
- ``cyclic_rms_um``: the largest cyclic decoding error of an x or y move outside a
  calibration scan (a scan runs on the record before its own fit). It is the estimate less
  the simulator's truth: truth (simulation only), absent on a real rig.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

from positioner.analysis.report import Report

SCHEMA = "positioner.metrics/1"
NAME = "metrics"  # the MCAP metadata record's name
RUN = "run"  # the prefix of the run-level keys
# headline -> unit, in the order ``positioner runs`` shows them
HEADLINE: dict[str, str] = {"overshoot_pct": "%", "rise_ms": "ms", "settling_ms": "ms",
                            "noise_rms_um": "um", "cyclic_rms_um": "um"}

Doc = Mapping[str, object]


@dataclass(frozen=True)
class Metric:
    """One figure of one experiment: ``source`` is where it was measured (``estimate``, or
    ``truth``/``platen``/``decoder_error``: truth, simulation only; ``loop`` for timing)."""

    experiment: str
    axis: str
    source: str
    quantity: str
    value: float
    unit: str

    @property
    def key(self) -> str:
        return f"{self.experiment}/{self.axis}/{self.source}/{self.quantity}"


@dataclass
class RunMetrics:
    """What the ``metrics`` record holds: the run's span, its calibration records in use,
    its headline figures (None: not measured) and every figure."""

    duration_s: float | None = None
    calibration: str = ""
    headline: dict[str, float | None] = field(
        default_factory=lambda: dict.fromkeys(HEADLINE))
    metrics: list[Metric] = field(default_factory=list)

    def to_record(self) -> dict[str, str]:
        out = {"schema": SCHEMA}
        if self.duration_s is not None:
            out[f"{RUN}/duration_s"] = _text(self.duration_s, "s")
        if self.calibration:
            out[f"{RUN}/calibration"] = self.calibration
        for name, v in self.headline.items():
            if v is not None:
                out[f"{RUN}/{name}"] = _text(v, HEADLINE[name])
        for m in self.metrics:
            out[m.key] = _text(m.value, m.unit)
        return out

    @classmethod
    def from_record(cls, record: Mapping[str, str]) -> RunMetrics:
        """The record back (ValueError naming the key where one does not parse)."""
        if record.get("schema") != SCHEMA:
            raise ValueError(f"metrics record: schema {record.get('schema')!r}, not {SCHEMA}")
        out = cls()
        for key, text in record.items():
            parts = key.split("/")
            if key == "schema":
                continue
            if len(parts) == 2 and parts[0] == RUN:
                if parts[1] == "calibration":
                    out.calibration = text
                elif parts[1] == "duration_s":
                    out.duration_s = _value(key, text)[0]
                elif parts[1] in HEADLINE:
                    out.headline[parts[1]] = _value(key, text)[0]
            elif len(parts) == 4:
                value, unit = _value(key, text)
                exp, axis, source, quantity = parts
                out.metrics.append(Metric(exp, axis, source, quantity, value, unit))
            else:
                raise ValueError(f"metrics record: key {key!r} is not experiment/axis/source/"
                                 "quantity")
        return out


def _text(value: float, unit: str) -> str:
    return f"{value!r} {unit}" if unit else repr(value)


def _value(key: str, text: str) -> tuple[float, str]:
    number, _, unit = text.partition(" ")
    try:
        return float(number), unit
    except ValueError:
        raise ValueError(f"metrics record: {key} = {text!r} is not a number") from None


# -- from the report -----------------------------------------------------------------------
def run_metrics(report: Report) -> RunMetrics:
    """The figures of a report (complete or truncated recording) as the record holds them."""
    doc = report.to_json()
    exps = [e for e in _list(doc.get("experiments")) if isinstance(e, dict)]
    out = RunMetrics(metrics=list(_metrics(exps)))
    spans = [(e["t0_ns"], e["t1_ns"]) for e in exps
             if isinstance(e.get("t0_ns"), int) and isinstance(e.get("t1_ns"), int)]
    if spans:
        out.duration_s = (max(b for _, b in spans) - min(a for a, _ in spans)) * 1e-9
    names: list[str] = []
    for e in exps:
        cal = e.get("calibration")
        name = cal.get("name") if isinstance(cal, dict) else None
        if isinstance(name, str) and name and (not names or names[-1] != name):
            names.append(name)
    out.calibration = " -> ".join(names)
    out.headline = headline(exps, out.metrics)
    return out


def _list(v: object) -> list[object]:
    return v if isinstance(v, list) else []


def _num(v: object) -> float | None:
    return float(v) if isinstance(v, int | float) and math.isfinite(v) else None


def _keys(exps: list[dict[str, object]]) -> Iterator[tuple[str, dict[str, object]]]:
    """Each experiment with its key: its name, ``#<index>`` added where a name repeats."""
    names = [str(e.get("name", "")) for e in exps]
    for e, name in zip(exps, names):
        yield (f"{name}#{e.get('index')}" if names.count(name) > 1 else name), e


def _metrics(exps: list[dict[str, object]]) -> Iterator[Metric]:
    for name, e in _keys(exps):
        yield from _experiment(name, e)


def _experiment(name: str, e: dict[str, object]) -> Iterator[Metric]:
    def put(axis: str, source: str, quantity: str, value: object, unit: str) -> Iterator[Metric]:
        v = _num(value)
        if v is not None:
            yield Metric(name, axis, source, quantity, v, unit)

    seen: dict[tuple[str, str], int] = {}
    for s in _list(e.get("steps")):
        if not isinstance(s, dict):
            continue
        axis, src, u = str(s["axis"]), str(s["source"]), str(s["unit"])
        n = seen[axis, src] = seen.get((axis, src), 0) + 1
        ax = axis if n == 1 else f"{axis}#{n}"  # a second step set (stair-psi's 0.01 deg)
        yield from put(ax, src, "step", s.get("size"), u)
        yield from put(ax, src, "rise_time_ms", s.get("rise_time_ms"), "ms")
        yield from put(ax, src, "overshoot_pct", s.get("overshoot_pct"), "%")
        yield from put(ax, src, "settling_time_ms", s.get("settling_time_ms"), "ms")
        yield from put(ax, src, "steady_state_error", s.get("steady_state_error"), u)
    for s in _list(e.get("staircases")):
        if isinstance(s, dict):
            yield from put(str(s["axis"]), "estimate", "sigma", s.get("sigma"), str(s["unit"]))
            yield from put(str(s["axis"]), "estimate", "distinguishable",
                           float(bool(s.get("distinguishable"))), "")
    noise = e.get("noise")
    for src, per in (noise.items() if isinstance(noise, dict) else ()):
        for axis, n in (per.items() if isinstance(per, dict) else ()):
            if isinstance(n, dict):
                yield from put(str(axis), str(src), "noise_rms", n.get("rms"), str(n["unit"]))
    for m in _list(e.get("motion")):
        if not isinstance(m, dict):
            continue
        axis, units = str(m["axis"]), m["units"]
        assert isinstance(units, dict)
        yield from put(axis, "estimate", "range", m.get("range"), str(units["range"]))
        yield from put(axis, "estimate", "peak_velocity", m.get("peak_velocity"),
                       str(units["velocity"]))
        if m.get("cyclic_samples"):
            yield from put(axis, "truth", "cyclic_error_rms", m.get("cyclic_error_rms"),
                           str(units["cyclic_error"]))
    lat = e.get("latency")
    if isinstance(lat, dict):
        yield from put("loop", "loop", "latency_p99_ms", lat.get("p99_ms"), "ms")
        yield from put("loop", "loop", "miss_rate", lat.get("miss_rate"), "")


def headline(exps: list[dict[str, object]], metrics: list[Metric]) -> dict[str, float | None]:
    """The run's headline figures (the module doc says which)."""
    out: dict[str, float | None] = dict.fromkeys(HEADLINE)
    by_key = {m.key: m for m in metrics}
    step = next((m for m in metrics
                 if m.quantity == "overshoot_pct" and m.source == "estimate"), None)
    if step is not None:
        base = f"{step.experiment}/{step.axis}/estimate/"
        for name, quantity in (("overshoot_pct", "overshoot_pct"),
                               ("rise_ms", "rise_time_ms"), ("settling_ms", "settling_time_ms")):
            got = by_key.get(base + quantity)
            out[name] = got.value if got is not None else None
    hold = next((m.experiment for m in metrics
                 if m.quantity == "noise_rms" and m.source == "estimate"), None)
    if hold is not None:
        xy = [m.value for m in metrics if m.experiment == hold and m.source == "estimate"
              and m.quantity == "noise_rms" and m.axis in ("x", "y") and m.unit == "um"]
        out["noise_rms_um"] = max(xy) if xy else None
    scans = {name for name, e in _keys(exps) if "calibration" in _list(e.get("figures"))}
    cyclic = [m.value for m in metrics if m.quantity == "cyclic_error_rms"
              and m.axis in ("x", "y") and m.unit == "um" and m.experiment not in scans]
    out["cyclic_rms_um"] = max(cyclic) if cyclic else None
    return out


__all__ = ["HEADLINE", "NAME", "SCHEMA", "Metric", "RunMetrics", "headline", "run_metrics"]
