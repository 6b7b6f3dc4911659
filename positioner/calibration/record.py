"""Calibration records: the decoders' parameters as a versioned document with provenance.

A record is TOML on disk (``calibrations/<rig>-<UTC time>.toml``) and JSON on the bus
(``calibration`` channel, also served by a queryable) and in the MCAP. Version 2 holds, per
decoder, every field of ``sensing.params.DecoderParams`` (``models.quadrature``: the rich
model; ``models.paper``: the paper's eqs. 2-7 on the measured geometry), the fit report with
each value's standard uncertainty and the residuals, and where the record came from (file,
time range, sha256 of the data, package version). Version 1 (one ``params`` table for both
decoders) is still read.

Anything that cannot be decoded with is refused with a one-line ``ValueError`` naming the
file or source and the field: another rig's record, an unknown version, a missing, unknown
or ill-typed key.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from positioner import __version__
from positioner.sensing.params import DATASHEET, DecoderParams, datasheet
from positioner.stage.params import RigParams

# A TOML/JSON table as read: its values are of any type until a reader checks them (the fit
# report and the provenance are read as they are, by key).
TomlTable = dict[str, Any]
RECORD_VERSION = 2
READABLE_VERSIONS = (1, 2)
MODELS = ("quadrature", "paper")  # one parameter set per decoder (control.settings.DECODER_NAMES)
_FIELDS = {f.name: f for f in dataclasses.fields(DecoderParams) if f.name != "meta"}
# what a field of DecoderParams holds: a name, a number, numbers, integers or (x, y) pairs
FieldValue = str | float | tuple[float, ...] | tuple[int, ...] | tuple[tuple[float, ...], ...]
_TOP = {"version", "rig", "name", "package_version", "created", "fit_model", "provenance",
        "models", "fit", "stamp_ns"}


@dataclass(frozen=True)
class CalibrationRecord:
    """One calibration of one rig: a parameter set per decoder, the fit report, provenance."""

    rig: str
    name: str  # e.g. "sim0-20261216T160000Z", or "datasheet"
    models: Mapping[str, DecoderParams]
    fit: TomlTable = field(default_factory=dict)
    provenance: TomlTable = field(default_factory=dict)
    fit_model: str = ""
    created: str = ""
    package_version: str = __version__
    version: int = RECORD_VERSION

    def params(self, decoder: str) -> DecoderParams:
        """The parameter set the given decoder runs on."""
        if decoder not in self.models:
            raise ValueError(f"calibration record {self.name}: no model for decoder "
                             f"{decoder!r} (has {', '.join(self.models)})")
        return self.models[decoder]

    @property
    def is_datasheet(self) -> bool:
        return self.name == DATASHEET

    def to_dict(self) -> TomlTable:
        """The version-2 document (plain values: TOML and JSON write it as it is)."""
        return {"version": RECORD_VERSION, "rig": self.rig, "name": self.name,
                "package_version": self.package_version, "created": self.created,
                "fit_model": self.fit_model, "provenance": _plain(self.provenance),
                "models": {k: _params_dict(p) for k, p in self.models.items()},
                "fit": _plain(self.fit)}

    def to_toml(self) -> str:
        return dumps_toml(_toml_safe_table(self.to_dict()))


def datasheet_record(rig: str, design: RigParams) -> CalibrationRecord:
    """The uncalibrated record: ``sensing.params.datasheet`` for both decoders."""
    p = datasheet(design)
    return CalibrationRecord(rig=rig, name=DATASHEET, models={m: p for m in MODELS},
                             fit_model="none: Table II sensitivity, zero offsets, the "
                             "drawing's geometry (Fig. 2), design sensor height",
                             provenance={"source": "datasheet (Table II, Fig. 2)"})


def from_dict(doc: object, rig: str | None = None,
              where: str = "calibration record") -> CalibrationRecord:
    """A record from its document (TOML or JSON), version 1 or 2, checked field by field."""
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: expected a table/object")
    version = doc.get("version")
    if isinstance(version, bool) or version not in READABLE_VERSIONS:
        raise ValueError(f"{where}: version {version!r} is not supported (this package reads "
                         f"versions {', '.join(map(str, READABLE_VERSIONS))})")
    got_rig = doc.get("rig")
    if not isinstance(got_rig, str):
        raise ValueError(f"{where}: missing 'rig' (a string)")
    if rig is not None and got_rig != rig:
        raise ValueError(f"{where}: record is for rig {got_rig!r}, not {rig!r}")
    if version == 1:
        return _from_v1(doc, got_rig, where)
    unknown = sorted(set(doc) - _TOP)
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r}")
    name = _string(doc, "name", where, required=True)
    prov = _table(doc, "provenance", where)
    models_doc = _table(doc, "models", where)
    if not models_doc:
        raise ValueError(f"{where}: missing 'models' table")
    bad = sorted(set(models_doc) - set(MODELS))
    if bad:
        raise ValueError(f"{where}: unknown model models.{bad[0]} (known: {', '.join(MODELS)})")
    models = {m: _params(models_doc[m], f"{where}: models.{m}", name, prov)
              for m in MODELS if m in models_doc}
    return CalibrationRecord(
        rig=got_rig, name=name, models=models, fit=_table(doc, "fit", where), provenance=prov,
        fit_model=_string(doc, "fit_model", where), created=_string(doc, "created", where),
        package_version=_string(doc, "package_version", where), version=2)


def load_record(path: str | Path, rig: str | None = None) -> CalibrationRecord:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ValueError(f"{path}: cannot read calibration record ({e.strerror})") from None
    return parse_record(text, str(path), rig)


def parse_record(text: str, where: str, rig: str | None = None) -> CalibrationRecord:
    """A record from its TOML text (``where`` names it in errors)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{where}: not valid TOML ({e})") from None
    return from_dict(data, rig, where=where)


# -- version 1 ------------------------------------------------------------------------------

def _from_v1(doc: TomlTable, rig: str, where: str) -> CalibrationRecord:
    """Version 1: one ``params`` table for both decoders, one sensor height for all three
    sensors, and a per-channel phase instead of the sensors' places (a channel's phase is its
    sensor's place along that channel's axis, gamma1 * place)."""
    unknown = sorted(set(doc) - {"version", "rig", "package_version", "provenance", "params",
                                 "stamp_ns"})
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r}")
    values = doc.get("params")
    if not isinstance(values, dict):
        raise ValueError(f"{where}: missing 'params' table")
    values = dict(values)
    height = values.pop("sensor_height_offset_m", 0.0)
    phase = values.pop("phase_rad", [0.0] * 6)
    if isinstance(height, bool) or not isinstance(height, int | float):
        raise ValueError(f"{where}: params.sensor_height_offset_m must be a number")
    if not (isinstance(phase, list) and len(phase) == 6
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in phase)):
        raise ValueError(f"{where}: params.phase_rad must be 6 numbers")
    prov = _table(doc, "provenance", where)
    name = str(values.get("source") or prov.get("source") or "version-1 record")
    base = _params(values, f"{where}: params", name, prov)
    g = base.gamma1
    points = tuple((px + phase[2 * k] / g, py + phase[2 * k + 1] / g)
                   for k, (px, py) in enumerate(base.sensor_points_m))
    p = base.with_(sensor_points_m=points, sensor_height_offset_m=(float(height),) * 3)
    _checked(p, f"{where}: params")
    return CalibrationRecord(rig=rig, name=name, models={m: p for m in MODELS},
                             provenance=prov, fit_model="version 1",
                             package_version=str(doc.get("package_version", "")), version=1)


# -- fields ---------------------------------------------------------------------------------

def _params(values: object, where: str, name: str, prov: TomlTable) -> DecoderParams:
    if not isinstance(values, dict):
        raise ValueError(f"{where}: expected a table")
    unknown = sorted(set(values) - set(_FIELDS))
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown key")
    kwargs: TomlTable = {k: _typed(k, v, where) for k, v in values.items()}
    kwargs["source"] = name
    try:
        p = DecoderParams(**kwargs, meta={k: str(v) for k, v in prov.items()})
    except TypeError as e:
        raise ValueError(f"{where}: {e}") from None
    return _checked(p, where)


def _checked(p: DecoderParams, where: str) -> DecoderParams:
    try:
        p.check()
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    return p


def _params_dict(p: DecoderParams) -> TomlTable:
    return {k: _plain(getattr(p, k)) for k in _FIELDS if k != "source"}


def _typed(name: str, value: object, where: str) -> FieldValue:
    kind = str(_FIELDS[name].type)
    if kind == "str":
        if not isinstance(value, str):
            raise ValueError(f"{where}.{name}: must be a string")
        return value
    if kind.startswith("tuple[tuple"):
        if not (isinstance(value, list) and all(isinstance(v, list) for v in value)):
            raise ValueError(f"{where}.{name}: must be an array of [x, y] pairs")
        return tuple(tuple(_num(name, x, where) for x in v) for v in value)
    if kind.startswith("tuple[int"):
        if not (isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool)
                                                for v in value)):
            raise ValueError(f"{where}.{name}: must be an array of integers")
        return tuple(value)
    if kind.startswith("tuple"):
        if not isinstance(value, list):
            raise ValueError(f"{where}.{name}: must be an array of numbers")
        return tuple(_num(name, v, where) for v in value)
    return _num(name, value, where)


def _num(name: str, v: object, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{where}.{name}: must be finite numbers, got {v!r:.30}")
    return float(v)


def _string(doc: TomlTable, key: str, where: str, required: bool = False) -> str:
    v = doc.get(key, None)
    if v is None and not required:
        return ""
    if not isinstance(v, str) or (required and not v):
        raise ValueError(f"{where}: '{key}' must be a non-empty string" if required
                         else f"{where}: '{key}' must be a string")
    return v


def _table(doc: TomlTable, key: str, where: str) -> TomlTable:
    v = doc.get(key, {})
    if not isinstance(v, dict):
        raise ValueError(f"{where}: '{key}' must be a table")
    return dict(v)


def _plain(v: object) -> object:
    """Tuples to lists, numpy scalars and arrays to Python numbers and lists."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    if hasattr(v, "tolist"):
        return _plain(v.tolist())
    if isinstance(v, bool | int | float | str):
        return v
    return str(v)


def dumps_toml(doc: TomlTable) -> str:
    """A TOML document of nested tables, scalars and arrays, one line per key (arrays inline,
    floats as ``repr``, which reads back to the same double)."""
    lines: list[str] = []

    def value(v: object) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return repr(v)
        if isinstance(v, float):
            return repr(float(v))  # a numpy float's repr names its type
        if isinstance(v, str):
            return json.dumps(v, ensure_ascii=False)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    def table(d: TomlTable, prefix: str) -> None:
        plain = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if prefix and (plain or not any(isinstance(v, dict) for v in d.values())):
            lines.extend(["", f"[{prefix}]"])
        for k, v in plain.items():
            lines.append(f"{_key(k)} = {value(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                table(v, f"{prefix}.{_key(k)}" if prefix else _key(k))

    table(doc, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else json.dumps(k)


def _toml_safe_table(d: TomlTable) -> TomlTable:
    """TOML has no null and no NaN in strict readers: drop Nones, keep NaN as a string."""
    return {k: _toml_safe(x) for k, x in d.items() if x is not None}


def _toml_safe(v: object) -> object:
    if isinstance(v, dict):
        return _toml_safe_table(v)
    if isinstance(v, list):
        return [_toml_safe(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v
