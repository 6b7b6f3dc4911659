"""``positioner router``: a Zenoh router in this process, for nodes on several machines."""

from __future__ import annotations

import signal
import sys
import threading
from typing import Annotated

import typer

from .errors import user_errors


def router(
    listen: Annotated[list[str] | None, typer.Option(
        "--listen", help="endpoint to listen on (repeatable); default tcp/127.0.0.1:7447")] = None,
) -> None:
    """Run a Zenoh router until Ctrl-C or SIGTERM (loopback only until authentication is
    configured: listening beyond loopback without credentials is refused)."""
    from positioner.pipelines.zenoh_bus import (
        DEFAULT_ENDPOINT,
        BusError,
        start_router,
        tune_process,
    )

    tune_process()
    endpoints = list(listen or [DEFAULT_ENDPOINT])
    with user_errors(BusError):
        r = start_router(endpoints)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"positioner router listening on {', '.join(endpoints)} (zid {r.zid})", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        r.close()
    sys.exit(0)
