"""``positioner node NAME``: one node as its own process."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from .errors import fail, user_errors

NODES = ("source", "controller", "calibrator", "logger")


def node(
    name: Annotated[str, typer.Argument(help="source, controller, calibrator or logger")],
    rig: Annotated[str, typer.Option("--rig", help="rig name in the key space")] = "sim0",
    connect: Annotated[str, typer.Option(
        "--connect", help="router endpoint, e.g. tcp/127.0.0.1:7447")] = "tcp/127.0.0.1:7447",
    experiment: Annotated[str, typer.Option(
        "--experiment", help="experiment or suite (source, controller)")] = "paper",
    duration: Annotated[float | None, typer.Option("--duration", help="override, s")] = None,
    seed: Annotated[int, typer.Option("--seed", help="noise seed (source)")] = 0,
    stage_seed: Annotated[int, typer.Option(
        "--stage-seed", help="the simulated build: its tolerances drawn from this seed "
                             "(source; calibrator: recorded in its records)")] = 0,
    calibrate_first: Annotated[bool, typer.Option(
        "--calibrate-first", help="a suite that asks for it begins with the calibration scan "
                                  "(source, controller)")] = False,
    truth: Annotated[str, typer.Option(
        "--truth", help="on|off: publish truth/pose (source; a real rig cannot)")] = "on",
    mode: Annotated[str, typer.Option(
        "--mode", help="lockstep or realtime (source, controller)")] = "lockstep",
    watchdog_ms: Annotated[float, typer.Option(
        "--watchdog-ms", help="no command for this long -> safe state (source)")] = 20.0,
    wait_for: Annotated[str, typer.Option(
        "--wait-for", help="comma-separated nodes the source waits for before sample 0")] = "",
    decoder: Annotated[str, typer.Option(
        "--decoder", help="paper or quadrature (controller)")] = "quadrature",
    tilt_gain: Annotated[float, typer.Option(
        "--tilt-gain", help="scale of the tilt loops' gains, eqs. 15-16 (controller)")] = 1.0,
    calibration: Annotated[Path | None, typer.Option(
        "--calibration", help="calibration record TOML (controller, calibrator)")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="MCAP file (logger); calibration record TOML (calibrator)")] = None,
    loop: Annotated[str | None, typer.Option(
        "--loop", help="the direct source-controller link: the controller listens on this "
                       "endpoint, the source connects (default: through the router)")] = None,
    records_dir: Annotated[Path | None, typer.Option(
        "--records-dir", help="where the calibrator writes the records it fits")] = None,
    recording: Annotated[str, typer.Option(
        "--recording", help="the run's recording, named in fitted records (calibrator)")] = "",
    epoch_ns: Annotated[int, typer.Option(
        "--epoch-ns", help="wall time of the run's stamp 0 (logger)")] = 0,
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
    from positioner.pipelines import nodes as n
    from positioner.pipelines.zenoh_bus import BusError, ZenohBus, tune_process

    if name not in NODES:
        raise fail(f"unknown node {name!r}; choose one of {', '.join(NODES)}")
    if truth not in ("on", "off"):
        raise fail(f"--truth {truth!r}: choose on or off")
    from positioner.pipelines.security import Credentials, client_overrides

    tune_process()
    with user_errors(BusError):
        auth = client_overrides(user, password_file, tls_ca, tls_cert, tls_key)
        creds = Credentials(auth["transport/auth/usrpwd/user"],
                            auth["transport/auth/usrpwd/password"]) \
            if "transport/auth/usrpwd/user" in auth else None
        bus = ZenohBus(rig, connect=[connect], config_overrides=auth)
    try:
        with user_errors(BusError):
            if name == "source":
                result = n.run_source(bus, n.SourceOptions(
                    experiment, duration, seed, truth == "on", mode, watchdog_ms,
                    wait_for=tuple(w for w in wait_for.split(",") if w), parent=parent,
                    stage_seed=stage_seed, calibrate_first=calibrate_first, loop=loop,
                    credentials=creds))
                print(json.dumps({"loop": result}), flush=True)
            elif name == "controller":
                result = n.run_controller(bus, n.ControllerOptions(
                    experiment, duration, decoder, calibration, parent=parent,
                    tilt_gain=tilt_gain, calibrate_first=calibrate_first, loop=loop,
                    realtime=mode == "realtime", credentials=creds))
                print(json.dumps({"controller": result}), flush=True)
            elif name == "logger":
                if out is None:
                    raise ValueError("the logger needs --out FILE.mcap")
                stats = n.run_logger(bus, n.LoggerOptions(
                    out, epoch_ns, n.metadata_from_file(metadata), parent=parent))
                print(json.dumps({"logger": stats}), flush=True)
            else:
                result = n.run_calibrator(bus, n.CalibratorOptions(
                    calibration, parent=parent, recording=recording, stage_seed=stage_seed,
                    records_dir=records_dir, out=out))
                print(json.dumps({"calibrator": result}), flush=True)
    finally:
        bus.close()
    sys.exit(0)
