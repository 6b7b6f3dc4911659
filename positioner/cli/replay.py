"""``positioner replay FILE.mcap``: a recording's channels back onto Zenoh at recorded timing."""

from __future__ import annotations

import signal
import sys
from collections.abc import Mapping
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn

from . import options as opts
from .errors import fail, user_errors

if TYPE_CHECKING:  # the command imports them when it runs (a fast --help)
    from positioner.datasets.reader import Recording
    from positioner.nodes.replay import ReplayOptions, Selection

DEFAULT_LINGER_S = 10.0


def replay(
    recording: Annotated[Path, typer.Argument(
        help="recording (.mcap, or the .mcap.part of a killed logger)")],
    speed: Annotated[float | None, typer.Option(
        "--speed", help="recorded timing x this: 2 is twice as fast (default 1)")] = None,
    as_fast: Annotated[bool, typer.Option(
        "--max", help="as fast as the subscribers take it (lossless: a logger loses "
                      "nothing)")] = False,
    topics: Annotated[list[str] | None, typer.Option(
        "--topics", help="channels to replay by key suffix, fnmatch patterns (sensors/*, "
                         "events); repeat the option or separate with commas; default: every "
                         "channel but command/*")] = None,
    rig: opts.RigReplay = None,
    as_source: Annotated[bool, typer.Option(
        "--as-source", help="play the source node (sensors, truth, its events, and the "
                            "calibration, also answered to queries) for a live controller "
                            "started with the recorded --experiment and --duration")] = False,
    allow_commands: Annotated[bool, typer.Option(
        "--allow-commands", help="also replay command/* (a stage on this rig would move)")] =
        False,
    listen: opts.ListenReplay = None,
    connect: opts.Connect = None,
    user: opts.UserReplay = None,
    password_file: opts.PasswordFileReplay = None,
    wait_for: opts.WaitForReplay = "",
    wait_timeout: Annotated[float, typer.Option(
        "--wait-timeout", help="s to wait for the --wait-for nodes")] = 30.0,
    linger: Annotated[float | None, typer.Option(
        "--linger", help="after the last message, wait up to this many s for the --wait-for "
                         "nodes to finish (a logger closes its file after run_end) before the "
                         "router goes; default 10 with replay's own router, 0 with "
                         "--connect")] = None,
) -> None:
    """Publish a recording's channels on their keys at the recorded timing x --speed (or as
    fast as possible with --max), so a controller, calibrator, monitor or logger runs on
    recorded data. command/* is not replayed unless --allow-commands."""
    from positioner.bus.security import client_overrides
    from positioner.datasets.channels import check_rig
    from positioner.datasets.reader import Recording
    from positioner.nodes.replay import ReplayOptions, select

    if speed is not None and as_fast:
        raise fail("give --speed or --max, not both")
    if speed is not None and not speed > 0:
        raise fail(f"--speed {speed:g}: must be > 0 (use --max for as fast as possible)")
    if listen and connect:
        raise fail("give --listen (start a router) or --connect (use one), not both")
    if wait_timeout <= 0 or (linger is not None and linger < 0):
        raise fail("--wait-timeout must be > 0 s and --linger >= 0 s")
    names = tuple(w.strip() for w in wait_for.split(",") if w.strip())
    with user_errors():
        if not recording.exists():
            raise ValueError(f"{recording}: no such file")
        overrides = client_overrides(user, password_file)
        rec = Recording(recording)
    try:
        with user_errors():
            sel = select(rec.topics(), topics or (), allow_commands=allow_commands,
                         as_source=as_source)
            out_rig = check_rig(rig) if rig is not None else sel.rig
        _run(rec, sel, out_rig, ReplayOptions(
            speed=None if as_fast else (speed or 1.0), as_source=as_source, wait_for=names,
            wait_timeout_s=wait_timeout,
            linger_s=linger if linger is not None else (0.0 if connect else DEFAULT_LINGER_S)),
            listen, connect, overrides)
    finally:
        rec.close()


def _run(rec: Recording, sel: Selection, rig: str, opt: ReplayOptions, listen: str | None,
         connect: str | None, overrides: Mapping[str, object]) -> None:
    """The replay on Zenoh, once the input is known good: router, session, bar, summary."""
    from positioner.bus.protocol import BusError
    from positioner.bus.router import start_router
    from positioner.bus.zenoh_config import DEFAULT_ENDPOINT, tune_process
    from positioner.bus.zenoh_session import ZenohBus
    from positioner.nodes.replay import run_replay

    console = Console(stderr=True)
    stopped = {"flag": False}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stopped["flag"] = True

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    if sel.skipped_commands:
        print(f"positioner replay: not replaying {', '.join(sel.skipped_commands)} "
              "(commands go out only with --allow-commands)", file=sys.stderr, flush=True)
    if sel.unknown:
        print(f"positioner replay: not replaying {len(sel.unknown)} channels outside the key "
              f"space: {', '.join(sel.unknown)}", file=sys.stderr, flush=True)
    tune_process()
    router = None
    with user_errors(BusError):
        if connect is None:
            endpoint = listen or DEFAULT_ENDPOINT
            router = start_router([endpoint])
            print(f"positioner replay: router listening on {endpoint}", flush=True)
        else:
            endpoint = connect
        try:
            bus = ZenohBus(rig, connect=[endpoint], config_overrides=overrides)
        except BaseException:
            if router is not None:
                router.close()
            raise
    try:
        if opt.as_source:
            # the replay's samples are on the bus: the controller takes the loop through the
            # router (the zenoh link without an endpoint), not a unix socket of a source
            print(f"positioner replay: as the source; run the controller with "
                  f"{_controller_args(rec.metadata())} --rig {rig} --connect {endpoint} "
                  "--loop-link zenoh", flush=True)
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                      TextColumn("{task.completed}/{task.total} messages"),
                      TextColumn("{task.fields[at]:.1f} s recorded"), console=console,
                      transient=True) as bar:
            task = bar.add_task(f"replay {rec.path.name}", total=None, at=0.0)

            def progress(done: int, total: int, at_s: float) -> None:
                bar.update(task, completed=done, total=total, at=at_s)

            with user_errors(BusError):
                stats = run_replay(rec, bus, sel, opt, progress=progress,
                                   stop=lambda: stopped["flag"],
                                   note=lambda text: console.print(f"positioner replay: {text}"))
    except KeyboardInterrupt:
        stats = None
    finally:
        bus.close()
        if router is not None:
            router.close()
    if stats is None:
        print("positioner replay: stopped while waiting for --wait-for nodes", file=sys.stderr)
        raise typer.Exit(130)
    print(stats.summary(), flush=True)
    if stats.stopped:
        raise typer.Exit(130)


def _controller_args(md: dict[str, dict[str, str]]) -> str:
    """The controller options the recorded run had (its schedule comes from them)."""
    run, config = md.get("run", {}), md.get("config", {})
    args = f"--experiment {run.get('experiment') or '<the recorded experiment>'}"
    if config.get("duration_s"):
        args += f" --duration {config['duration_s']}"
    if config.get("decoder"):
        args += f" --decoder {config['decoder']}"
    return args
