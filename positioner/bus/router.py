"""The Zenoh router: in this process (:class:`Router`, no separate zenohd needed), or the
launcher's, in a process of its own: ``python -m positioner.bus.router SPEC`` (SPEC: JSON
``{"listen": [...], "config": PATH or null, "overrides": {...}}``).

A process of its own, so that zenoh's runtime in it is never a latency-tuned one (a node's,
or that of whoever called the launcher: ``zenoh_config.tune_process``): with zenoh's queued
transport, a receive task blocked pushing into a full queue would hold one of that runtime's
few threads while the task that empties the queue waits for one. And a router that fails
does not take the launcher with it. It prints ``ready`` once it listens, or one
``error: ...`` line; it stops on SIGTERM or SIGINT, or when its parent goes away.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path

from positioner.bus.protocol import BusError, Closing
from positioner.bus.security import RouterConfig, is_local
from positioner.bus.zenoh_config import (
    CLOSE_TIMEOUT_S,
    DEFAULT_ENDPOINT,
    bounded,
    open_session,
    tune_process,
    zenoh_config,
)


class Router(Closing):
    """A zenoh router running inside this process (no separate zenohd needed).

    With a :class:`~positioner.bus.security.RouterConfig` it authenticates its clients
    and enforces the roles; listening beyond loopback is refused unless the config (or
    ``config_overrides``) brings credentials (``transport/auth/...``, TLS) or says
    ``insecure`` (DESIGN.md section 8).
    """

    def __init__(
        self,
        listen: Iterable[str] = (DEFAULT_ENDPOINT,),
        *,
        low_latency: bool = True,
        config_overrides: Mapping[str, object] | None = None,
        config: RouterConfig | None = None,
    ) -> None:
        self.endpoints = list(listen) or list(config.listen if config else [DEFAULT_ENDPOINT])
        overrides: dict[str, object] = {}
        self._secrets: Path | None = None
        problem = exposure_problem(self.endpoints, config, config_overrides or {})
        if problem is not None:
            raise BusError(problem)
        if config is not None:
            config = dataclasses.replace(config, listen=tuple(self.endpoints))
            if any(u.password_file for u in config.users):  # a user/password dictionary
                self._secrets = Path(tempfile.mkdtemp(prefix="positioner-router-"))
            overrides.update(config.overrides(self._secrets))
        overrides.update(config_overrides or {})
        cfg = zenoh_config("router", (), self.endpoints, low_latency=low_latency,
                           overrides=overrides)
        try:
            self._session = open_session(cfg, f"zenoh router on {', '.join(self.endpoints)}")
        except BusError:
            self._cleanup()
            raise
        self._closed = False

    def _cleanup(self) -> None:
        if self._secrets is not None:
            shutil.rmtree(self._secrets, ignore_errors=True)
            self._secrets = None

    @property
    def zid(self) -> str:
        return str(self._session.zid())

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            bounded(self._session.close, CLOSE_TIMEOUT_S, "zenoh router close")
            self._cleanup()


def exposure_problem(endpoints: Iterable[str], config: RouterConfig | None,
                     overrides: Mapping[str, object]) -> str | None:
    """Why a router may not listen on ``endpoints`` (DESIGN.md section 8: beyond loopback only
    with credentials, user/password or TLS, or ``insecure``), or None; asked before anything
    starts (the launcher) as well as by the router itself."""
    endpoints = list(endpoints)
    if config is not None:
        try:
            dataclasses.replace(config, listen=tuple(endpoints)).check_exposure()
        except ValueError as e:
            return str(e)
    secured = any(k.startswith(("transport/auth", "transport/link/tls")) for k in overrides) \
        or (config is not None and (any(u.password_file for u in config.users)
                                    or bool(config.tls)))
    exposed = [e for e in endpoints if not is_local(e)]
    if exposed and not secured and not (config is not None and config.insecure):
        return (f"router would listen beyond loopback on {', '.join(exposed)} without "
                "credentials; configure users (user/password) or TLS, or --insecure")
    return None


def start_router(
    listen: Iterable[str] | None = None,
    *,
    low_latency: bool = True,
    config_overrides: Mapping[str, object] | None = None,
    config: RouterConfig | None = None,
) -> Router:
    """Start an in-process router on ``listen`` (default: the config's endpoints, else
    ``tcp/127.0.0.1:7447``)."""
    return Router(listen or (), low_latency=low_latency,
                  config_overrides=config_overrides, config=config)


READY = "ready"


def main(argv: list[str]) -> int:
    os.environ.pop("ZENOH_RUNTIME", None)  # zenoh reads it when the first session opens
    tune_process(runtime=False)
    spec = json.loads(argv[0])
    try:
        config = RouterConfig.load(spec["config"]) if spec.get("config") else None
        router = start_router(spec["listen"], config=config, low_latency=False,
                              config_overrides=spec.get("overrides") or {})
    except (BusError, ValueError, OSError) as e:
        print(f"error: {e}", flush=True)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    parent = os.getppid()
    print(READY, flush=True)
    try:
        while not stop.wait(0.2):
            if os.getppid() != parent:  # the launcher was killed: nothing to route for
                break
    finally:
        router.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
