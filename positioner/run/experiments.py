"""Experiment definitions: the runs of Section V of Yu & Kim (2010), shipped as TOML.

A file names one experiment (reference profiles per axis, a duration, the paper figure it
reproduces) or a suite (a list of experiment names). Edge units live in the key names
(``amplitude_um``, ``psi_deg``, ``speed_mm_s``, ``accel_m_s2``, ``at_s``); everything is
converted to SI (the reference's tables in ``profiles.py``). Anything a user can get wrong is
refused with a one-line :class:`ExperimentError` naming the file, the key and what is allowed.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from positioner.control.trajectory import Profile, Trajectory
from positioner.datasets.segments import CALIBRATION_FIGURE
from positioner.run import checks
from positioner.run.profiles import ExperimentError, FileErrors, check_reachable, profiles, start
from positioner.stage.limits import AXES

__all__ = ["CALIBRATION_SCAN", "FIGURES", "MAX_DURATION_S", "Experiment", "ExperimentError",
           "Suite", "SuiteDurationError", "list_experiments", "load_experiment"]

FIGURES = ("step", "noise", "resolution", "psi_staircase", "rotation", "travel", "velocity",
           CALIBRATION_FIGURE)
CALIBRATION_SCAN = "calibration-scan"  # the shipped scan a suite calibrates with first
MAX_DURATION_S = checks.MAX_DURATION_S


class SuiteDurationError(ExperimentError):
    """A duration given for a suite: its experiments keep their own."""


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

    ``duration_s`` overrides the file's duration (checked as the file's own value is); a
    suite, whose experiments keep their own, refuses it (:class:`SuiteDurationError`).
    """
    path = _resolve(name_or_path, _shipped_dir())
    loaded = _load_any(path, duration_s)
    if isinstance(loaded, Suite) and duration_s is not None:
        raise SuiteDurationError(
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
            doc = tomllib.load(f)  # TOML's values, each checked below
    except tomllib.TOMLDecodeError as exc:
        raise ExperimentError(f"{path}: not valid TOML: {exc}".replace("\n", " ")) from None
    err = FileErrors(str(path))
    # the name defaults to the file's stem; any other is fine if it can name a recording file
    name = doc.get("name", path.stem)
    try:
        name = checks.NAME(name)
    except checks.Bad as e:
        err.fail("name", f"{e.why} (it names the recording)")
    if "suite" in doc:
        err.unknown(doc, {"name", "description", "suite", "calibrate_first"}, "")
        members = doc["suite"]
        ok = isinstance(members, list) and members and all(isinstance(m, str) for m in members)
        err.check(bool(ok), "suite", "must be a non-empty list of experiment names")
        first = err.flag(doc.get("calibrate_first", False), "calibrate_first")
        suite = Suite(name, _text(doc, "description", err), tuple(members), str(path), first)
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
    err.check("duration_s" in doc, "duration_s", "missing; give the run length in s")
    # the file's length, or the caller's instead: the same check
    duration = _duration(doc["duration_s"], err)
    if duration_s is not None:
        duration = _duration(duration_s, err)
    pose = start(doc.get("start", {}), err)
    axes = {axis: profiles(doc[axis], axis, err) for axis in AXES if axis in doc}
    exp = Experiment(
        name=name,
        description=_text(doc, "description", err),
        paper_ref=_text(doc, "paper_ref", err),
        duration_s=duration,
        start=pose,
        profiles=axes,
        figures=tuple(figures),
        source=str(path),
    )
    check_reachable(exp.trajectory(), exp.duration_s, err)
    return exp


def _duration(value: object, err: FileErrors) -> float:
    return err.number(value, "duration_s", 0.0, checks.MAX_DURATION_S, open_low=True)


def _text(doc: Mapping[str, object], key: str, err: FileErrors) -> str:
    value = doc.get(key, "")
    if not isinstance(value, str):
        err.fail(key, f"must be a string, got {value!r}")
    return value
