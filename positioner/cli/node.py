"""``positioner node NAME``: one node as its own process.

The launcher starts every node with ``--config FILE``, the run's config it wrote once
(``run.config.RunConfig``). Started by hand (a rig PC, a logging box), a node takes its
settings as options instead; they build the same config, checked in the same place."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from .errors import fail, user_errors
from .run_config import build, on_off, refused

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"

# config key -> option, for errors (``run.out`` is the logger's --out, the calibrator's
# --recording)
FLAGS = {
    "run.target": "--experiment", "run.duration_s": "--duration", "run.seed": "--seed",
    "run.stage_seed": "--stage-seed", "run.truth": "--truth", "run.mode": "--mode",
    "run.decoder": "--decoder", "run.rig": "--rig", "run.out": "--out",
    "source.watchdog_ms": "--watchdog-ms", "source.wait_for": "--wait-for",
    "controller.wait_for": "--wait-for", "calibration.wait_for": "--wait-for",
    "controller.tilt_gain": "--tilt-gain", "calibration.record": "--calibration",
    "calibration.out": "--out", "calibration.records_dir": "--records-dir",
    "logger.epoch_ns": "--epoch-ns", "logger.metadata": "--metadata",
    "network.connect": "--connect", "network.loop": "--loop", "network.user": "--user",
    "network.password_file": "--password-file", "network.tls_ca": "--tls-ca",
    "network.tls_cert": "--tls-cert", "network.tls_key": "--tls-key",
    "launch.parent": "--parent",
}


def node(
    name: Annotated[str, typer.Argument(help="source, controller, calibrator or logger")],
    config: Annotated[Path | None, typer.Option(
        "--config", help="the run's config (TOML, as the launcher writes it): every setting "
                         "of the node; the options below are for a node started by "
                         "hand")] = None,
    rig: Annotated[str | None, typer.Option(
        "--rig", help="rig name in the key space (default sim0)")] = None,
    connect: Annotated[str | None, typer.Option(
        "--connect", help=f"router endpoint (default {DEFAULT_CONNECT})")] = None,
    experiment: Annotated[str | None, typer.Option(
        "--experiment", help="experiment or suite (source, controller; default paper)")] = None,
    duration: Annotated[float | None, typer.Option("--duration", help="override, s")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="noise seed (source)")] = None,
    stage_seed: Annotated[int | None, typer.Option(
        "--stage-seed", help="the simulated build: its tolerances drawn from this seed "
                             "(source; calibrator: recorded in its records)")] = None,
    calibrate_first: Annotated[bool, typer.Option(
        "--calibrate-first", help="a suite that asks for it begins with the calibration scan "
                                  "(source, controller)")] = False,
    truth: Annotated[str | None, typer.Option(
        "--truth", help="on|off: publish truth/pose (source; a real rig cannot)")] = None,
    mode: Annotated[str | None, typer.Option(
        "--mode", help="lockstep (default) or realtime (source, controller)")] = None,
    watchdog_ms: Annotated[float | None, typer.Option(
        "--watchdog-ms", help="no command for this long -> safe state (source; default "
                              "20)")] = None,
    wait_for: Annotated[str | None, typer.Option(
        "--wait-for", help="comma-separated nodes this node waits for: the source before sample "
                           "0, the controller and the calibrator before their first put")] = None,
    decoder: Annotated[str | None, typer.Option(
        "--decoder", help="paper or quadrature (controller; default quadrature)")] = None,
    tilt_gain: Annotated[float | None, typer.Option(
        "--tilt-gain", help="scale of the tilt loops' gains, eqs. 15-16 (controller; default "
                            "1, 0.3 in realtime)")] = None,
    calibration: Annotated[Path | None, typer.Option(
        "--calibration", help="calibration record TOML (controller, calibrator)")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="MCAP file (logger); calibration record TOML (calibrator)")] = None,
    loop: Annotated[str | None, typer.Option(
        "--loop", help="the direct source-controller link: the controller listens on this "
                       "endpoint, the source connects (default: through the router)")] = None,
    records_dir: Annotated[Path | None, typer.Option(
        "--records-dir", help="where the calibrator writes the records it fits")] = None,
    recording: Annotated[Path | None, typer.Option(
        "--recording", help="the run's recording, named in fitted records (calibrator)")] = None,
    epoch_ns: Annotated[int | None, typer.Option(
        "--epoch-ns", help="wall time of the run's stamp 0 (logger)")] = None,
    metadata: Annotated[Path | None, typer.Option(
        "--metadata", help="JSON file of run metadata records (logger)")] = None,
    user: Annotated[str | None, typer.Option(
        "--user", help="Zenoh user name, for a router that asks for credentials")] = None,
    password_file: Annotated[Path | None, typer.Option(
        "--password-file", help="file whose first line is the password of --user")] = None,
    tls_ca: Annotated[Path | None, typer.Option(
        "--tls-ca", help="tls/ endpoints: the CA that signed the router's certificate")] = None,
    tls_cert: Annotated[Path | None, typer.Option(
        "--tls-cert", help="tls/ endpoints: this node's certificate (mTLS)")] = None,
    tls_key: Annotated[Path | None, typer.Option(
        "--tls-key", help="tls/ endpoints: the key of --tls-cert")] = None,
    parent: Annotated[str | None, typer.Option(
        "--parent", help="exit when this node's liveliness token goes away")] = None,
) -> None:
    """Run one node of the pipeline in this process."""

    from positioner.bus.protocol import BusError
    from positioner.bus.zenoh_config import tune_process
    from positioner.bus.zenoh_session import ZenohBus
    from positioner.run.config import ConfigError, RunConfig

    options = {"--rig": rig, "--connect": connect, "--experiment": experiment,
               "--duration": duration, "--seed": seed, "--stage-seed": stage_seed,
               "--calibrate-first": calibrate_first or None, "--truth": truth, "--mode": mode,
               "--watchdog-ms": watchdog_ms, "--wait-for": wait_for, "--decoder": decoder,
               "--tilt-gain": tilt_gain, "--calibration": calibration, "--out": out,
               "--loop": loop, "--records-dir": records_dir, "--recording": recording,
               "--epoch-ns": epoch_ns, "--metadata": metadata, "--user": user,
               "--password-file": password_file, "--tls-ca": tls_ca, "--tls-cert": tls_cert,
               "--tls-key": tls_key, "--parent": parent}
    flags = FLAGS | ({"run.out": "--recording"} if name == "calibrator" else {})
    if config is not None:
        extra = [k for k, v in options.items() if v is not None]
        if extra:
            raise fail(f"--config {config} holds every setting of the run: drop "
                       f"{', '.join(extra)}")
        with user_errors():
            cfg = RunConfig.read(config)
    else:
        if out is not None and name not in ("logger", "calibrator"):
            raise fail("--out names the logger's recording or the calibrator's record")
        if recording is not None and name != "calibrator":
            raise fail("--recording applies to the calibrator")
        waits = None if wait_for is None else [w for w in wait_for.split(",") if w]
        cfg = build({
            "run": {"target": experiment, "duration_s": duration, "seed": seed,
                    "stage_seed": stage_seed, "calibrate_first": calibrate_first,
                    "truth": on_off("--truth", truth), "mode": mode or "lockstep",
                    "decoder": decoder, "rig": rig,
                    "out": out if name == "logger" else recording},
            "source": {"watchdog_ms": watchdog_ms, "wait_for": waits if name == "source"
                       else None},
            "controller": {"tilt_gain": tilt_gain, "wait_for": waits if name == "controller"
                           else None},
            "calibration": {"wait_for": waits if name == "calibrator" else None,
                            "record": calibration, "records_dir": records_dir,
                            "out": out if name == "calibrator" else None},
            "logger": {"epoch_ns": epoch_ns, "metadata": metadata},
            "network": {"connect": connect or DEFAULT_CONNECT, "loop": loop, "user": user,
                        "password_file": password_file, "tls_ca": tls_ca,
                        "tls_cert": tls_cert, "tls_key": tls_key},
            "launch": {"parent": parent},
        }, flags)
    try:
        cfg.require_node(name)
    except ConfigError as e:
        raise (refused(e, flags) if config is None
               else fail(str(e.at(f"run config {config}")))) from None
    from positioner.bus.security import Credentials, client_overrides
    from positioner.nodes.calibrator import run_calibrator
    from positioner.nodes.controller import run_controller
    from positioner.nodes.logger import RecordingError, run_logger
    from positioner.nodes.source import run_source

    tune_process()
    net = cfg.network
    assert net.endpoint is not None
    with user_errors(BusError):
        auth = client_overrides(net.user, net.password_file, net.tls_ca, net.tls_cert,
                                net.tls_key)
        creds = Credentials(auth["transport/auth/usrpwd/user"],
                            auth["transport/auth/usrpwd/password"]) \
            if "transport/auth/usrpwd/user" in auth else None
        bus = ZenohBus(cfg.run.rig, connect=[net.endpoint], config_overrides=auth)
    try:
        with user_errors(BusError, RecordingError):
            if name == "source":
                result = run_source(bus, cfg, creds)
                print(json.dumps({"loop": result}), flush=True)
            elif name == "controller":
                result = run_controller(bus, cfg, creds)
                print(json.dumps({"controller": result}), flush=True)
            elif name == "logger":
                print(json.dumps({"logger": run_logger(bus, cfg)}), flush=True)
            else:
                print(json.dumps({"calibrator": run_calibrator(bus, cfg)}), flush=True)
    finally:
        bus.close()
    sys.exit(0)
