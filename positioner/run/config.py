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
    rig_driver = "sim"           # the rig's I/O: a positioner.rigs driver, or module:Class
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
    publish_batch = 50              # samples per put; default: 50 lockstep, 1 realtime
    [launch]
    parent = "launcher"          # nodes exit when this liveliness token goes away
    direct = true                # the launcher puts the loop on a unix socket of the run
    pin = true                   # the loop on one CPU, the rest on the other (default: realtime)
"""

from __future__ import annotations

import dataclasses
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from positioner.atomic import write_text
from positioner.calibration.record import dumps_toml
from positioner.run.sections import (
    MODES,
    PUBLISH_BATCH,
    REALTIME_TILT_GAIN,
    CalibrationSettings,
    ConfigError,
    ControllerSettings,
    LaunchSettings,
    LoggerSettings,
    NetworkSettings,
    Plain,
    RunSpec,
    Section,
    SourceSettings,
    shown,
)

__all__ = ["MODES", "NODES", "PIPELINE_MODES", "REALTIME_TILT_GAIN", "SECTIONS",
           "CalibrationSettings", "ConfigError", "ControllerSettings", "LaunchSettings",
           "LoggerSettings", "NetworkSettings", "RunConfig", "RunSpec", "SourceSettings"]

PIPELINE_MODES = ("lockstep", "realtime")  # what a node process (the Zenoh pipeline) runs
NODES = ("source", "controller", "calibrator", "logger")

# section name -> its class, in the file's order
SECTIONS: dict[str, type[Section]] = {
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
    def from_mapping(cls, doc: object, where: str = "run config") -> RunConfig:
        """A config from nested mappings (``{"run": {"seed": 1}, ...}``); refuses unknown
        sections and keys, wrong types and bad values with a one-line :class:`ConfigError`."""
        try:
            # each value a section of its key's class (__post_init__ checks it again)
            return cls(**_sections(doc))  # type: ignore[arg-type]
        except ConfigError as e:
            raise e.at(where) from None

    def to_mapping(self) -> dict[str, dict[str, Plain]]:
        """Plain data (paths as strings, lists); ``from_mapping`` gives this config back."""
        return {name: getattr(self, name).to_mapping() for name in SECTIONS}

    def updated(self, changes: Mapping[str, Mapping[str, object]]) -> RunConfig:
        """This config with some keys changed (``{"run": {"seed": 2}}``), checked anew."""
        if not isinstance(changes, Mapping):
            raise ConfigError("", "changes must be a table of sections")
        doc: dict[str, object] = dict(self.to_mapping())
        for name, values in changes.items():
            now = doc.get(name)
            if not isinstance(values, Mapping) or not isinstance(now, dict):
                doc[name] = values  # refused below, naming it
            else:
                doc[name] = {**now, **values}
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
        where = f"run config {path}"
        return cls.from_mapping(read_toml(path, where), where)

    # ------------------------------------------------------------ what the values imply

    @property
    def tilt_gain(self) -> float:
        """The tilt loops' scale the controller runs with (its default depends on the mode)."""
        if self.controller.tilt_gain is not None:
            return self.controller.tilt_gain
        return REALTIME_TILT_GAIN if self.run.mode == "realtime" else 1.0

    @property
    def pinned(self) -> bool:
        """Whether the run's processes take their CPUs (launch.pin; default: in realtime)."""
        return self.launch.pin if self.launch.pin is not None else self.run.mode == "realtime"

    @property
    def publish_batch(self) -> int:
        """Samples of a 1 kHz channel per put on the bus (its default depends on the mode)."""
        if self.network.publish_batch is not None:
            return self.network.publish_batch
        return PUBLISH_BATCH.get(self.run.mode, 1)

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


def read_toml(path: str | os.PathLike[str], where: str) -> dict[str, object]:
    """A TOML file's document; a file that cannot be read or is not TOML is a one-line
    ValueError that begins with ``where``."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as e:
        raise ValueError(f"{where}: {e.strerror or e}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{where}: not TOML ({' '.join(str(e).split())})") from None


def _sections(doc: object) -> dict[str, Section]:
    """The sections ``doc`` gives, each built (and so checked) from its table."""
    if not isinstance(doc, Mapping):
        raise ConfigError("", f"must be a table of sections ({', '.join(SECTIONS)}), "
                              f"not {type(doc).__name__}")
    out: dict[str, Section] = {}
    for name, values in doc.items():
        if not isinstance(name, str) or name not in SECTIONS:
            raise ConfigError(_name(name), f"unknown section (known: {', '.join(SECTIONS)})")
        kind = SECTIONS[name]
        if not isinstance(values, Mapping):
            raise ConfigError(name, "must be a table", values)
        known = [f.name for f in dataclasses.fields(kind)]
        for k in values:
            if not isinstance(k, str) or k not in known:
                raise ConfigError(f"{name}.{_name(k)}", f"unknown key (known: {', '.join(known)})")
        out[name] = kind(**values)
    return out


def _name(k: object) -> str:
    """A key in an error: as it is when it could be one, else its short repr."""
    if isinstance(k, str) and re.fullmatch(r"[A-Za-z0-9_\-]{1,64}", k):
        return k
    return shown(k)
