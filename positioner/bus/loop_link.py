"""The loop's link between source and controller (DESIGN.md section 4)."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from positioner.bus.protocol import Bus, BusError
from positioner.bus.security import Credentials, is_local
from positioner.datasets import channels as ch
from positioner.datasets import events


class LoopLink:
    """The loop's two channels (samples to the controller, commands back to the source).

    With an endpoint they go over a direct zenoh link between the two (DESIGN.md section 4: a
    peer session, over a unix socket where both run on one host), and the router still gets
    them for the logger and monitors from a second put on the node's router session. Without
    one they go through the router. ``put`` sends what of a node's output belongs on the loop
    (its ``channels``); ``inbox`` receives the other node's.

    The link follows the router's rules (DESIGN.md section 8): loopback or a unix socket, or
    else credentials: the listener then admits only the user the nodes logged in as.

    ``counts``: the node's count of what it put on the router, which this adds to when the
    loop goes through the router."""

    def __init__(self, bus: Bus, endpoint: str | None, channels: tuple[ch.Channel, ...],
                 inbox: str, *, connect: bool, credentials: Credentials | None = None,
                 counts: events.Counts | None = None) -> None:
        from positioner.bus.zenoh_session import ZenohBus

        self.direct = endpoint is not None
        self._counts = None if self.direct else counts
        self.bus: Bus = bus
        self._secrets: Path | None = None
        if endpoint is not None:
            overrides: dict[str, object] = {}
            if not is_local(endpoint):
                if credentials is None:
                    raise BusError(f"the direct loop link on {endpoint} is beyond loopback: it "
                                   "needs credentials (--user/--password-file)")
                overrides = credentials.overrides()
                if not connect:
                    self._secrets = Path(tempfile.mkdtemp(prefix="positioner-loop-"))
                    users = self._secrets / "users.txt"
                    users.write_text(f"{credentials.user}:{credentials.password}\n")
                    users.chmod(0o600)
                    overrides["transport/auth/usrpwd/dictionary_file"] = str(users)
            self.bus = ZenohBus(bus.rig, mode="peer", connect=[endpoint] if connect else [],
                                listen=[] if connect else [endpoint],
                                config_overrides=overrides)
        self._suffixes = {c.suffix for c in channels}
        self._pubs = {c.suffix: self.bus.publisher(c) for c in channels}
        self.inbox = self.bus.subscribe(inbox, capacity=4096)

    def put(self, out: ch.Out) -> None:
        for channel, payload in out:
            if channel.suffix in self._suffixes:
                self._pubs[channel.suffix].put(payload)
                if self._counts is not None:
                    self._counts.add(channel.suffix)

    def close(self) -> None:
        if self.direct:
            self.bus.close()
        if self._secrets is not None:
            shutil.rmtree(self._secrets, ignore_errors=True)

