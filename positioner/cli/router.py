"""``positioner router``: a Zenoh router in this process, for nodes on several machines, with
authentication and access control from a config file (``bus/security.py``)."""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Annotated

import typer

from . import options as opts
from .errors import user_errors


def router(
    listen: opts.ListenRouter = None,
    config: opts.ConfigRouter = None,
    insecure: Annotated[bool, typer.Option(
        "--insecure", help="allow listening beyond loopback without credentials (a closed lab "
                           "network only: anyone who reaches it can move the stage)")] = False,
) -> None:
    """Run a Zenoh router until Ctrl-C or SIGTERM. Listening beyond loopback needs credentials
    (users in --config, or TLS with client certificates) or --insecure; with users, monitors are
    read-only and only nodes may command the stage."""
    import dataclasses

    from positioner.bus.protocol import BusError
    from positioner.bus.router import start_router
    from positioner.bus.security import RouterConfig
    from positioner.bus.zenoh_config import lossless_egress, tune_process
    from positioner.datasets.channels import DEFAULT_RIG

    # not the app-runtime handover of a node: with it this router's zenoh work has one thread,
    # and a push waiting for room in a slow peer's queue holds it, so nothing is read from
    # any link (seen: source and controller 1-1.4 MB unsent to a router reading nothing, issue
    # 18's "stall"); see tune_process. The launcher's router (bus/router.py) does the same.
    os.environ.pop("ZENOH_RUNTIME", None)
    tune_process(runtime=False)
    with user_errors(BusError, ValueError):
        cfg = RouterConfig.load(config) if config is not None else RouterConfig()
        if listen:
            cfg = dataclasses.replace(cfg, listen=tuple(listen))
        if insecure:
            cfg = dataclasses.replace(cfg, insecure=True)
        cfg.check_exposure()
        # zenoh's queued transport (congestion control per message), and the rig's nodes
        # (for a router of every rig: sim0's) the only peers a slow reader may hold up
        rigs = [cfg.rig if cfg.rig != "*" else DEFAULT_RIG]
        r = start_router(config=cfg, low_latency=False,
                         config_overrides={"qos/network": lossless_egress(rigs)})
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    roles = ", ".join(f"{u.name} ({u.role})" for u in cfg.users) or "none: open to every client"
    print(f"positioner router listening on {', '.join(r.endpoints)} (zid {r.zid}); "
          f"users: {roles}", flush=True)
    if (warning := cfg.warning()) is not None:
        print(f"positioner router: {warning}", file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        r.close()
    sys.exit(0)
