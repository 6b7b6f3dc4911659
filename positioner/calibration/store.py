"""Where calibration records live and which one a run uses (DESIGN.md section 6).

Records are ``calibrations/<rig>-<UTC time>.toml``. A run uses the record it is given, else
the newest one for its rig in that directory, else the datasheet record (and says so). A
record made on the simulator names the stage seed of the simulated build it measured; a run
of another build does not pick it up by itself.
"""

from __future__ import annotations

import datetime as _dt
import os
from dataclasses import dataclass
from pathlib import Path

from positioner.atomic import write_text
from positioner.stage.params import NOMINAL, RigParams

from .record import CalibrationRecord, datasheet_record, load_record

RECORDS_DIR = Path("calibrations")


def utc_stamp(when: _dt.datetime | None = None) -> str:
    when = when or _dt.datetime.now(_dt.UTC)
    return when.strftime("%Y%m%dT%H%M%SZ")


def record_name(rig: str, when: _dt.datetime | None = None) -> str:
    return f"{rig}-{utc_stamp(when)}"


def write_record(record: CalibrationRecord, path: str | os.PathLike[str]) -> Path:
    """Write a record as TOML atomically (a temporary file beside it, then a rename)."""
    out = Path(path)
    if out.suffix != ".toml":
        raise ValueError(f"{out}: a calibration record is a .toml file")
    out.parent.mkdir(parents=True, exist_ok=True)
    text = record.to_toml()
    return write_text(out, text, 0o644)  # a record is for everyone in the lab to read


def stage_seed_of(record: CalibrationRecord) -> int | None:
    v = record.provenance.get("stage_seed")
    try:
        return None if v in (None, "") else int(v)
    except (TypeError, ValueError):
        return None


def newest_record(rig: str, directory: Path = RECORDS_DIR,
                  stage_seed: int | None = None) -> tuple[Path, CalibrationRecord] | None:
    """The newest readable record for ``rig`` in ``directory`` (by its name's UTC time);
    records of another simulated build (another stage seed) are passed over."""
    if not directory.is_dir():
        return None
    for path in sorted(directory.glob(f"{rig}-*.toml"), reverse=True):
        try:
            rec = load_record(path, rig)
        except ValueError:
            continue
        seed = stage_seed_of(rec)
        if stage_seed is not None and seed is not None and seed != stage_seed:
            continue
        return path, rec
    return None


@dataclass(frozen=True)
class Choice:
    """The record a run uses, and how it was chosen (one line for the user)."""

    record: CalibrationRecord
    path: Path | None
    how: str
    warning: str = ""


def choose_record(rig: str, given: Path | None = None, directory: Path = RECORDS_DIR,
                  stage_seed: int | None = None, design: RigParams = NOMINAL) -> Choice:
    """``given``, else the newest record for the rig, else the datasheet record."""
    if given is not None:
        rec = load_record(given, rig)
        warn = ""
        seed = stage_seed_of(rec)
        if stage_seed is not None and seed is not None and seed != stage_seed:
            warn = (f"{given} was measured on the simulated build of stage seed {seed}, "
                    f"this run simulates stage seed {stage_seed}")
        return Choice(rec, Path(given), f"{rec.name} (file {given})", warn)
    found = newest_record(rig, directory, stage_seed)
    if found is not None:
        path, rec = found
        return Choice(rec, path, f"{rec.name} (newest for rig {rig} in {directory}/)")
    return Choice(datasheet_record(rig, design), None, "datasheet",
                  f"no calibration record for rig {rig} in {directory}/: decoding with the "
                  "datasheet record (Table II, zero offsets); run `positioner calibrate`")
