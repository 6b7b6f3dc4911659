"""One run's configuration: a frozen tree of sections, validated once, read by every node.

``positioner run`` (and ``calibrate``) build a :class:`RunConfig` from their options; the
launcher resolves what only it knows (the router's endpoint, the recording's name, the loop's
socket, the nodes' login) and writes it once, as ``run.toml`` in the run's scratch directory;
every node process reads that same file (``positioner node NAME --config FILE``). Every value
is checked here, when a section is built (from a mapping, a file or Python), and a bad one is
refused with one line naming the key::

    run config: source.watchdog_ms = -1: must be 1 to 10000

Unknown keys, wrong types (a bool is no number, a float no integer), NaN and infinities are
refused the same way. Passwords never enter the config: it names the password file.

The file (every key optional; a missing key takes its default)::

    [run]            # what to run (RunSpec)
    target = "paper"             # experiment or suite name, or a TOML path
    seed = 0                     # noise seed: same seed, same payloads in lockstep
    decoder = "quadrature"       # paper | quadrature
    duration_s = 1.0             # override of one experiment's duration
    rig = "sim0"
    out = "runs/x.mcap"          # the recording
    truth = true                 # publish truth/pose (a real rig cannot)
    mode = "lockstep"            # in-process | lockstep | realtime
    stage_seed = 0               # the simulated build
    calibrate_first = false      # a suite that asks for it begins with the calibration scan
    [source]
    watchdog_ms = 20.0           # no command for this long -> safe state
    wait_for = ["logger"]        # nodes the source waits for before sample 0
    [controller]
    tilt_gain = 1.0              # default: 1, or 0.3 in realtime
    wait_for = ["logger"]        # nodes the controller waits for before its first event
    [calibration]
    record = "calibrations/x.toml"  # the record to decode with (default: datasheet)
    records_dir = "calibrations"    # where fitted records go ...
    out = "fit.toml"                # ... or this one file
    wait_for = ["logger"]           # nodes the calibrator waits for before its first put
    [logger]
    epoch_ns = 0                 # wall time of stamp 0 (0: the logger's start)
    metadata = "metadata.json"   # run metadata records for the MCAP
    [network]
    listen = "tcp/127.0.0.1:7447"   # the router the run starts ...
    connect = "tcp/rig:7447"        # ... or the one it uses
    router_config = "router.toml"   # users, roles, TLS (positioner router --config)
    user = "rig"                    # the login of nodes, with password_file
    password_file = "rig.pw"
    tls_ca = "ca.pem"               # tls/ endpoints, with tls_cert and tls_key for mTLS
    loop = "unixsock-stream//tmp/x/loop.sock"  # the direct source-controller link
    [launch]
    parent = "launcher"          # nodes exit when this liveliness token goes away
    direct = true                # the launcher puts the loop on a unix socket of the run
    pin = true                   # realtime: the launcher's process on the other CPU
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import numbers
import os
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from positioner.atomic import write_text
from positioner.bus.security import ENDPOINT_RE, NAME_RE, credential_problem
from positioner.calibration.record import dumps_toml
from positioner.control.settings import DECODER_NAMES, TILT_GAIN_RANGE
from positioner.datasets import channels as ch
from positioner.run.experiments import MAX_DURATION_S

if TYPE_CHECKING:
    from positioner.run.experiments import Experiment

__all__ = ["MODES", "NODES", "PIPELINE_MODES", "REALTIME_TILT_GAIN", "SECTIONS",
           "CalibrationSettings", "ConfigError", "ControllerSettings", "LaunchSettings",
           "LoggerSettings", "NetworkSettings", "RunConfig", "RunSpec", "SourceSettings"]

MODES = ("in-process", "lockstep", "realtime")
PIPELINE_MODES = ("lockstep", "realtime")  # what a node process (the Zenoh pipeline) runs
NODES = ("source", "controller", "calibrator", "logger")
# the tilt loops' scale in realtime, where the sample-to-command latency is several times the
# modelled 0.2 ms (see control.controller.ControllerConfig)
REALTIME_TILT_GAIN = 0.3
MAX_SEED = 2**63 - 1  # TOML integers are 64-bit
WATCHDOG_MS = (1.0, 10_000.0)  # assumed: from one sample period to 10 s
_NOTHING = object()


class ConfigError(ValueError):
    """A refused run config value: one line naming the key (``section.field``).

    ``why`` may name other keys as ``{section.field}``; :meth:`text` spells them (and the key)
    through ``spell``, so a command line can name its options instead."""

    def __init__(self, key: str, why: str, value: Any = _NOTHING,
                 where: str = "run config") -> None:
        self.key, self.why, self.value, self.where = key, why, value, where
        super().__init__(self.text())

    def text(self, spell: Callable[[str], str] = str, show: Callable[[Any], str] | None = None
             ) -> str:
        why = re.sub(r"\{([a-z_]+\.[a-z_]+)\}", lambda m: spell(m.group(1)), self.why)
        if not self.key or (self.value is _NOTHING and f"{{{self.key}}}" in self.why):
            return why  # the reason names the key
        what = spell(self.key)
        if self.value is not _NOTHING:
            what += f" = {_show(self.value)}" if show is None else f" {show(self.value)}"
        return f"{what}: {why}"

    def __str__(self) -> str:
        return f"{self.where}: {self.text()}"

    def at(self, where: str) -> ConfigError:
        return ConfigError(self.key, self.why, self.value, where)


def _show(v: Any) -> str:
    """A value in an error: its repr, on one line and short."""
    try:
        text = repr(v)
    except ValueError:  # an int beyond str()'s digit limit
        text = f"<an integer of {v.bit_length()} bits>"
    text = " ".join(text.splitlines())
    return text if len(text) <= 80 else text[:77] + "..."


def _name(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_\-]{1,64}", k) else _show(k)


# --------------------------------------------------------------------------- value checks


class _Bad(Exception):
    def __init__(self, why: str) -> None:
        self.why = why


Check = Callable[[Any], Any]


def _integer(lo: int, hi: int) -> Check:
    def check(v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            raise _Bad("must be an integer")
        n = int(v)
        if n < lo:
            raise _Bad(f"must be >= {lo}")
        if n > hi:
            raise _Bad(f"must be <= {hi}")
        return n
    return check


def _number(lo: float, hi: float, *, open_low: bool = False) -> Check:
    def check(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise _Bad("must be a number")
        try:
            x = float(v)
        except (OverflowError, ValueError):
            x = math.inf
        if not math.isfinite(x):
            raise _Bad("must be a finite number")
        if not (lo < x if open_low else lo <= x) or not x <= hi:
            raise _Bad(f"must be > {lo:g} and <= {hi:g}" if open_low
                       else f"must be {lo:g} to {hi:g}")
        return x
    return check


def _flag(v: Any) -> bool:
    if not isinstance(v, bool):
        raise _Bad("must be true or false")
    return v


def _choice(options: tuple[str, ...]) -> Check:
    def check(v: Any) -> str:
        if not isinstance(v, str) or v not in options:
            raise _Bad(f"choose one of {', '.join(options)}")
        return v
    return check


def _text(v: Any) -> str:
    if not isinstance(v, str) or not v or not v.isprintable() or len(v) > 4096:
        raise _Bad("must be a non-empty string of printable characters")
    return v


def _pattern(regex: re.Pattern[str], what: str) -> Check:
    def check(v: Any) -> str:
        if not isinstance(v, str) or not regex.fullmatch(v):
            raise _Bad(f"must be {what}")
        return v
    return check


def _rig(v: Any) -> str:
    try:
        return ch.check_rig(v)
    except ValueError:
        raise _Bad("must be 1-64 letters, digits, '_' or '-'") from None


def _path(suffix: str | None = None) -> Check:
    def check(v: Any) -> Path:
        if isinstance(v, os.PathLike):
            v = os.fspath(v)
        if not isinstance(v, str) or not v or not v.isprintable() or len(v) > 4096:
            raise _Bad("must be a path (a non-empty string of printable characters)")
        p = Path(v)
        if suffix is not None and p.suffix != suffix:
            raise _Bad(f"must be a {suffix} file")
        return p
    return check


def _names(v: Any) -> tuple[str, ...]:
    if isinstance(v, str) or not isinstance(v, list | tuple) or not all(
            isinstance(x, str) and x in ch.NODE_NAMES for x in v):
        raise _Bad(f"must be a list of node names ({', '.join(ch.NODE_NAMES)})")
    if len(set(v)) != len(v):
        raise _Bad("names a node twice")
    return tuple(v)


def _optional(check: Check) -> Check:
    def optional(v: Any) -> Any:
        return None if v is None else check(v)
    return optional


def checked(check: Check) -> dict[str, Check]:
    """A field's metadata: the check that refuses a bad value (and turns a good one into the
    field's type: a path string into a Path, a list into a tuple)."""
    return {"check": check}


class _Section:
    """A frozen section: every field checked (and normalised) when it is built."""

    SECTION: ClassVar[str]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            try:
                good = f.metadata["check"](v)
            except _Bad as e:
                raise ConfigError(f"{self.SECTION}.{f.name}", e.why, v) from None
            object.__setattr__(self, f.name, good)
        self._cross()

    def _cross(self) -> None:
        """Checks between the section's fields."""

    def to_mapping(self) -> dict[str, Any]:
        return {f.name: _plain(getattr(self, f.name))
                for f in dataclasses.fields(self)}  # type: ignore[arg-type]


def _plain(v: Any) -> Any:
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, tuple):
        return list(v)
    return v


# ------------------------------------------------------------------------------ sections


_ENDPOINT = _optional(_pattern(ENDPOINT_RE, 'an endpoint such as "tcp/127.0.0.1:7447"'))
_SOME_PATH = _optional(_path())


@dataclass(frozen=True)
class RunSpec(_Section):
    """What to run: the experiment or suite, the seeds, the decoder, the recording."""

    SECTION: ClassVar[str] = "run"
    # experiment or suite name, or a TOML path
    target: str = field(default="paper", metadata=checked(_text))
    seed: int = field(default=0, metadata=checked(_integer(0, MAX_SEED)))
    decoder: str = field(default="quadrature", metadata=checked(_choice(DECODER_NAMES)))
    duration_s: float | None = field(default=None, metadata=checked(
        _optional(_number(0.0, MAX_DURATION_S, open_low=True))))
    rig: str = field(default=ch.DEFAULT_RIG, metadata=checked(_rig))
    out: Path | None = field(default=None, metadata=checked(_optional(_path(".mcap"))))
    truth: bool = field(default=True, metadata=checked(_flag))
    mode: str = field(default="in-process", metadata=checked(_choice(MODES)))
    # the simulated build (stage.build)
    stage_seed: int = field(default=0, metadata=checked(_integer(0, MAX_SEED)))
    # a suite that asks for it begins with the calibration scan (no record was given)
    calibrate_first: bool = field(default=False, metadata=checked(_flag))

    def experiments(self) -> tuple[str, list[Experiment]]:
        from positioner.run.schedule import load_run

        return load_run(self.target, self.duration_s, self.calibrate_first)

    def output_path(self, name: str, runs_dir: Path = Path("runs")) -> Path:
        if self.out is not None:
            return Path(self.out)
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
        return runs_dir / f"{name}-{stamp}.mcap"


@dataclass(frozen=True)
class SourceSettings(_Section):
    SECTION: ClassVar[str] = "source"
    # no command for this long -> safe state
    watchdog_ms: float = field(default=20.0, metadata=checked(_number(*WATCHDOG_MS)))
    # the nodes the source waits for before sample 0
    wait_for: tuple[str, ...] = field(default=(), metadata=checked(_names))


@dataclass(frozen=True)
class ControllerSettings(_Section):
    SECTION: ClassVar[str] = "controller"
    # None: 1 (the paper's eqs. 15-16) in lockstep, REALTIME_TILT_GAIN in realtime
    tilt_gain: float | None = field(default=None, metadata=checked(
        _optional(_number(*TILT_GAIN_RANGE))))
    # the nodes the controller waits for before its first event (the logger: an event put
    # before the logger subscribed would be in no recording)
    wait_for: tuple[str, ...] = field(default=(), metadata=checked(_names))


@dataclass(frozen=True)
class CalibrationSettings(_Section):
    SECTION: ClassVar[str] = "calibration"
    # the record to decode with; None: the datasheet's
    record: Path | None = field(default=None, metadata=checked(_optional(_path(".toml"))))
    # where the calibrator writes the records it fits ... or this one file
    records_dir: Path | None = field(default=None, metadata=checked(_SOME_PATH))
    out: Path | None = field(default=None, metadata=checked(_optional(_path(".toml"))))
    # the nodes the calibrator waits for before it puts its record (the logger: a record put
    # for a monitor that came first would be in no recording)
    wait_for: tuple[str, ...] = field(default=(), metadata=checked(_names))


@dataclass(frozen=True)
class LoggerSettings(_Section):
    SECTION: ClassVar[str] = "logger"
    # wall time of the run's stamp 0; 0: the logger's start
    epoch_ns: int = field(default=0, metadata=checked(_integer(0, MAX_SEED)))
    # run metadata records (JSON) the logger writes into the MCAP
    metadata: Path | None = field(default=None, metadata=checked(_optional(_path(".json"))))


@dataclass(frozen=True)
class NetworkSettings(_Section):
    SECTION: ClassVar[str] = "network"
    listen: str | None = field(default=None, metadata=checked(_ENDPOINT))
    connect: str | None = field(default=None, metadata=checked(_ENDPOINT))
    # users, roles and TLS of the router a run starts; with --connect, the nodes' login
    router_config: Path | None = field(default=None,
                                       metadata=checked(_optional(_path(".toml"))))
    # what the nodes log in as: a name and the file whose first line is the password
    user: str | None = field(default=None, metadata=checked(_optional(_pattern(
        NAME_RE, "1-64 letters, digits, '_', '.' or '-'"))))
    password_file: Path | None = field(default=None, metadata=checked(_SOME_PATH))
    tls_ca: Path | None = field(default=None, metadata=checked(_SOME_PATH))
    tls_cert: Path | None = field(default=None, metadata=checked(_SOME_PATH))
    tls_key: Path | None = field(default=None, metadata=checked(_SOME_PATH))
    # the direct source-controller link (the controller listens); None: through the router
    loop: str | None = field(default=None, metadata=checked(_ENDPOINT))

    def _cross(self) -> None:
        if self.listen is not None and self.connect is not None:
            raise ConfigError("network.connect", "give {network.listen} (start a router) or "
                              "{network.connect} (use one), not both", self.connect)
        problem = credential_problem(self.user, self.password_file, self.tls_ca,
                                     self.tls_cert, self.tls_key)
        if problem is not None:
            key, why = problem
            raise ConfigError(f"network.{key}", why.format_map(
                {k: f"{{network.{k}}}" for k in
                 ("user", "password_file", "tls_ca", "tls_cert", "tls_key")}))

    @property
    def endpoint(self) -> str | None:
        """The router a node connects to."""
        return self.connect or self.listen


@dataclass(frozen=True)
class LaunchSettings(_Section):
    SECTION: ClassVar[str] = "launch"
    # the nodes exit when this liveliness token goes away (the launcher's)
    parent: str | None = field(default=None, metadata=checked(_optional(_choice(
        ch.NODE_NAMES))))
    # the launcher puts the loop on a unix socket in the run's directory (network.loop)
    direct: bool = field(default=True, metadata=checked(_flag))
    # realtime: the launcher (and the router in it) on the CPU the loop does not use
    pin: bool = field(default=True, metadata=checked(_flag))


# section name -> its class, in the file's order
SECTIONS: dict[str, type[_Section]] = {
    "run": RunSpec, "source": SourceSettings, "controller": ControllerSettings,
    "calibration": CalibrationSettings, "logger": LoggerSettings,
    "network": NetworkSettings, "launch": LaunchSettings,
}


@dataclass(frozen=True)
class RunConfig:
    """The whole configuration of one run (see the module docstring for the file)."""

    run: RunSpec = field(default_factory=RunSpec)
    source: SourceSettings = field(default_factory=SourceSettings)
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    calibration: CalibrationSettings = field(default_factory=CalibrationSettings)
    logger: LoggerSettings = field(default_factory=LoggerSettings)
    network: NetworkSettings = field(default_factory=NetworkSettings)
    launch: LaunchSettings = field(default_factory=LaunchSettings)

    def __post_init__(self) -> None:
        for name, kind in SECTIONS.items():
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(name, f"must be a {kind.__name__}", getattr(self, name))
        if self.run.mode == "in-process":
            net = self.network
            for key, v in (("listen", net.listen), ("connect", net.connect),
                           ("router_config", net.router_config)):
                if v is not None:
                    raise ConfigError(f"network.{key}", "an in-process run has no router", v)
            if self.controller.tilt_gain is not None:
                raise ConfigError("controller.tilt_gain", "applies to the Zenoh pipeline "
                                  "(in-process runs use the paper's)",
                                  self.controller.tilt_gain)

    # ------------------------------------------------------------------ to and from data

    @classmethod
    def from_mapping(cls, doc: Any, where: str = "run config") -> RunConfig:
        """A config from nested mappings (``{"run": {"seed": 1}, ...}``); refuses unknown
        sections and keys, wrong types and bad values with a one-line :class:`ConfigError`."""
        try:
            return cls(**_sections(doc))
        except ConfigError as e:
            raise e.at(where) from None

    def to_mapping(self) -> dict[str, dict[str, Any]]:
        """Plain data (paths as strings, lists); ``from_mapping`` gives this config back."""
        return {name: getattr(self, name).to_mapping() for name in SECTIONS}

    def updated(self, changes: Mapping[str, Mapping[str, Any]]) -> RunConfig:
        """This config with some keys changed (``{"run": {"seed": 2}}``), checked anew."""
        doc: dict[str, Any] = self.to_mapping()
        if not isinstance(changes, Mapping):
            raise ConfigError("", "changes must be a table of sections")
        for name, values in changes.items():
            if not isinstance(values, Mapping) or name not in doc:
                doc[name] = values  # refused below, naming it
            else:
                doc[name] = {**doc[name], **values}
        return RunConfig.from_mapping(doc)

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write the config as TOML atomically (a temporary name beside it, then a rename).
        Unset (None) values are left out: they read back as their defaults."""
        out = Path(path)
        doc = {name: {k: v for k, v in values.items() if v is not None}
               for name, values in self.to_mapping().items()}
        text = dumps_toml(doc)
        return write_text(out, text, 0o644)

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> RunConfig:
        path = Path(path)
        where = f"run config {path}"
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except OSError as e:
            raise ValueError(f"{where}: {e.strerror or e}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{where}: not TOML ({' '.join(str(e).split())})") from None
        return cls.from_mapping(doc, where)

    # ------------------------------------------------------------ what the values imply

    @property
    def tilt_gain(self) -> float:
        """The tilt loops' scale the controller runs with (its default depends on the mode)."""
        if self.controller.tilt_gain is not None:
            return self.controller.tilt_gain
        return REALTIME_TILT_GAIN if self.run.mode == "realtime" else 1.0

    def require_pipeline(self) -> None:
        """Refuses a config the Zenoh pipeline (the launcher, a node process) cannot run."""
        if self.run.mode not in PIPELINE_MODES:
            raise ConfigError("run.mode", "the Zenoh pipeline runs lockstep or realtime "
                              "(in-process runs have no node processes)", self.run.mode)

    def require_node(self, name: str) -> None:
        """Refuses a config that node ``name`` cannot run."""
        if name not in NODES:
            raise ConfigError("", f"unknown node {name!r}; choose one of {', '.join(NODES)}")
        self.require_pipeline()
        if self.network.endpoint is None:
            raise ConfigError("network.connect", "a node needs the router's endpoint")
        if name == "logger" and self.run.out is None:
            raise ConfigError("run.out", "the logger needs the recording's path")


def _sections(doc: Any) -> dict[str, Any]:
    if not isinstance(doc, Mapping):
        raise ConfigError("", f"must be a table of sections ({', '.join(SECTIONS)}), "
                              f"not {type(doc).__name__}")
    out: dict[str, Any] = {}
    for name, values in doc.items():
        if not isinstance(name, str) or name not in SECTIONS:
            raise ConfigError(_name(name) if isinstance(name, str) else _show(name),
                              f"unknown section (known: {', '.join(SECTIONS)})")
        kind = SECTIONS[name]
        if not isinstance(values, Mapping):
            raise ConfigError(name, "must be a table", values)
        known = [f.name for f in dataclasses.fields(kind)]  # type: ignore[arg-type]
        for k in values:
            if not isinstance(k, str) or k not in known:
                shown = _name(k) if isinstance(k, str) else _show(k)
                raise ConfigError(f"{name}.{shown}", f"unknown key (known: {', '.join(known)})")
        out[name] = kind(**values)
    return out
