"""An experiment file's reference: its ``[start]`` pose and its ``[[axis]]`` profile tables,
read from edge units (``amplitude_um``, ``psi_deg``, ``speed_mm_s``, ``accel_m_s2``, ``at_s``)
into SI profiles of ``control.trajectory``, and checked against the stage's travel, speed and
acceleration (``stage.limits``). Also the one-line refusal of an experiment file
(:class:`ExperimentError`, :class:`FileErrors`), which ``experiments.py`` uses for the file's
top-level keys.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import NoReturn

from positioner.control.trajectory import (
    Hold,
    Profile,
    Scan,
    Staircase,
    Step,
    Trajectory,
    Trapezoid,
)
from positioner.run import checks
from positioner.stage.limits import AXES, MAX_ACCEL_M_S2, MAX_SPEED_M_S, TRAVEL_M, TRAVEL_RAD

__all__ = ["ExperimentError", "FileErrors", "check_reachable", "profiles", "start"]

_REL_TOL = 1e-9  # float rounding allowance when a reference sits exactly on a limit
_LINEAR = ("x", "y", "z")
MAX_REPEAT = 1000  # assumed: a count or repeat beyond this is a typing slip, not a run

# unit suffix -> SI factor, per quantity and axis kind (linear, angular)
_UNITS: dict[str, tuple[dict[str, float], dict[str, float]]] = {
    "pos": ({"um": 1e-6, "mm": 1e-3}, {"deg": math.pi / 180, "mrad": 1e-3, "urad": 1e-6}),
    "speed": ({"mm_s": 1e-3, "m_s": 1.0}, {"deg_s": math.pi / 180}),
    "accel": ({"mm_s2": 1e-3, "m_s2": 1.0}, {"deg_s2": math.pi / 180}),
}
# kind -> field -> (quantity: pos|speed|accel|time|duration|count|bool, required)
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

# a profile's fields in SI (a count is an int, back_down a bool)
Fields = dict[str, float]

_BUILDERS: dict[str, Callable[[Fields], Profile]] = {
    "hold": lambda f: Hold(f["value"]),
    "step": lambda f: Step(f["amplitude"], f["at_s"]),
    "staircase": lambda f: Staircase(
        f["size"], int(f["count"]), f["dwell_s"], f["at_s"], bool(f.get("back_down", False))
    ),
    "scan": lambda f: Scan(f["from"], f["to"], f["speed"], f["accel"], f["at_s"]),
    "trapezoid": lambda f: Trapezoid(
        f["distance"], f["speed"], f["accel"], f["at_s"], f.get("return_dwell_s")
    ),
}


class ExperimentError(ValueError):
    """A refused experiment file or name; the message is one line."""


class FileErrors:
    """Builds the one-line messages, all prefixed with the file; the value checks are those
    of ``checks.py``, worded as an experiment file's have always been."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, message: str) -> NoReturn:
        where = f"{self.source}: {key}: " if key else f"{self.source}: "
        raise ExperimentError(where + message)

    def check(self, ok: object, key: str, message: str) -> None:
        if not ok:
            self.fail(key, message)

    def unknown(self, table: Mapping[str, object], allowed: set[str], prefix: str) -> None:
        for key in table:
            if key not in allowed:
                self.fail(prefix + key, f"unknown key; allowed: {', '.join(sorted(allowed))}")

    def number(
        self, value: object, key: str, low: float, high: float, open_low: bool = False
    ) -> float:
        try:
            return checks.number(low, high, open_low=open_low)(value)
        except checks.Bad:
            bracket = "(" if open_low else "["
            self.fail(key, f"must be a number in {bracket}{low:g}, {high:g}], got {value!r}")

    def integer(self, value: object, key: str, low: int, high: int) -> int:
        try:
            return checks.integer(low, high)(value)
        except checks.Bad:
            self.fail(key, f"must be an integer in [{low}, {high}], got {value!r}")

    def flag(self, value: object, key: str) -> bool:
        try:
            return checks.flag(value)
        except checks.Bad:
            self.fail(key, f"must be true or false, got {value!r}")


def _units(quantity: str, axis: str) -> dict[str, float]:
    return _UNITS[quantity][0 if axis in _LINEAR else 1]


def _quantity_key(
    table: Mapping[str, object], base: str, quantity: str, axis: str, prefix: str,
    err: FileErrors,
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


def start(table: object, err: FileErrors) -> tuple[float, ...]:
    """The ``[start]`` pose (x y z theta phi psi, SI); an axis left out starts at 0."""
    if not isinstance(table, dict):
        err.fail("start", "must be a table ([start])")
    allowed = {f"{ax}_{u}" for ax in AXES for u in _units("pos", ax)}
    err.unknown(table, allowed, "start.")
    pose = []
    for axis in AXES:
        got = _quantity_key(table, axis, "pos", axis, "start.", err)
        pose.append(got[1] if got else 0.0)
    return tuple(pose)


def profiles(tables: object, axis: str, err: FileErrors) -> tuple[Profile, ...]:
    """The profiles of an ``[[axis]]`` array of tables, in order."""
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        err.fail(axis, f"must be an array of tables ([[{axis}]])")
    return tuple(p for i, t in enumerate(tables) for p in _profile(t, axis, f"{axis}[{i}]", err))


def _profile(table: Mapping[str, object], axis: str, prefix: str, err: FileErrors
             ) -> tuple[Profile, ...]:
    """The profile of one ``[[axis]]`` entry, ``repeat`` times, ``period_s`` apart (each copy
    adds to the others, as every profile of an axis does)."""
    kind = table.get("kind")
    if not isinstance(kind, str) or kind not in _KINDS:
        err.fail(prefix + ".kind", f"must be one of {list(_KINDS)}, got {kind!r}")
    repeat, period = 1, None
    if "repeat" in table or "period_s" in table:
        err.check(kind != "hold", prefix + ".repeat", "a hold has no start time to repeat")
        repeat = err.integer(table.get("repeat", 1), prefix + ".repeat", 1, MAX_REPEAT)
        err.check("period_s" in table or repeat == 1, prefix + ".period_s",
                  "missing; required with repeat > 1 (the time between the copies' starts)")
        if "period_s" in table:
            period = err.number(table["period_s"], prefix + ".period_s", 0.0,
                                checks.MAX_DURATION_S, open_low=True)
    one = _one_profile({k: v for k, v in table.items() if k not in ("repeat", "period_s")},
                       kind, axis, prefix, err)
    if repeat == 1 or period is None or not isinstance(one, Step | Staircase | Scan | Trapezoid):
        return (one,)  # (a hold has no start time: its repeat is refused above)
    # to the ns, as if each start were written out: 0.2 + 3 * 0.8 is 2.6000000000000005
    return tuple(replace(one, t0=round(one.t0 + k * period, 9)) for k in range(repeat))


def _one_profile(table: Mapping[str, object], kind: str, axis: str, prefix: str,
                 err: FileErrors) -> Profile:
    fields = _KINDS[kind]
    allowed = {"kind", "repeat", "period_s"}
    for base, (quantity, _) in fields.items():
        if quantity in _UNITS:
            allowed |= {f"{base}_{u}" for u in _units(quantity, axis)}
        else:
            allowed.add(base)
    err.unknown(table, allowed, prefix + ".")
    values: Fields = {}
    for base, (quantity, required) in fields.items():
        key, value = _field(table, base, quantity, axis, prefix + ".", err)
        if value is None:
            err.check(not required, prefix + "." + key, f"missing; required for kind {kind!r}")
            continue
        values[base] = value
    try:
        return _BUILDERS[kind](values)
    except ValueError as exc:
        err.fail(prefix, str(exc))


def _field(
    table: Mapping[str, object], base: str, quantity: str, axis: str, prefix: str,
    err: FileErrors,
) -> tuple[str, float | None]:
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
    raw = table[base]
    if quantity == "bool":
        return base, err.flag(raw, prefix + base)
    if quantity == "count":
        return base, err.integer(raw, prefix + base, 1, MAX_REPEAT)
    positive = quantity == "duration"
    return base, err.number(raw, prefix + base, 0.0, checks.MAX_DURATION_S, open_low=positive)


def check_reachable(trajectory: Trajectory, duration_s: float, err: FileErrors) -> None:
    """Refuse a reference that leaves the travel or exceeds speed/acceleration limits."""
    ext = trajectory.extrema(t_end=duration_s)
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
