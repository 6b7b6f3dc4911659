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

from . import options as opts
from .errors import fail, user_errors
from .run_config import build, on_off, refused

# config key -> option, for errors (``run.out`` is the logger's --out, the calibrator's
# --recording)
FLAGS = {
    "run.target": "--experiment", "run.duration_s": "--duration", "run.seed": "--seed",
    "run.stage_seed": "--stage-seed", "run.truth": "--truth", "run.mode": "--mode",
    "run.decoder": "--decoder", "run.rig": "--rig", "run.out": "--out",
    "run.rig_driver": "--rig-driver",
    "source.watchdog_ms": "--watchdog-ms", "source.wait_for": "--wait-for",
    "controller.wait_for": "--wait-for", "calibration.wait_for": "--wait-for",
    "controller.tilt_gain": "--tilt-gain", "calibration.record": "--calibration",
    "calibration.out": "--out", "calibration.records_dir": "--records-dir",
    "logger.epoch_ns": "--epoch-ns", "logger.metadata": "--metadata",
    "network.connect": "--connect", "network.loop": "--loop", "network.user": "--user",
    "network.loop_link": "--loop-link", "network.loop_socket": "--loop-socket",
    "network.loop_spin_us": "--loop-spin-us", "network.publish_batch": "--publish-batch",
    "network.password_file": "--password-file", "network.tls_ca": "--tls-ca",
    "network.tls_cert": "--tls-cert", "network.tls_key": "--tls-key",
    "launch.parent": "--parent",
}


def node(
    ctx: typer.Context,
    name: Annotated[str, typer.Argument(help="source, controller, calibrator or logger")],
    config: opts.ConfigNode = None,
    rig: opts.RigNode = None,
    rig_driver: opts.RigDriverNode = None,
    connect: opts.ConnectNode = None,
    experiment: opts.ExperimentNode = None,
    duration: opts.DurationNode = None,
    seed: opts.SeedNode = None,
    stage_seed: opts.StageSeedNode = None,
    calibrate_first: Annotated[bool, typer.Option(
        "--calibrate-first", help="a suite that asks for it begins with the calibration scan "
                                  "(source, controller)")] = False,
    truth: opts.TruthNode = None,
    mode: opts.ModeNode = None,
    watchdog_ms: opts.WatchdogNode = None,
    wait_for: opts.WaitForNode = None,
    decoder: opts.DecoderNode = None,
    tilt_gain: opts.TiltGainNode = None,
    calibration: opts.CalibrationNode = None,
    out: opts.OutNode = None,
    loop: Annotated[str | None, typer.Option(
        "--loop", help="the direct source-controller link: the controller listens on this "
                       "endpoint, the source connects (default: through the router)")] = None,
    loop_link: opts.LoopLinkNode = None,
    loop_socket: opts.LoopSocketNode = None,
    loop_spin_us: opts.LoopSpinUs = None,
    publish_batch: opts.PublishBatch = None,
    records_dir: Annotated[Path | None, typer.Option(
        "--records-dir", help="where the calibrator writes the records it fits")] = None,
    recording: opts.RecordingNode = None,
    epoch_ns: Annotated[int | None, typer.Option(
        "--epoch-ns", help="wall time of the run's stamp 0 (logger)")] = None,
    metadata: Annotated[Path | None, typer.Option(
        "--metadata", help="JSON file of run metadata records (logger)")] = None,
    user: opts.UserNode = None,
    password_file: opts.PasswordFile = None,
    tls_ca: opts.TlsCa = None,
    tls_cert: opts.TlsCertNode = None,
    tls_key: opts.TlsKey = None,
    parent: Annotated[str | None, typer.Option(
        "--parent", help="exit when this node's liveliness token goes away")] = None,
) -> None:
    """Run one node of the pipeline in this process."""

    from positioner.bus.protocol import BusError
    from positioner.bus.zenoh_config import node_zid, tune_process
    from positioner.bus.zenoh_session import ZenohBus
    from positioner.run.config import ConfigError, RunConfig

    flags = FLAGS | ({"run.out": "--recording"} if name == "calibrator" else {})
    if config is not None:
        extra = _given_besides_config(ctx)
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
                    "decoder": decoder, "rig": rig, "rig_driver": rig_driver,
                    "out": out if name == "logger" else recording},
            "source": {"watchdog_ms": watchdog_ms, "wait_for": waits if name == "source"
                       else None},
            "controller": {"tilt_gain": tilt_gain, "wait_for": waits if name == "controller"
                           else None},
            "calibration": {"wait_for": waits if name == "calibrator" else None,
                            "record": calibration, "records_dir": records_dir,
                            "out": out if name == "calibrator" else None},
            "logger": {"epoch_ns": epoch_ns, "metadata": metadata},
            "network": {"connect": connect or opts.DEFAULT_CONNECT, "loop": loop,
                        "loop_link": loop_link or ("zenoh" if loop else None),
                        "loop_socket": loop_socket, "loop_spin_us": loop_spin_us,
                        "publish_batch": publish_batch, "user": user,
                        "password_file": password_file, "tls_ca": tls_ca,
                        "tls_cert": tls_cert, "tls_key": tls_key},
            "launch": {"parent": parent},
        }, flags)
    try:
        cfg.require_node(name)
    except ConfigError as e:
        raise (refused(e, flags) if config is None
               else fail(str(e.at(f"run config {config}")))) from None
    from positioner.nodes import realtime as rt

    if cfg.pinned:  # the imports and the kernels' load on any CPU ...
        rt.unpin()
    from positioner.bus.security import Credentials, client_overrides

    # this node's module only: the logger never loads numba, nor the calibrator the loop's
    # controller (a launched run starts four of these on two CPUs)
    errors: tuple[type[Exception], ...] = (BusError,)
    if name == "source":
        from positioner.nodes.source import run_source
    elif name == "controller":
        from positioner.nodes.controller import run_controller
    elif name == "logger":
        from positioner.nodes.logger import RecordingError, run_logger
        errors += (RecordingError,)
    else:
        from positioner.nodes.calibrator import run_calibrator

    if cfg.pinned and name in ("logger", "calibrator"):
        rt.pin(rt.OTHER_CPU)  # ... then off the loop's CPU, zenoh's threads with them
    tune_process()
    net = cfg.network
    assert net.endpoint is not None
    with user_errors(BusError):
        auth = client_overrides(net.user, net.password_file, net.tls_ca, net.tls_cert,
                                net.tls_key)
        login, password = (auth.get(f"transport/auth/usrpwd/{k}") for k in ("user", "password"))
        creds = Credentials(login, password) \
            if isinstance(login, str) and isinstance(password, str) else None
        # the node's own zid: routers send it every sample, whoever else is slow
        try:
            bus = ZenohBus(cfg.run.rig, connect=[net.endpoint],
                           config_overrides={**auth, "id": node_zid(cfg.run.rig, name)})
        except BusError as e:
            if "Unable to connect" not in str(e):
                raise
            raise BusError(f"{e}; or a {name} of rig {cfg.run.rig!r} is on that router "
                           "already (one per rig and router)") from None
    try:
        with user_errors(*errors):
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


def _given_besides_config(ctx: typer.Context) -> list[str]:
    """The options given beside --config, in the command's order (a flag given as off and an
    option left out are None or False: not given)."""
    return [p.opts[0] for p in ctx.command.params
            if p.param_type_name == "option" and p.name != "config"
            and ctx.params.get(p.name or "") is not None
            and ctx.params.get(p.name or "") is not False]
