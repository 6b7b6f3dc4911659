"""``positioner view``: the running rig, or a recording, in a web page (``positioner/view``)."""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path
from typing import Annotated

import typer

from . import options as opts
from .errors import fail, user_errors

DEFAULT_LISTEN = "127.0.0.1:8765"


def view(
    recording: Annotated[Path | None, typer.Argument(
        help="a recording (.mcap) to play in the page instead of the live bus")] = None,
    listen: opts.ListenView = DEFAULT_LISTEN,
    connect: opts.ConnectMonitor = opts.DEFAULT_CONNECT,
    rig: opts.Rig = opts.DEFAULT_RIG,
    user: opts.UserMonitor = None,
    password_file: opts.PasswordFile = None,
    tls_ca: opts.TlsCa = None,
    tls_cert: opts.TlsCertMonitor = None,
    tls_key: opts.TlsKey = None,
    rerun: Annotated[bool | None, typer.Option(
        "--rerun/--no-rerun", help="Rerun's web viewer under the numbers (plots of every "
                                   "axis, the platen over the magnet matrix); default: on for "
                                   "a recording, off live (see the README: a software-rendered "
                                   "viewer fell a minute behind a live run and slowed the "
                                   "page's updates)")] = None,
    seconds: opts.Seconds = None,
) -> None:
    """Serve a web page of a run: x, y, z, theta, phi, psi (setpoint, estimate and, on the
    simulator, truth), the tracking and decoder errors, the Hall decoder's section, loop
    latency and misses, nodes alive, events, with Rerun's plots below. Live, it is a read-only
    monitor on the router (the same login and role as `positioner monitor`); with a RECORDING
    the page has a play button and a time slider. Everything is served from this machine."""
    from positioner.bus.protocol import BusError
    from positioner.bus.security import Credentials
    from positioner.view.server import ViewServer, is_loopback, parse_listen

    with user_errors():
        host, port = parse_listen(listen)
        if seconds is not None and not seconds > 0:
            raise ValueError(f"--seconds {seconds:g}: must be > 0")
        if recording is not None and not recording.is_file():
            raise ValueError(f"{recording}: no such file")
    login = None
    if not is_loopback(host):
        if user is None or password_file is None:
            raise fail(f"--listen {listen}: beyond loopback the page asks for a login; give "
                       "--user and --password-file (the router's monitor credentials)")
        with user_errors():
            cred = Credentials.from_file(user, password_file)
        login = (cred.user, cred.password)
    from positioner.view.live import LiveView
    from positioner.view.player import RecordingView

    if rerun is None:
        rerun = recording is not None
    source: LiveView | RecordingView | None = None
    bus = relay = None
    try:
        with user_errors(BusError):
            if rerun:
                from positioner.view.rerun_server import RerunServer
                relay = RerunServer()
            url = None if relay is None else relay.url
            if recording is not None:
                source = RecordingView(recording, rerun_url=url)
                what = f"recording {recording}"
            else:
                from positioner.bus.security import client_overrides
                from positioner.bus.zenoh_session import ZenohBus
                auth = client_overrides(user, password_file, tls_ca, tls_cert, tls_key)
                bus = ZenohBus(rig, connect=[connect], config_overrides=auth,
                               low_latency=False)
                source = LiveView(bus, rerun_url=url).start()
                what = f"rig {rig} at {connect}"
            server = ViewServer(source, host, port, login=login,
                                web_viewer_port=None if relay is None else relay.web_port).start()
        print(f"positioner view: {server.url} ({what})", flush=True)
        if relay is not None:
            print(f"positioner view: Rerun's web viewer on 127.0.0.1:{relay.web_port}, its data "
                  f"at {relay.url} (loopback; the page reaches both through its own port)",
                  file=sys.stderr, flush=True)
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        end = None if seconds is None else time.monotonic() + seconds
        while not stop.wait(0.2):
            if end is not None and time.monotonic() >= end:
                break
        server.close()
    finally:
        if source is not None:
            source.close()
        if bus is not None:
            bus.close()
        if relay is not None:
            relay.close()
    print("positioner view: stopped", file=sys.stderr)
