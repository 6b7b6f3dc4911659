"""The run config (issue 11): one frozen, validated configuration that the launcher writes once
and every node reads. A bad value is refused in one line naming its key (DESIGN.md section 8:
"unknown or ill-typed config keys ... a clear one-line error"), and nothing else is raised."""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from positioner.control.settings import DECODER_NAMES, TILT_GAIN_RANGE
from positioner.launch.launcher import login, node_config
from positioner.run.config import (
    MODES,
    SECTIONS,
    ConfigError,
    NetworkSettings,
    RunConfig,
    RunSpec,
    SourceSettings,
)
from positioner.run.sections import PUBLISH_BATCH

FIELDS = [(name, f.name) for name, kind in SECTIONS.items()
          for f in dataclasses.fields(kind)]  # type: ignore[arg-type]
NUMBERS = ["run.seed", "run.stage_seed", "run.duration_s", "source.watchdog_ms",
           "controller.tilt_gain", "logger.epoch_ns"]
INTEGERS = ["run.seed", "run.stage_seed", "logger.epoch_ns"]
FLAGS = ["run.truth", "run.calibrate_first", "launch.direct", "launch.pin"]


def refusal(doc: Any) -> str:
    """The one line ``from_mapping`` refuses ``doc`` with (any other exception fails)."""
    with pytest.raises(ConfigError) as info:
        RunConfig.from_mapping(doc)
    text = str(info.value)
    assert len(text.splitlines()) == 1, text
    assert text.startswith("run config: "), text
    return text


def at(key: str, value: Any) -> dict[str, dict[str, Any]]:
    section, name = key.split(".")
    return {section: {name: value}}


def full() -> RunConfig:
    """A config with every section set away from its defaults."""
    return RunConfig.from_mapping({
        "run": {"target": "step-x", "seed": 7, "decoder": "paper", "duration_s": 1.5,
                "rig": "rig-2", "out": "runs/a.mcap", "truth": False, "mode": "realtime",
                "stage_seed": 3, "calibrate_first": True},
        "source": {"watchdog_ms": 35.0, "wait_for": ["logger", "controller"]},
        "controller": {"tilt_gain": 0.4},
        "calibration": {"record": "c/r.toml", "records_dir": "c", "out": "fit.toml"},
        "logger": {"epoch_ns": 1_700_000_000_000_000_000, "metadata": "m.json"},
        "network": {"connect": "tcp/10.0.0.2:7447", "router_config": "router.toml",
                    "user": "rig", "password_file": "rig.pw", "tls_ca": "ca.pem",
                    "tls_cert": "me.pem", "tls_key": "me.key",
                    "loop": "unixsock-stream//tmp/x/loop.sock", "loop_link": "zenoh",
                    "loop_spin_us": 50.0},
        "launch": {"parent": "launcher", "direct": False, "pin": False},
    })


# ------------------------------------------------------------------------- round trips


def test_defaults_are_the_runs_of_the_cli_defaults() -> None:
    cfg = RunConfig()
    assert cfg.run == RunSpec() and cfg.run.target == "paper" and cfg.run.seed == 0
    assert cfg.run.decoder == "quadrature" and cfg.source.watchdog_ms == 20.0
    assert RunConfig.from_mapping({}) == cfg


@pytest.mark.parametrize("cfg", [RunConfig(), full()], ids=["defaults", "full"])
def test_mapping_and_file_round_trips(cfg: RunConfig, tmp_path: Path) -> None:
    assert RunConfig.from_mapping(cfg.to_mapping()) == cfg
    path = cfg.write(tmp_path / "run.toml")
    assert RunConfig.read(path) == cfg
    assert not [p for p in tmp_path.iterdir() if p.name != "run.toml"]  # no temporary left


def test_values_are_normalised() -> None:
    cfg = full()
    assert cfg.run.out == Path("runs/a.mcap") and cfg.network.password_file == Path("rig.pw")
    assert cfg.source.wait_for == ("logger", "controller")  # a list becomes a tuple
    assert isinstance(RunConfig.from_mapping(at("source.watchdog_ms", 30)).source.watchdog_ms,
                      float)  # TOML's 30 is an integer


def test_the_config_is_frozen() -> None:
    cfg = full()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.run.seed = 1  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.run = RunSpec()  # type: ignore[misc]
    assert hash(cfg) == hash(full())


def test_python_constructors_are_checked_in_the_same_place() -> None:
    with pytest.raises(ConfigError, match=r"run\.seed = -1: must be >= 0"):
        RunSpec("hold", seed=-1)
    with pytest.raises(ConfigError, match=r"source\.watchdog_ms = 0: must be 1 to 10000"):
        SourceSettings(watchdog_ms=0)
    with pytest.raises(ConfigError, match="network.listen"):
        RunConfig(RunSpec("hold"), network=NetworkSettings(listen="tcp/127.0.0.1:1"))


def test_updated_checks_anew() -> None:
    cfg = RunConfig.from_mapping({"run": {"mode": "lockstep"}})
    assert cfg.updated({"run": {"seed": 4}}).run.seed == 4
    assert "run.seed" in str(pytest.raises(ConfigError, cfg.updated, {"run": {"seed": -4}}).value)
    assert "nope" in str(pytest.raises(ConfigError, cfg.updated, {"nope": {}}).value)


def test_the_tilt_gain_defaults_by_mode() -> None:
    lock = RunConfig.from_mapping({"run": {"mode": "lockstep"}})
    real = RunConfig.from_mapping({"run": {"mode": "realtime"}})
    assert lock.tilt_gain == 1.0 and real.tilt_gain == 0.3
    assert real.updated({"controller": {"tilt_gain": 1.2}}).tilt_gain == 1.2


def test_the_publish_batch_defaults_by_mode_and_a_given_one_wins() -> None:
    """Lockstep batches its puts (a simulation run for speed); realtime keeps a message per
    sample on each channel's own key for whoever watches the rig live (DESIGN.md section 3)."""
    lock = RunConfig.from_mapping({"run": {"mode": "lockstep"}})
    real = RunConfig.from_mapping({"run": {"mode": "realtime"}})
    assert PUBLISH_BATCH["lockstep"] > 1
    assert (lock.publish_batch, real.publish_batch) == (PUBLISH_BATCH["lockstep"], 1)
    assert real.updated({"network": {"publish_batch": 5}}).publish_batch == 5
    assert lock.updated({"network": {"publish_batch": 1}}).publish_batch == 1
    with pytest.raises(ConfigError, match="network.publish_batch"):
        lock.updated({"network": {"publish_batch": 0}})


def test_realtime_runs_pinned_by_default_lockstep_when_asked() -> None:
    lock = RunConfig.from_mapping({"run": {"mode": "lockstep"}})
    real = RunConfig.from_mapping({"run": {"mode": "realtime"}})
    assert (lock.pinned, real.pinned) == (False, True)
    assert lock.updated({"launch": {"pin": True}}).pinned
    assert not real.updated({"launch": {"pin": False}}).pinned


# ----------------------------------------------------------------------------- refusals


@pytest.mark.parametrize("doc, needle", [
    ({"nope": {}}, "run config: nope: unknown section (known: run, source"),
    ({"run": {"sed": 1}}, "run config: run.sed: unknown key (known: target, seed"),
    ({"run": 3}, "run config: run = 3: must be a table"),
    ([1, 2], "run config: must be a table of sections"),
    (at("source.watchdog_ms", -1), "run config: source.watchdog_ms = -1: must be 1 to 10000"),
    (at("source.watchdog_ms", "20"), "source.watchdog_ms = '20': must be a number"),
    (at("source.watchdog_ms", True), "source.watchdog_ms = True: must be a number"),
    (at("source.watchdog_ms", math.nan), "source.watchdog_ms = nan: must be a finite number"),
    (at("run.duration_s", math.inf), "run.duration_s = inf: must be a finite number"),
    (at("run.duration_s", 0), "run.duration_s = 0: must be > 0 and <= 3600"),
    (at("run.seed", 1.0), "run.seed = 1.0: must be an integer"),
    (at("run.seed", 2**63), "run.seed = 9223372036854775808: must be <= 9223372036854775807"),
    (at("run.stage_seed", -1), "run.stage_seed = -1: must be >= 0"),
    (at("run.truth", "on"), "run.truth = 'on': must be true or false"),
    (at("run.decoder", "best"), "run.decoder = 'best': choose one of paper, quadrature"),
    (at("run.mode", "fast"), "run.mode = 'fast': choose one of in-process, lockstep, realtime"),
    (at("run.rig", "a/b"), "run.rig = 'a/b': must be 1-64 letters, digits"),
    (at("run.rig", "sim0\n"), "run.rig = 'sim0\\n'"),
    (at("run.out", "x.json"), "run.out = 'x.json': must be a .mcap file"),
    (at("run.target", ""), "run.target = '': must be a non-empty string"),
    (at("calibration.record", "r.json"), "calibration.record = 'r.json': must be a .toml"),
    (at("controller.tilt_gain", 3), "controller.tilt_gain = 3: must be 0.05 to 2"),
    (at("network.listen", "localhost:7447"), "network.listen = 'localhost:7447': must be an"),
    (at("source.wait_for", "logger"), "source.wait_for = 'logger': must be a list of node"),
    (at("source.wait_for", ["logger", "logger"]), "'logger']: names a node twice"),
    (at("run.seed", 10**5000), "run.seed = <an integer of 16610 bits>: must be <= "),
    (at("source.wait_for", [10**5000]), "wait_for = <a list holding a huge integer>: must be"),
    (at("launch.parent", "mum"), "launch.parent = 'mum': choose one of source"),
    ({"network": {"listen": "tcp/127.0.0.1:1", "connect": "tcp/127.0.0.1:2"},
      "run": {"mode": "lockstep"}}, "network.connect = 'tcp/127.0.0.1:2': give network.listen"),
    ({"network": {"user": "rig"}}, "run config: network.user and network.password_file go"),
    ({"network": {"tls_cert": "c.pem", "tls_key": "k.pem"}}, "tls_cert needs network.tls_ca"),
    (at("network.listen", "tcp/127.0.0.1:1"), "'tcp/127.0.0.1:1': an in-process run has no"),
    (at("controller.tilt_gain", 0.3), "controller.tilt_gain = 0.3: applies to the Zenoh"),
    (at("network.loop_link", "shm"), "network.loop_link = 'shm': choose one of unix, zenoh"),
    (at("network.loop_spin_us", 5000), "network.loop_spin_us = 5000: must be 0 to 1000"),
    ({"network": {"loop": "tcp/127.0.0.1:9"}}, "network.loop = 'tcp/127.0.0.1:9': is the zenoh"),
    ({"network": {"loop_link": "zenoh", "loop_socket": "/tmp/x.sock"}},
     "network.loop_socket = '/tmp/x.sock': is the unix link's socket"),
])
def test_each_refusal_is_one_line_naming_the_key(doc: Any, needle: str) -> None:
    text = refusal(doc)
    assert needle in text, text


def test_a_file_refusal_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text("[controller]\ntilt_gain = nan\n")
    with pytest.raises(ConfigError) as info:
        RunConfig.read(path)
    assert str(info.value) == (f"run config {path}: controller.tilt_gain = nan: must be a "
                               "finite number")
    path.write_text("[run\n")
    with pytest.raises(ValueError, match=rf"^run config {path}: not TOML \(.*\)$"):
        RunConfig.read(path)
    with pytest.raises(ValueError, match="No such file"):
        RunConfig.read(tmp_path / "none.toml")


def test_a_command_line_spells_the_keys_as_its_options() -> None:
    with pytest.raises(ConfigError) as info:
        RunConfig.from_mapping({"network": {"listen": "tcp/a:1", "connect": "tcp/b:2"},
                                "run": {"mode": "lockstep"}})
    flags = {"network.listen": "--listen", "network.connect": "--connect"}
    assert info.value.text(spell=lambda k: flags.get(k, k), show=str) == (
        "--connect tcp/b:2: give --listen (start a router) or --connect (use one), not both")


def test_nodes_refuse_what_they_cannot_run() -> None:
    inproc = RunConfig.from_mapping(at("run.out", "x.mcap"))
    with pytest.raises(ConfigError, match="run.mode = 'in-process': the Zenoh pipeline"):
        inproc.require_node("source")
    lock = RunConfig.from_mapping({"run": {"mode": "lockstep"}})
    with pytest.raises(ConfigError, match="network.connect: a node needs the router"):
        lock.require_node("controller")
    routed = lock.updated(at("network.connect", "tcp/127.0.0.1:7447"))
    with pytest.raises(ConfigError, match="run.out: the logger needs the recording"):
        routed.require_node("logger")
    routed.require_node("source")


# ------------------------------------------------------------- the launched run's config


def test_the_launcher_writes_one_config_every_node_runs(tmp_path: Path) -> None:
    """What the launcher resolved goes into the nodes' config; the password stays in its
    file (only the file is named)."""
    (tmp_path / "rig.pw").write_text("s3cret-pw\n")
    router = tmp_path / "router.toml"
    router.write_text('[[users]]\nname = "rig"\nrole = "node"\npassword_file = "rig.pw"\n')
    cfg = RunConfig.from_mapping({"run": {"target": "hold", "mode": "realtime"},
                                  "network": {"router_config": str(router)}})
    _, user, password_file = login(cfg)
    assert user == "rig" and password_file == tmp_path / "rig.pw"
    nodes = node_config(cfg, endpoint="tcp/127.0.0.1:7000", recording=tmp_path / "r.mcap",
                        workdir=tmp_path, start_ns=5, metadata=tmp_path / "metadata.json",
                        login=(user, password_file))
    for name in ("source", "controller", "calibrator", "logger"):
        nodes.require_node(name)
    assert nodes.network.listen == "tcp/127.0.0.1:7000" and nodes.network.user == "rig"
    # the loop's link (issue 16): the unix socket in the run's private directory by default,
    # the zenoh peer link on a unix socket there when asked
    assert nodes.network.loop_link == "unix" and nodes.network.loop is None
    assert nodes.network.loop_socket == tmp_path / "loop.sock"
    zen = node_config(cfg.updated({"network": {"loop_link": "zenoh"}}),
                      endpoint="tcp/127.0.0.1:7000", recording=tmp_path / "r.mcap",
                      workdir=tmp_path, start_ns=5, metadata=tmp_path / "metadata.json")
    assert zen.network.loop == f"unixsock-stream/{tmp_path / 'loop.sock'}"
    assert zen.network.loop_socket is None
    assert nodes.controller.tilt_gain == 0.3 and nodes.launch.parent == "launcher"
    assert nodes.run.out == tmp_path / "r.mcap" and nodes.logger.epoch_ns == 5
    written = nodes.write(tmp_path / "run.toml")
    assert "s3cret-pw" not in written.read_text()
    assert RunConfig.read(written) == nodes


def test_a_router_config_without_a_node_login_is_refused(tmp_path: Path) -> None:
    (tmp_path / "a.pw").write_text("pw\n")
    router = tmp_path / "router.toml"
    router.write_text('[[users]]\nname = "alice"\nrole = "monitor"\npassword_file = "a.pw"\n')
    cfg = RunConfig.from_mapping({"run": {"mode": "lockstep"},
                                  "network": {"router_config": str(router)}})
    with pytest.raises(ValueError, match="no user with role node"):
        login(cfg)


# ------------------------------------------------------------------ properties (hypothesis)

SCALARS = (st.none() | st.booleans() | st.integers() | st.floats()
           | st.text(max_size=12))
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=3)
                      | st.dictionaries(st.text(max_size=6), inner, max_size=3), max_leaves=6)
PRINTABLE = st.text(st.characters(  # what str.isprintable() takes
    codec="utf-8", exclude_categories=("Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp", "Zs"),
    include_characters=" "), min_size=1, max_size=20)
ENDPOINTS = st.builds("tcp/{}:{}".format, st.sampled_from(["127.0.0.1", "localhost", "rig"]),
                      st.integers(1, 65535))


def _path(suffix: str = "") -> st.SearchStrategy[str]:
    return PRINTABLE.map(lambda p: f"{p}x{suffix}")  # "x": "/.json" is a dotfile, no .json


@st.composite
def valid_configs(draw: st.DrawFn) -> dict[str, dict[str, Any]]:
    mode = draw(st.sampled_from(MODES))
    pipeline = mode != "in-process"
    opt = st.none
    doc: dict[str, dict[str, Any]] = {
        "run": {"target": draw(PRINTABLE), "seed": draw(st.integers(0, 2**63 - 1)),
                "decoder": draw(st.sampled_from(DECODER_NAMES)),
                "duration_s": draw(opt() | st.floats(1e-6, 3600.0)),
                "rig": draw(st.from_regex(r"[A-Za-z0-9_\-]{1,64}", fullmatch=True)),
                "out": draw(opt() | _path(".mcap")), "truth": draw(st.booleans()),
                "mode": mode, "stage_seed": draw(st.integers(0, 2**63 - 1)),
                "calibrate_first": draw(st.booleans())},
        "source": {"watchdog_ms": draw(st.floats(1.0, 10_000.0)),
                   "wait_for": draw(st.lists(st.sampled_from(["calibrator", "logger",
                                                              "controller"]), unique=True))},
        "controller": {"tilt_gain": draw(opt() | st.floats(*TILT_GAIN_RANGE))
                       if pipeline else None,
                       "wait_for": draw(st.lists(st.sampled_from(["calibrator", "logger"]),
                                                 unique=True))},
        "calibration": {"wait_for": draw(st.lists(st.sampled_from(["logger", "controller"]),
                                                  unique=True)),
                        "record": draw(opt() | _path(".toml")),
                        "records_dir": draw(opt() | _path()), "out": draw(opt() | _path(".toml"))},
        "logger": {"epoch_ns": draw(st.integers(0, 2**63 - 1)),
                   "metadata": draw(opt() | _path(".json"))},
        "network": {},
        "launch": {"parent": draw(opt() | st.just("launcher")), "direct": draw(st.booleans()),
                   "pin": draw(st.booleans())},
    }
    if pipeline:
        doc["network"][draw(st.sampled_from(["listen", "connect"]))] = draw(ENDPOINTS)
        if draw(st.booleans()):
            doc["network"] |= {"user": "rig", "password_file": draw(_path())}
    return doc


@given(valid_configs())
@settings(max_examples=150, suppress_health_check=[HealthCheck.too_slow])
def test_property_valid_configs_round_trip(doc: dict[str, dict[str, Any]]) -> None:
    cfg = RunConfig.from_mapping(doc)
    assert RunConfig.from_mapping(cfg.to_mapping()) == cfg


@given(doc=valid_configs())
@settings(max_examples=40, deadline=None,  # fsync on a shared machine takes what it takes
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
def test_property_valid_configs_round_trip_through_the_file(
        doc: dict[str, dict[str, Any]], tmp_path: Path) -> None:
    cfg = RunConfig.from_mapping(doc)
    assert RunConfig.read(cfg.write(tmp_path / "run.toml")) == cfg


@given(st.sampled_from(FIELDS), VALUES)
@settings(max_examples=400)
def test_property_any_value_is_taken_or_refused_in_one_line_naming_its_key(
        where: tuple[str, str], value: Any) -> None:
    """Whatever a key holds, it is accepted (and then round-trips), or refused with one line
    that names the key: never another exception."""
    section, name = where
    try:
        cfg = RunConfig.from_mapping({section: {name: value}})
    except ValueError as e:
        assert isinstance(e, ConfigError)
        text = str(e)
        assert len(text.splitlines()) == 1 and f"{section}.{name}" in text, text
    else:
        assert RunConfig.from_mapping(cfg.to_mapping()) == cfg


@given(st.sampled_from(NUMBERS), st.sampled_from([math.nan, math.inf, -math.inf])
       | st.floats(min_value=1e19) | st.floats(max_value=-1e-9))
def test_property_nan_inf_and_out_of_range_numbers_are_refused(key: str, value: float) -> None:
    text = refusal(at(key, value))
    assert key in text, text


@given(st.sampled_from(INTEGERS), st.integers(max_value=-1) | st.integers(min_value=2**63)
       | st.floats(allow_nan=False, allow_infinity=False))
def test_property_integers_out_of_range_or_not_integers_are_refused(key: str,
                                                                   value: Any) -> None:
    text = refusal(at(key, value))
    assert key in text, text


@given(st.sampled_from(FIELDS), st.one_of(st.lists(SCALARS, max_size=2),
                                          st.dictionaries(st.text(max_size=3), SCALARS,
                                                          max_size=2)))
def test_property_containers_are_refused_where_a_scalar_belongs(where: tuple[str, str],
                                                                value: Any) -> None:
    section, name = where
    assume(name != "wait_for")
    text = refusal({section: {name: value}})
    assert f"{section}.{name}" in text, text


@given(st.sampled_from(NUMBERS + FLAGS), st.text(max_size=8) | st.lists(st.integers()))
def test_property_wrong_types_are_refused(key: str, value: Any) -> None:
    text = refusal(at(key, value))
    assert key in text, text


@given(st.sampled_from([None, *SECTIONS]), st.text(max_size=20))
def test_property_unknown_keys_are_refused_naming_them(section: str | None, key: str) -> None:
    if section is None:
        assume(key not in SECTIONS)
        doc: dict[str, Any] = {key: {}}
    else:
        assume(key not in {f.name for f in dataclasses.fields(SECTIONS[section])})
        doc = {section: {key: 1}}
    text = refusal(doc)
    shown = key if re.fullmatch(r"[A-Za-z0-9_\-]+", key) else repr(key)  # as is, or quoted
    assert shown[:40] in text, text  # a long repr is cut short


@given(VALUES)
def test_property_any_document_is_taken_or_refused_in_one_line(doc: Any) -> None:
    try:
        RunConfig.from_mapping(doc)
    except ValueError as e:
        assert isinstance(e, ConfigError) and len(str(e).splitlines()) == 1, str(e)
