"""The launcher's router, in a process of its own: ``python -m positioner.bus.router
SPEC`` (SPEC: JSON ``{"listen": [...], "config": PATH or null, "overrides": {...}}``).

A process of its own, so that zenoh's runtime in it is never a latency-tuned one (a node's,
or that of whoever called the launcher: ``zenoh_bus.tune_process``): with zenoh's queued
transport, a receive task blocked pushing into a full queue would hold one of that runtime's
few threads while the task that empties the queue waits for one. And a router that fails
does not take the launcher with it. It prints ``ready`` once it listens, or one
``error: ...`` line; it stops on SIGTERM or SIGINT, or when its parent goes away.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading

READY = "ready"


def main(argv: list[str]) -> int:
    os.environ.pop("ZENOH_RUNTIME", None)  # zenoh reads it when the first session opens
    from positioner.bus.protocol import BusError
    from positioner.bus.security import RouterConfig
    from positioner.bus.zenoh_session import start_router, tune_process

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
