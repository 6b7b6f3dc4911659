"""A study's spec: which runs it makes (stage seeds x experiments x swept parameters), read
from TOML and checked whole before anything runs.

A study is a set of runs. Each run draws its rig (a stage seed), calibrates it without a
reference (the calibration scan, fitted as ``positioner calibrate`` fits it), runs one
experiment on that fit and is analysed. The file::

    name = "gain-sweep"              # names the output directory (default: the file's stem)
    description = "x-loop gain against the drawn tolerances"
    experiments = ["step-x"]         # experiment names or TOML paths (relative to this file)
    stage_seeds = [1, 2, 3]          # or { first = 1, count = 100 }
    scan = "calibration-scan"        # the scan every run calibrates from (figures
                                     # "calibration"; a name or a path)

    [params]                         # every run's values (the defaults shown)
    decoder = "quadrature"           # paper | quadrature
    duration_s = 2.0                 # each experiment's length (default: its file's)
    seed = 0                         # the noise seed
    gain_scale = 1.0                 # the x and y loops' gains (eqs. 13-14) times this
    tilt_gain = 1.0                  # the tilt loops' gains (eqs. 15-16) times this
    noise_scale = 1.0                # the simulated sensors' noise (Hall, laser) times this
    tolerance_scale = 1.0            # the drawn build tolerances' half-ranges times this

    [sweep]                          # lists of the same keys: every combination is run
    gain_scale = [0.8, 1.0, 1.25]

Every value is checked as the run config checks it (``run.sections``: the same checks, the
same one-line ``ConfigError`` naming the key), and every run's config is built, its
experiment loaded, before the first run starts. A run's identity (``RunInputs.run_id``) is a
hash of its inputs: the results table is keyed by it, so a study that stopped resumes where
it did, and a run that was done twice (a worker lost mid-run) is counted once.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from positioner.control.settings import TILT_GAIN_RANGE
from positioner.run import checks
from positioner.run.config import ConfigError, RunConfig, RunSpec, read_toml
from positioner.run.schedule import is_scan
from positioner.run.sections import Section, checked
from positioner.stage.build import TOLERANCES, Tolerances

__all__ = ["GAIN_SCALE_RANGE", "NOISE_SCALE_RANGE", "PARAMS", "TOLERANCE_SCALE_RANGE",
           "CalibrationInputs", "RunInputs", "StudyParams", "StudySpec", "load_spec", "tolerance_spec"]

# assumed bounds: the paper's x/y loop (eq. 13) keeps a phase margin over this range of gain
# on the design model; beyond it the study would be of another controller
GAIN_SCALE_RANGE = (0.25, 4.0)
NOISE_SCALE_RANGE = (0.0, 20.0)  # 0: noise-free sensors; 20x the rig's is far past any rig
TOLERANCE_SCALE_RANGE = (0.0, 10.0)  # 0: the rig as drawn on paper; 10x Table II's +-3 mV
MAX_RUNS = 100_000  # a study of more runs than this is a typo
DEFAULT_SCAN = "calibration-scan"
SCAN_DECODER = "quadrature"  # the decoder that drives every run's scan
TOP = ("name", "description", "experiments", "stage_seeds", "scan", "params", "sweep")


def _run_check(name: str) -> checks.Check[object]:
    """The run config's own check of ``[run]``'s field ``name`` (one check, one place)."""
    f = next(f for f in dataclasses.fields(RunSpec) if f.name == name)
    check: checks.Check[object] = f.metadata["check"]
    return check


@dataclass(frozen=True)
class StudyParams(Section):
    """The parameters of one run that a study may fix or sweep."""

    SECTION: ClassVar[str] = "params"
    decoder: str = field(default="quadrature", metadata=checked(_run_check("decoder")))
    duration_s: float | None = field(default=None, metadata=checked(_run_check("duration_s")))
    seed: int = field(default=0, metadata=checked(_run_check("seed")))
    gain_scale: float = field(default=1.0, metadata=checked(checks.number(*GAIN_SCALE_RANGE)))
    tilt_gain: float = field(default=1.0, metadata=checked(checks.number(*TILT_GAIN_RANGE)))
    noise_scale: float = field(default=1.0, metadata=checked(checks.number(*NOISE_SCALE_RANGE)))
    tolerance_scale: float = field(default=1.0, metadata=checked(checks.number(
        *TOLERANCE_SCALE_RANGE)))


PARAMS = tuple(f.name for f in dataclasses.fields(StudyParams))


@dataclass(frozen=True)
class RunInputs:
    """Everything a run depends on: its identity is their hash."""

    experiment: str  # a name, or a TOML path (absolute)
    stage_seed: int
    params: StudyParams
    scan: str = DEFAULT_SCAN
    # sha256 of the experiment's and the scan's files where they are paths (an edited file
    # makes new runs); "" for shipped names
    files: str = ""
    scan_files: str = ""  # the scan's part of ``files`` (what its calibration depends on)

    def inputs(self) -> dict[str, object]:
        """The inputs as a table row's columns."""
        p = self.params
        return {"experiment": self.experiment, "stage_seed": self.stage_seed,
                "scan": self.scan, "decoder": p.decoder,
                "duration_s": math.nan if p.duration_s is None else p.duration_s,
                "seed": p.seed, "gain_scale": p.gain_scale, "tilt_gain": p.tilt_gain,
                "noise_scale": p.noise_scale, "tolerance_scale": p.tolerance_scale}

    @property
    def run_id(self) -> str:
        doc = {**self.inputs(), "files": self.files}
        doc["duration_s"] = self.params.duration_s  # NaN is not JSON
        text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def run_spec(self, target: str, out: Path) -> RunSpec:
        """The run config's ``[run]`` of this run's ``target`` (the scan, or the experiment),
        in process, recorded to ``out``."""
        p = self.params
        if target != self.experiment:
            return self.calibration().run_spec(out)
        return _in_process(target, p.seed, p.decoder, self.stage_seed, out, p.duration_s)

    def calibration(self) -> CalibrationInputs:
        """What this run's calibration depends on: runs that differ only in the rest (a gain
        sweep's on one rig) share one calibration."""
        p = self.params
        return CalibrationInputs(self.stage_seed, self.scan, self.scan_files, p.seed,
                                 p.noise_scale, p.tolerance_scale)


@dataclass(frozen=True)
class CalibrationInputs:
    """Everything a run's calibration depends on: the rig (its stage seed, with its build
    tolerances and sensor noise scaled), the scan and the noise seed."""

    stage_seed: int
    scan: str
    scan_files: str
    seed: int
    noise_scale: float
    tolerance_scale: float

    @property
    def key(self) -> str:
        text = json.dumps(dataclasses.asdict(self), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def tolerances(self, base: Tolerances = TOLERANCES) -> Tolerances:
        """The build tolerances the rig is drawn with."""
        k = self.tolerance_scale
        return Tolerances(**{f.name: getattr(base, f.name) * k
                             for f in dataclasses.fields(Tolerances)})

    def run_spec(self, out: Path) -> RunSpec:
        """The scan's ``[run]``, in process, recorded to ``out``: driven as ``positioner
        calibrate`` drives it by default (the decoder under study decodes the experiment, on
        the fit's model for it)."""
        return _in_process(self.scan, self.seed, SCAN_DECODER, self.stage_seed, out, None)


def _in_process(target: str, seed: int, decoder: str, stage_seed: int, out: Path,
                duration_s: float | None) -> RunSpec:
    return RunConfig.from_mapping({"run": {
        "target": target, "seed": seed, "decoder": decoder, "stage_seed": stage_seed,
        "mode": "in-process", "out": str(out),
        **({} if duration_s is None else {"duration_s": duration_s})}}).run


@dataclass(frozen=True)
class StudySpec:
    name: str
    description: str
    runs: tuple[RunInputs, ...]
    swept: tuple[str, ...]  # the parameters that vary (sweep keys, and stage_seed)

    def __len__(self) -> int:
        return len(self.runs)


def _error(key: str, why: str, value: object, where: str) -> ConfigError:
    return ConfigError(key, why, value, where) if value is not _MISSING else \
        ConfigError(key, why, where=where)


_MISSING = object()


def _value(check: checks.Check[str], doc: Mapping[str, object], key: str, default: str,
           where: str) -> str:
    v = doc.get(key, default)
    try:
        return check(v)
    except checks.Bad as e:
        raise _error(key, e.why, v, where) from None


def _section(doc: Mapping[str, object], key: str, where: str) -> dict[str, object]:
    got = doc.get(key, {})
    if not isinstance(got, Mapping):
        raise _error(key, "must be a table", got, where)
    for k in got:
        if k not in PARAMS:
            raise _error(f"{key}.{k}", f"unknown key (known: {', '.join(PARAMS)})", _MISSING,
                         where)
    return dict(got)


def _params(values: Mapping[str, object], key: str, where: str) -> StudyParams:
    try:
        return StudyParams(**values)  # type: ignore[arg-type]
    except ConfigError as e:
        k = e.key.split(".", 1)[-1]
        raise ConfigError(f"{key}.{k}" if key else e.key, e.why, e.value, where) from None


def _stage_seeds(v: object, where: str) -> tuple[int, ...]:
    seed = _run_check("stage_seed")
    if isinstance(v, Mapping):
        extra = sorted(set(v) - {"first", "count"})
        if extra or "count" not in v:
            raise _error("stage_seeds", "a range is { first = N, count = M }", dict(v), where)
        try:
            first = seed(v.get("first", 1))
            count = checks.integer(1, MAX_RUNS)(v["count"])
        except checks.Bad as e:
            raise _error("stage_seeds", e.why, dict(v), where) from None
        return tuple(range(int(first), int(first) + int(count)))  # type: ignore[call-overload]
    if not isinstance(v, list) or not v:
        raise _error("stage_seeds", "must be a non-empty list of seeds or "
                     "{ first = N, count = M }", v, where)
    out = []
    for s in v:
        try:
            out.append(int(seed(s)))  # type: ignore[call-overload]
        except checks.Bad as e:
            raise _error("stage_seeds", f"each {e.why}", v, where) from None
    if len(set(out)) != len(out):
        raise _error("stage_seeds", "names a seed twice", v, where)
    return tuple(out)


def _target(v: object, key: str, base: Path, where: str) -> tuple[str, str]:
    """An experiment (or scan) as the run config takes it: a shipped name, or a TOML path
    made absolute against the spec's directory; and the sha256 of that file ("" for a name)."""
    try:
        text = checks.text(v)
    except checks.Bad as e:
        raise _error(key, e.why, v, where) from None
    if not text.endswith(".toml"):
        return text, ""
    path = (base / text).resolve()
    try:
        return str(path), hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as e:
        raise _error(key, f"cannot read {path}: {e.strerror or e}", v, where) from None


def _sweep_combinations(sweep: Mapping[str, object], where: str
                        ) -> Iterator[dict[str, object]]:
    lists: dict[str, list[object]] = {}
    for k, vs in sweep.items():
        if not isinstance(vs, list) or not vs:
            raise _error(f"sweep.{k}", "must be a non-empty list of values", vs, where)
        for v in vs:
            _params({k: v}, "sweep", where)  # each value checked on its own, named by key
        if len(set(map(repr, vs))) != len(vs):
            raise _error(f"sweep.{k}", "names a value twice", vs, where)
        lists[k] = list(vs)
    keys = list(lists)
    for combo in itertools.product(*(lists[k] for k in keys)):
        yield dict(zip(keys, combo))


def build_spec(doc: object, where: str, base: Path = Path("."), name: str = "study"
               ) -> StudySpec:
    """A study from a parsed document; refuses unknown keys and bad values, and builds and
    loads every run's config and experiment, with a one-line ``ConfigError``/``ValueError``."""
    if not isinstance(doc, Mapping):
        raise ConfigError("", "must be a table", where=where)
    for k in doc:
        if k not in TOP:
            raise _error(str(k), f"unknown key (known: {', '.join(TOP)})", _MISSING, where)
    name = _value(checks.NAME, doc, "name", name, where)
    description = _value(checks.text, doc, "description", "", where) if "description" in doc \
        else ""
    exps = doc.get("experiments")
    if not isinstance(exps, list) or not exps:
        raise _error("experiments", "must be a non-empty list of experiment names or TOML "
                     "paths", exps if "experiments" in doc else _MISSING, where)
    targets = [_target(e, "experiments", base, where) for e in exps]
    if len({t for t, _ in targets}) != len(targets):
        raise _error("experiments", "names an experiment twice", exps, where)
    scan, scan_sha = _target(doc.get("scan", DEFAULT_SCAN), "scan", base, where)
    seeds = _stage_seeds(doc.get("stage_seeds", _MISSING), where)
    fixed = _section(doc, "params", where)
    _params(fixed, "params", where)
    sweep = _section(doc, "sweep", where)
    both = sorted(set(fixed) & set(sweep))
    if both:
        raise _error(f"sweep.{both[0]}", "is fixed in [params] too: give it in one of them",
                     _MISSING, where)
    combos = list(_sweep_combinations(sweep, where))
    count = len(seeds) * len(targets) * len(combos)
    if count > MAX_RUNS:
        raise _error("sweep", f"makes {count} runs (at most {MAX_RUNS})", _MISSING, where)
    runs = []
    for target, sha in targets:
        for combo in combos:
            params = _params({**fixed, **combo}, "params", where)
            for s in seeds:
                if s == 0 and params.tolerance_scale != 1.0:
                    raise _error("stage_seeds", "stage seed 0 is the fixed build (no "
                                 "tolerances drawn): a tolerance_scale needs seeds >= 1",
                                 list(seeds), where)
                runs.append(RunInputs(target, s, params, scan, sha + scan_sha, scan_sha))
    _check_runs(runs, where)
    swept = tuple(k for k in PARAMS if k in sweep) + (("stage_seed",) if len(seeds) > 1 else ())
    return StudySpec(name, description, tuple(runs), swept)


def _check_runs(runs: list[RunInputs], where: str) -> None:
    """Every distinct experiment (with its duration) and the scan load, as a run loads them."""
    seen: set[tuple[str, float | None]] = set()
    for r in runs:
        for target in (r.scan, r.experiment):
            duration = r.params.duration_s if target == r.experiment else None
            if (target, duration) in seen:
                continue
            seen.add((target, duration))
            try:
                _, exps = r.run_spec(target, Path("x.mcap")).experiments()
            except ConfigError as e:
                raise e.at(where) from None
            except ValueError as e:
                raise ValueError(f"{where}: {' '.join(str(e).split())}") from None
            if target == r.scan and not any(is_scan(e) for e in exps):
                raise _error("scan", 'not a calibration scan (its figures must include '
                             '"calibration")', target, where)
            if target == r.experiment and len(exps) != 1:
                raise _error("experiments", "a study runs experiments, not suites", target,
                             where)


def load_spec(path: str | Path) -> StudySpec:
    """The study of a TOML file (every run built and checked)."""
    path = Path(path)
    where = f"study spec {path}"
    return build_spec(read_toml(path, where), where, path.parent, path.stem)


def tolerance_spec(rigs: int, experiments: list[str], first_seed: int = 1,
                   params: Mapping[str, object] | None = None, scan: str = DEFAULT_SCAN
                   ) -> StudySpec:
    """The ``tolerance`` shortcut: ``rigs`` drawn rigs (stage seeds ``first_seed`` on), each
    calibrated on ``scan`` and run through ``experiments``."""
    doc = {"name": "tolerance", "description": f"{rigs} drawn rigs",
           "experiments": list(experiments), "scan": scan,
           "stage_seeds": {"first": first_seed, "count": rigs},
           "params": dict(params or {})}
    return build_spec(doc, "study tolerance", Path.cwd(), "tolerance")
