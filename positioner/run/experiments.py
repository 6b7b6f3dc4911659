"""Experiment definitions: the runs of Section V of Yu & Kim (2010), shipped as TOML.

A file names one experiment (reference profiles per axis, a duration, the paper figure it
reproduces) or a suite (a list of experiment names). Edge units live in the key names
(``amplitude_um``, ``psi_deg``, ``speed_mm_s``, ``accel_m_s2``, ``at_s``); everything is
converted to SI here. Anything a user can get wrong is refused with a one-line
:class:`ExperimentError` naming the file, the key and what is allowed.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from positioner.control.trajectory import (
    Hold,
    Profile,
    Scan,
    Staircase,
    Step,
    Trajectory,
    Trapezoid,
)
from positioner.datasets.segments import CALIBRATION_FIGURE
from positioner.stage.limits import AXES, MAX_ACCEL_M_S2, MAX_SPEED_M_S, TRAVEL_M, TRAVEL_RAD

FIGURES = ("step", "noise", "resolution", "psi_staircase", "rotation", "travel", "velocity",
           CALIBRATION_FIGURE)
CALIBRATION_SCAN = "calibration-scan"  # the shipped scan a suite calibrates with first
MAX_DURATION_S = 3600.0  # assumed: one hour bounds any single run
_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
_REL_TOL = 1e-9  # float rounding allowance when a reference sits exactly on a limit
_LINEAR = ("x", "y", "z")

# unit suffix -> SI factor, per quantity and axis kind (linear, angular)
_UNITS: dict[str, tuple[dict[str, float], dict[str, float]]] = {
    "pos": ({"um": 1e-6, "mm": 1e-3}, {"deg": math.pi / 180, "mrad": 1e-3, "urad": 1e-6}),
    "speed": ({"mm_s": 1e-3, "m_s": 1.0}, {"deg_s": math.pi / 180}),
    "accel": ({"mm_s2": 1e-3, "m_s2": 1.0}, {"deg_s2": math.pi / 180}),
}
# kind -> field -> (quantity: pos|speed|accel|time|count|bool, required)
_KINDS: dict[str, dict[str, tuple[str, bool]]] = {
    "hold": {"value": ("pos", True)},
    "step": {"amplitude": ("pos", True), "at_s": ("time", True)},
    "staircase": {
        "size": ("pos", True),
        "count": ("count", True),
        "dwell_s": ("duration", True),
        "at_s": ("time", True),
        "back_down": ("bool", False),
    },
    "scan": {
        "from": ("pos", True),
        "to": ("pos", True),
        "speed": ("speed", True),
        "accel": ("accel", True),
        "at_s": ("time", True),
    },
    "trapezoid": {
        "distance": ("pos", True),
        "speed": ("speed", True),
        "accel": ("accel", True),
        "at_s": ("time", True),
        "return_dwell_s": ("time", False),
    },
}


class ExperimentError(ValueError):
    """A refused experiment file or name; the message is one line."""


@dataclass(frozen=True)
class Experiment:
    """One run: ``start`` pose (6, SI, order x y z theta phi psi) plus per-axis profiles."""

    name: str
    description: str
    paper_ref: str
    duration_s: float
    start: tuple[float, ...]
    profiles: Mapping[str, tuple[Profile, ...]]
    figures: tuple[str, ...]
    source: str = ""

    def trajectory(self) -> Trajectory:
        """The reference this experiment commands."""
        return Trajectory(np.array(self.start), self.profiles)


@dataclass(frozen=True)
class Suite:
    """A named list of experiments, run in order."""

    name: str
    description: str
    experiments: tuple[str, ...]
    source: str = ""
    # begin with the calibration scan when the run has no calibration record (the paper's
    # rig was calibrated before its experiments)
    calibrate_first: bool = False

    def load(self) -> list[Experiment]:
        """Every member experiment, loaded and validated."""
        directory = Path(self.source).parent
        return [_as_experiment(_load_any(_resolve(n, directory))) for n in self.experiments]


def _shipped_dir() -> Path:
    return Path(str(resources.files("positioner.run") / "experiments"))


def list_experiments() -> list[str]:
    """Names of the shipped experiments and suites."""
    return sorted(p.stem for p in _shipped_dir().glob("*.toml"))


def load_experiment(
    name_or_path: str | os.PathLike[str], duration_s: float | None = None
) -> Experiment | Suite:
    """Load a shipped experiment or suite by name, or any TOML file by path.

    ``duration_s`` overrides the file's duration (validated like the file's own value).
    """
    path = _resolve(name_or_path, _shipped_dir())
    loaded = _load_any(path, duration_s)
    if isinstance(loaded, Suite) and duration_s is not None:
        raise ExperimentError(
            f"{path}: duration_s override applies to one experiment, not to suite {loaded.name!r}"
        )
    return loaded


def _resolve(name_or_path: str | os.PathLike[str], directory: Path) -> Path:
    text = os.fspath(name_or_path)
    if text.endswith(".toml") or os.sep in text:
        path = Path(text)
        if not path.is_file():
            raise ExperimentError(f"{path}: no such experiment file")
        return path
    path = directory / f"{text}.toml"
    if not path.is_file():
        names = {*list_experiments(), *(p.stem for p in directory.glob("*.toml"))}
        known = ", ".join(sorted(names))
        raise ExperimentError(f"unknown experiment {text!r}; known: {known}")
    return path


def _as_experiment(loaded: Experiment | Suite) -> Experiment:
    if isinstance(loaded, Suite):
        raise ExperimentError(f"{loaded.source}: a suite cannot contain suite {loaded.name!r}")
    return loaded


def _load_any(path: Path, duration_s: float | None = None) -> Experiment | Suite:
    try:
        with path.open("rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ExperimentError(f"{path}: not valid TOML: {exc}".replace("\n", " ")) from None
    err = _Errors(str(path))
    # the name defaults to the file's stem; any other is fine if it can name a recording file
    name = doc.get("name", path.stem)
    err.check(isinstance(name, str) and _NAME_RE.match(name), "name",
              "must be 1-64 letters, digits, '_', '.' or '-' (it names the recording)")
    if "suite" in doc:
        err.unknown(doc, {"name", "description", "suite", "calibrate_first"}, "")
        members = doc["suite"]
        ok = isinstance(members, list) and members and all(isinstance(m, str) for m in members)
        err.check(bool(ok), "suite", "must be a non-empty list of experiment names")
        first = doc.get("calibrate_first", False)
        err.check(isinstance(first, bool), "calibrate_first", f"must be true or false, got "
                  f"{first!r}")
        suite = Suite(name, _text(doc, "description", err), tuple(members), str(path),
                      bool(first))
        for member in suite.experiments:
            _as_experiment(_load_any(_resolve(member, path.parent)))
        return suite
    allowed = {"name", "description", "paper_ref", "figures", "duration_s", "start", *AXES}
    err.unknown(doc, allowed, "")
    figures = doc.get("figures", [])
    err.check(
        isinstance(figures, list) and all(f in FIGURES for f in figures),
        "figures",
        f"must be a list drawn from {list(FIGURES)}",
    )
    if duration_s is None:
        err.check("duration_s" in doc, "duration_s", "missing; give the run length in s")
        duration_s = doc["duration_s"]
    duration = err.number(duration_s, "duration_s", 0.0, MAX_DURATION_S, open_low=True)
    start = _start(doc.get("start", {}), err)
    profiles: dict[str, tuple[Profile, ...]] = {}
    for axis in AXES:
        if axis in doc:
            tables = doc[axis]
            err.check(
                isinstance(tables, list) and all(isinstance(t, dict) for t in tables),
                axis,
                f"must be an array of tables ([[{axis}]])",
            )
            profiles[axis] = tuple(
                p for i, t in enumerate(tables) for p in _profile(t, axis, f"{axis}[{i}]", err)
            )
    exp = Experiment(
        name=name,
        description=_text(doc, "description", err),
        paper_ref=_text(doc, "paper_ref", err),
        duration_s=duration,
        start=start,
        profiles=profiles,
        figures=tuple(figures),
        source=str(path),
    )
    _check_reachable(exp, err)
    return exp


class _Errors:
    """Builds the one-line messages, all prefixed with the file."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, message: str) -> None:
        where = f"{self.source}: {key}: " if key else f"{self.source}: "
        raise ExperimentError(where + message)

    def check(self, ok: object, key: str, message: str) -> None:
        if not ok:
            self.fail(key, message)

    def unknown(self, table: Mapping[str, Any], allowed: set[str], prefix: str) -> None:
        for key in table:
            if key not in allowed:
                self.fail(prefix + key, f"unknown key; allowed: {', '.join(sorted(allowed))}")

    def number(
        self, value: Any, key: str, low: float, high: float, open_low: bool = False
    ) -> float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        ok = ok and math.isfinite(value) and (low < value if open_low else low <= value)
        if not (ok and value <= high):
            bracket = "(" if open_low else "["
            self.fail(key, f"must be a number in {bracket}{low:g}, {high:g}], got {value!r}")
        return float(value)


def _text(doc: Mapping[str, Any], key: str, err: _Errors) -> str:
    value = doc.get(key, "")
    err.check(isinstance(value, str), key, f"must be a string, got {value!r}")
    return str(value)


def _units(quantity: str, axis: str) -> dict[str, float]:
    return _UNITS[quantity][0 if axis in _LINEAR else 1]


def _quantity_key(
    table: Mapping[str, Any], base: str, quantity: str, axis: str, prefix: str, err: _Errors
) -> tuple[str, float] | None:
    """(key, SI value) of the one ``base_<unit>`` key present, or None."""
    units = _units(quantity, axis)
    found = [f"{base}_{u}" for u in units if f"{base}_{u}" in table]
    err.check(len(found) <= 1, prefix + found[0] if found else prefix, f"give only one of {found}")
    if not found:
        return None
    key = found[0]
    raw = err.number(table[key], prefix + key, -math.inf, math.inf)
    return key, raw * units[key[len(base) + 1 :]]


def _start(table: Any, err: _Errors) -> tuple[float, ...]:
    err.check(isinstance(table, dict), "start", "must be a table ([start])")
    allowed = {f"{ax}_{u}" for ax in AXES for u in _units("pos", ax)}
    err.unknown(table, allowed, "start.")
    pose = []
    for axis in AXES:
        got = _quantity_key(table, axis, "pos", axis, "start.", err)
        pose.append(got[1] if got else 0.0)
    return tuple(pose)


_BUILDERS: dict[str, Callable[[dict[str, Any]], Profile]] = {
    "hold": lambda f: Hold(f["value"]),
    "step": lambda f: Step(f["amplitude"], f["at_s"]),
    "staircase": lambda f: Staircase(
        f["size"], f["count"], f["dwell_s"], f["at_s"], f.get("back_down", False)
    ),
    "scan": lambda f: Scan(f["from"], f["to"], f["speed"], f["accel"], f["at_s"]),
    "trapezoid": lambda f: Trapezoid(
        f["distance"], f["speed"], f["accel"], f["at_s"], f.get("return_dwell_s")
    ),
}


def _profile(table: dict[str, Any], axis: str, prefix: str, err: _Errors
             ) -> tuple[Profile, ...]:
    """The profile of one ``[[axis]]`` entry, ``repeat`` times, ``period_s`` apart (each copy
    adds to the others, as every profile of an axis does)."""
    kind = table.get("kind")
    err.check(isinstance(kind, str) and kind in _KINDS, prefix + ".kind",
              f"must be one of {list(_KINDS)}, got {kind!r}")
    repeat, period = table.get("repeat", 1), table.get("period_s")
    if "repeat" in table or "period_s" in table:
        err.check(kind != "hold", prefix + ".repeat", "a hold has no start time to repeat")
        ok = isinstance(repeat, int) and not isinstance(repeat, bool) and 1 <= repeat <= 1000
        err.check(ok, prefix + ".repeat", f"must be an integer in [1, 1000], got {repeat!r}")
        err.check(period is not None or repeat == 1, prefix + ".period_s",
                  "missing; required with repeat > 1 (the time between the copies' starts)")
        if period is not None:
            period = err.number(period, prefix + ".period_s", 0.0, MAX_DURATION_S,
                                open_low=True)
    one = _one_profile({k: v for k, v in table.items() if k not in ("repeat", "period_s")},
                       axis, prefix, err)
    if repeat == 1:
        return (one,)
    # to the ns, as if each start were written out: 0.2 + 3 * 0.8 is 2.6000000000000005
    return tuple(replace(one, t0=round(one.t0 + k * float(period), 9))  # type: ignore
                 for k in range(int(repeat)))


def _one_profile(table: dict[str, Any], axis: str, prefix: str, err: _Errors) -> Profile:
    kind = table.get("kind")
    fields = _KINDS[str(kind)]
    allowed = {"kind", "repeat", "period_s"}
    for base, (quantity, _) in fields.items():
        if quantity in _UNITS:
            allowed |= {f"{base}_{u}" for u in _units(quantity, axis)}
        else:
            allowed.add(base)
    err.unknown(table, allowed, prefix + ".")
    values: dict[str, Any] = {}
    for base, (quantity, required) in fields.items():
        key, value = _field(table, base, quantity, axis, prefix + ".", err)
        if value is None:
            err.check(not required, prefix + "." + key, f"missing; required for kind {kind!r}")
            continue
        values[base] = value
    try:
        return _BUILDERS[str(kind)](values)
    except ValueError as exc:
        err.fail(prefix, str(exc))
        raise  # unreachable: fail raises


def _field(
    table: Mapping[str, Any], base: str, quantity: str, axis: str, prefix: str, err: _Errors
) -> tuple[str, Any]:
    """(key for messages, converted value or None when absent)."""
    if quantity in _UNITS:
        got = _quantity_key(table, base, quantity, axis, prefix, err)
        if got is None:
            return "|".join(f"{base}_{u}" for u in _units(quantity, axis)), None
        key, value = got
        if quantity != "pos":
            err.check(value > 0, prefix + key, f"must be > 0, got {table[key]!r}")
            limit = MAX_SPEED_M_S if quantity == "speed" else MAX_ACCEL_M_S2
            if axis in _LINEAR and value > limit * (1 + _REL_TOL):
                si = "m/s" if quantity == "speed" else "m/s^2"
                err.fail(prefix + key, f"{value:g} {si} is beyond the stage's {limit:g} {si}")
        return key, value
    if base not in table:
        return base, None
    value = table[base]
    if quantity == "bool":
        err.check(isinstance(value, bool), prefix + base, f"must be true or false, got {value!r}")
    elif quantity == "count":
        ok = isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= 1000
        err.check(ok, prefix + base, f"must be an integer in [1, 1000], got {value!r}")
    else:
        positive = quantity == "duration"
        value = err.number(value, prefix + base, 0.0, MAX_DURATION_S, open_low=positive)
    return base, value


def _check_reachable(exp: Experiment, err: _Errors) -> None:
    """Refuse a reference that leaves the travel or exceeds speed/acceleration limits."""
    ext = exp.trajectory().extrema(t_end=exp.duration_s)
    for i, axis in enumerate(AXES):
        linear = axis in _LINEAR
        low, high = TRAVEL_M[axis] if linear else TRAVEL_RAD[axis]
        scale, unit = (1e3, "mm") if linear else (180 / math.pi, "deg")
        slack = _REL_TOL * (high - low)
        for value in (ext.pos_min[i], ext.pos_max[i]):
            if not low - slack <= value <= high + slack:
                err.fail(
                    axis,
                    f"reference reaches {axis} = {value * scale:.6g} {unit}, outside the travel "
                    f"[{low * scale:g}, {high * scale:g}] {unit}",
                )
        if linear and ext.speed_max[i] > MAX_SPEED_M_S * (1 + _REL_TOL):
            err.fail(
                axis, f"reference speed {ext.speed_max[i]:g} m/s exceeds {MAX_SPEED_M_S:g} m/s"
            )
        if linear and ext.accel_max[i] > MAX_ACCEL_M_S2 * (1 + _REL_TOL):
            err.fail(
                axis, f"reference accel {ext.accel_max[i]:g} m/s^2 exceeds {MAX_ACCEL_M_S2:g} m/s^2"
            )
