"""The sections of the run config (``[run]``, ``[source]``, ... ``[launch]``): one frozen
dataclass each, every field with the check (``checks.py``) that refuses a bad value when the
section is built, from a file, a mapping or Python. The whole config, its file and the rules
between sections are in ``config.py``."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

from positioner.bus.loop_link import LINKS as LOOP_LINKS
from positioner.bus.security import ENDPOINT_RE, credential_problem
from positioner.control.settings import DECODER_NAMES, TILT_GAIN_RANGE
from positioner.datasets import channels as ch
from positioner.run import checks

if TYPE_CHECKING:
    from positioner.run.experiments import Experiment

__all__ = ["MODES", "REALTIME_TILT_GAIN", "CalibrationSettings", "ConfigError",
           "ControllerSettings", "LaunchSettings", "LoggerSettings", "NetworkSettings",
           "Plain", "RunSpec", "Section", "SourceSettings"]

MODES = ("in-process", "lockstep", "realtime")
# the tilt loops' scale in realtime, where the sample-to-command latency is several times the
# modelled 0.2 ms (see control.controller.ControllerConfig)
REALTIME_TILT_GAIN = 0.3
WATCHDOG_MS = (1.0, 10_000.0)  # assumed: from one sample period to 10 s
_NOTHING = object()

# a value as the config's file holds it (paths as strings, lists)
Plain = str | int | float | bool | list[str] | None


class ConfigError(ValueError):
    """A refused run config value: one line naming the key (``section.field``).

    ``why`` may name other keys as ``{section.field}``; :meth:`text` spells them (and the key)
    through ``spell``, so a command line can name its options instead."""

    def __init__(self, key: str, why: str, value: object = _NOTHING,
                 where: str = "run config") -> None:
        self.key, self.why, self.value, self.where = key, why, value, where
        super().__init__(self.text())

    def text(self, spell: Callable[[str], str] = str,
             show: Callable[[object], str] | None = None) -> str:
        why = re.sub(r"\{([a-z_]+\.[a-z_]+)\}", lambda m: spell(m.group(1)), self.why)
        if not self.key or (self.value is _NOTHING and f"{{{self.key}}}" in self.why):
            return why  # the reason names the key
        what = spell(self.key)
        if self.value is not _NOTHING:
            what += f" = {shown(self.value)}" if show is None else f" {show(self.value)}"
        return f"{what}: {why}"

    def __str__(self) -> str:
        return f"{self.where}: {self.text()}"

    def at(self, where: str) -> ConfigError:
        return ConfigError(self.key, self.why, self.value, where)


def shown(v: object) -> str:
    """A value in an error: its repr, on one line and short."""
    try:
        text = repr(v)
    except ValueError:  # an int beyond str()'s digit limit
        text = (f"<an integer of {v.bit_length()} bits>" if isinstance(v, int)
                else f"<a {type(v).__name__} holding a huge integer>")
    text = " ".join(text.splitlines())
    return text if len(text) <= 80 else text[:77] + "..."


def checked(check: checks.Check[object]) -> dict[str, checks.Check[object]]:
    """A field's metadata: the check that refuses a bad value (and turns a good one into the
    field's type: a path string into a Path, a list into a tuple)."""
    return {"check": check}


@dataclass(frozen=True)
class Section:
    """A frozen section: every field checked (and normalised) when it is built."""

    SECTION: ClassVar[str]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            try:
                good = f.metadata["check"](v)
            except checks.Bad as e:
                raise ConfigError(f"{self.SECTION}.{f.name}", e.why, v) from None
            object.__setattr__(self, f.name, good)
        self._cross()

    def _cross(self) -> None:
        """Checks between the section's fields."""

    def to_mapping(self) -> dict[str, Plain]:
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}


def _plain(v: object) -> Plain:
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, tuple):
        return [str(x) for x in v]
    if v is None or isinstance(v, str | int | float):  # a bool is an int
        return v
    raise TypeError(f"a config value of type {type(v).__name__}")  # pragma: no cover


RUNS_DIR = Path("runs")  # where a run's recording goes unless it is given one (and its catalog)
_SEED = checks.integer(0, checks.MAX_SEED)
_ENDPOINT = checks.optional(checks.pattern(ENDPOINT_RE,
                                           'an endpoint such as "tcp/127.0.0.1:7447"'))
_SOME_PATH = checks.optional(checks.path())
_TOML = checks.optional(checks.path(".toml"))
# a rig driver (nodes.rig): the name of one in the entry-point group positioner.rigs, or the
# module:Class path of one not installed as a package
RIG_DRIVER_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}|[A-Za-z_][\w.]*:[A-Za-z_]\w*")


@dataclass(frozen=True)
class RunSpec(Section):
    """What to run: the experiment or suite, the seeds, the decoder, the recording."""

    SECTION: ClassVar[str] = "run"
    # experiment or suite name, or a TOML path
    target: str = field(default="paper", metadata=checked(checks.text))
    seed: int = field(default=0, metadata=checked(_SEED))
    decoder: str = field(default="quadrature", metadata=checked(checks.choice(DECODER_NAMES)))
    # the experiment's length instead of its file's (checked as the file's is)
    duration_s: float | None = field(default=None, metadata=checked(
        checks.optional(checks.DURATION_S)))
    rig: str = field(default=ch.DEFAULT_RIG, metadata=checked(checks.rig))
    out: Path | None = field(default=None, metadata=checked(checks.optional(checks.path(".mcap"))))
    truth: bool = field(default=True, metadata=checked(checks.flag))
    mode: str = field(default="in-process", metadata=checked(checks.choice(MODES)))
    # the simulated build (stage.build)
    stage_seed: int = field(default=0, metadata=checked(_SEED))
    # a suite that asks for it begins with the calibration scan (no record was given)
    calibrate_first: bool = field(default=False, metadata=checked(checks.flag))
    # the rig's I/O (nodes.rig): the simulator, or a lab's DAQ driver
    rig_driver: str = field(default="sim", metadata=checked(checks.pattern(
        RIG_DRIVER_RE, "a rig driver's name (entry-point group positioner.rigs) or a "
                       "module:Class path")))

    def experiments(self) -> tuple[str, list[Experiment]]:
        from positioner.run.schedule import load_run

        return load_run(self.target, self.duration_s, self.calibrate_first)

    def output_path(self, name: str, runs_dir: Path = RUNS_DIR) -> Path:
        if self.out is not None:
            return Path(self.out)
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
        return runs_dir / f"{name}-{stamp}.mcap"


@dataclass(frozen=True)
class SourceSettings(Section):
    SECTION: ClassVar[str] = "source"
    # no command for this long -> safe state
    watchdog_ms: float = field(default=20.0, metadata=checked(checks.number(*WATCHDOG_MS)))
    # the nodes the source waits for before sample 0
    wait_for: tuple[str, ...] = field(default=(), metadata=checked(checks.names))


@dataclass(frozen=True)
class ControllerSettings(Section):
    SECTION: ClassVar[str] = "controller"
    # None: 1 (the paper's eqs. 15-16) in lockstep, REALTIME_TILT_GAIN in realtime
    tilt_gain: float | None = field(default=None, metadata=checked(
        checks.optional(checks.number(*TILT_GAIN_RANGE))))
    # the nodes the controller waits for before its first event (the logger: an event put
    # before the logger subscribed would be in no recording)
    wait_for: tuple[str, ...] = field(default=(), metadata=checked(checks.names))


@dataclass(frozen=True)
class CalibrationSettings(Section):
    SECTION: ClassVar[str] = "calibration"
    # the record to decode with; None: the datasheet's
    record: Path | None = field(default=None, metadata=checked(_TOML))
    # where the calibrator writes the records it fits ... or this one file
    records_dir: Path | None = field(default=None, metadata=checked(_SOME_PATH))
    out: Path | None = field(default=None, metadata=checked(_TOML))
    # the nodes the calibrator waits for before it puts its record (the logger: a record put
    # for a monitor that came first would be in no recording)
    wait_for: tuple[str, ...] = field(default=(), metadata=checked(checks.names))


@dataclass(frozen=True)
class LoggerSettings(Section):
    SECTION: ClassVar[str] = "logger"
    # wall time of the run's stamp 0; 0: the logger's start
    epoch_ns: int = field(default=0, metadata=checked(_SEED))
    # run metadata records (JSON) the logger writes into the MCAP
    metadata: Path | None = field(default=None,
                                  metadata=checked(checks.optional(checks.path(".json"))))
    # where the chunk a full disk refused goes, as a recording of its own (default: the
    # system's temporary directory; a launched run: its scratch directory, kept on failure)
    rescue_dir: Path | None = field(default=None, metadata=checked(checks.optional(checks.path())))
    # where the logger leaves the report of the recording it finalised (a launched run: a
    # file of its scratch directory), so that the launcher's summary does not measure the
    # file again
    report_to: Path | None = field(default=None, metadata=checked(checks.optional(checks.path())))


# a put per sample costs the nodes 40-120 us of a 1 kHz loop's CPU (2026-12-19); 20 samples a
# put take lockstep over the unix link from 1.8x to 6.6x, 50 from 7.7x to 8.5x on a quiet
# machine (2026-12-20 05:21, 100: 8.9x; a killed node loses its batch in progress, 50 ms of
# the run, which the fault tests bound at 200 ms). The default by mode: lockstep, a
# simulation run for its speed, batches; realtime, the rig that people and their scripts watch
# live, keeps a message per sample on each channel's own key (DESIGN.md section 3), at a cost
# the 1 ms tick can carry. A batch waits at most 20 ms (nodes.shell.Outbox).
PUBLISH_BATCH = {"lockstep": 50, "realtime": 1}


@dataclass(frozen=True)
class NetworkSettings(Section):
    SECTION: ClassVar[str] = "network"
    listen: str | None = field(default=None, metadata=checked(_ENDPOINT))
    connect: str | None = field(default=None, metadata=checked(_ENDPOINT))
    # users, roles and TLS of the router a run starts; with --connect, the nodes' login
    router_config: Path | None = field(default=None, metadata=checked(_TOML))
    # what the nodes log in as: a name and the file whose first line is the password
    user: str | None = field(default=None, metadata=checked(checks.optional(checks.NAME)))
    password_file: Path | None = field(default=None, metadata=checked(_SOME_PATH))
    tls_ca: Path | None = field(default=None, metadata=checked(_SOME_PATH))
    tls_cert: Path | None = field(default=None, metadata=checked(_SOME_PATH))
    tls_key: Path | None = field(default=None, metadata=checked(_SOME_PATH))
    # the loop's link (DESIGN.md section 4): "unix", a socket (source and controller on one
    # host), or "zenoh": a peer link on network.loop (the controller listens), else the router
    loop_link: str = field(default="unix", metadata=checked(checks.choice(LOOP_LINKS)))
    # the zenoh link's endpoint (the controller listens); None: through the router
    loop: str | None = field(default=None, metadata=checked(_ENDPOINT))
    # the unix link's socket, in a directory of this user's own (None: one per rig in the
    # system's temporary directory)
    loop_socket: Path | None = field(default=None, metadata=checked(_SOME_PATH))
    # the unix link's wait: a non-blocking receive spun this long before sleeping in poll
    loop_spin_us: float = field(default=0.0, metadata=checked(checks.number(0.0, 1000.0)))
    # samples of a 1 kHz channel per put on the bus (DESIGN.md section 3: a batch on
    # <channel>/batch, unpacked for every subscriber); 1: a message per sample on the channel;
    # None: by the run's mode (PUBLISH_BATCH; RunConfig.publish_batch)
    publish_batch: int | None = field(default=None, metadata=checked(
        checks.optional(checks.integer(1, 1000))))

    def _cross(self) -> None:
        if self.loop is not None and self.loop_link != "zenoh":
            raise ConfigError("network.loop", "is the zenoh link's endpoint: give "
                              '{network.loop_link} = "zenoh" with it', self.loop)
        if self.loop_socket is not None and self.loop_link != "unix":
            raise ConfigError("network.loop_socket", "is the unix link's socket: drop it or "
                              'give {network.loop_link} = "unix"', str(self.loop_socket))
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
class LaunchSettings(Section):
    SECTION: ClassVar[str] = "launch"
    # the nodes exit when this liveliness token goes away (the launcher's)
    parent: str | None = field(default=None, metadata=checked(checks.optional(checks.choice(
        ch.NODE_NAMES))))
    # the launcher puts the loop's link in the run's directory (network.loop_socket, or with
    # the zenoh link network.loop on a unix socket there)
    direct: bool = field(default=True, metadata=checked(checks.flag))
    # the loop's source and controller on one CPU, the launcher (and the router in it), the
    # logger and the calibrator on the other; None: in realtime only (RunConfig.pinned).
    # Lockstep pinned (true; the nodes pin, nothing more) was 0.84-1.17x as fast by the load,
    # 0.95x at load 1-3, with lockstep misses once (2026-12-20): a pinned pair cannot leave a
    # busy CPU
    pin: bool | None = field(default=None, metadata=checked(checks.optional(checks.flag)))
