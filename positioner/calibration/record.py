"""Calibration records: the decoder's parameters as a versioned document with provenance.

A record is JSON on the bus (``calibration`` channel, also served by a queryable) and in the
MCAP, and TOML on disk. Version 1 holds every field of ``sensing.params.DecoderParams``
plus where it came from. A record for another rig, of an unknown version or with a missing
or ill-typed field is refused with a one-line ValueError naming the field.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

from positioner import __version__
from positioner.sensing.params import DecoderParams, nominal_from_simulator
from positioner.stage.params import RigParams

RECORD_VERSION = 1
_FIELDS = {f.name: f for f in dataclasses.fields(DecoderParams) if f.name != "meta"}


def to_record(params: DecoderParams, rig: str, **provenance: Any) -> dict[str, Any]:
    values = {k: _plain(getattr(params, k)) for k in _FIELDS}
    return {"version": RECORD_VERSION, "rig": rig, "package_version": __version__,
            "provenance": dict(params.meta) | provenance, "params": values}


def from_record(record: dict[str, Any], rig: str | None = None,
                where: str = "calibration record") -> DecoderParams:
    if not isinstance(record, dict):
        raise ValueError(f"{where}: expected a table/object")
    if record.get("version") != RECORD_VERSION:
        raise ValueError(f"{where}: version {record.get('version')!r} is not supported "
                         f"(this is version {RECORD_VERSION})")
    if rig is not None and record.get("rig") != rig:
        raise ValueError(f"{where}: record is for rig {record.get('rig')!r}, not {rig!r}")
    values = record.get("params")
    if not isinstance(values, dict):
        raise ValueError(f"{where}: missing 'params' table")
    unknown = sorted(set(values) - set(_FIELDS))
    if unknown:
        raise ValueError(f"{where}: unknown key params.{unknown[0]}")
    kwargs: dict[str, Any] = {}
    for name, value in values.items():
        kwargs[name] = _typed(name, value, where)
    prov = record.get("provenance", {})
    try:
        params = DecoderParams(**kwargs, meta={k: str(v) for k, v in dict(prov).items()})
    except TypeError as e:
        raise ValueError(f"{where}: {e}") from None
    try:
        params.check()
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    return params


def load_record(path: str | Path, rig: str | None = None) -> DecoderParams:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"{path}: cannot read calibration record ({e.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML ({e})") from None
    return from_record(data, rig, where=str(path))


def nominal_record_params(rig_params: RigParams) -> DecoderParams:
    """The stand-in used until a fitted record exists: named 'nominal-simulator'."""
    return nominal_from_simulator(rig_params)


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, float | int | str):
        return v
    return str(v)


def _typed(name: str, value: Any, where: str) -> Any:
    f = _FIELDS[name]
    kind = str(f.type)
    if kind.startswith("tuple"):
        if not isinstance(value, list):
            raise ValueError(f"{where}: params.{name} must be an array")
        return tuple(tuple(float(x) for x in v) if isinstance(v, list) else _num(name, v, where)
                     for v in value)
    if kind == "str":
        if not isinstance(value, str):
            raise ValueError(f"{where}: params.{name} must be a string")
        return value
    return _num(name, value, where)


def _num(name: str, v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"{where}: params.{name} must be numbers, got {v!r:.30}")
    return v
