"""The loop's link between source and controller (DESIGN.md section 4): one protocol, two links.

The loop's two channels (the sensors of sample k to the controller, its currents back) leave
the router: ``unix`` (``bus.unix_link``, an AF_UNIX SOCK_SEQPACKET socket) where source and
controller share a host, the default; ``zenoh``, a direct zenoh peer session (or, without an
endpoint, the router), for a controller on another host. Either way every channel still goes
to the router for the logger and the monitors, from the node's own session.

A :class:`LoopEnd` sends a step's messages and receives the other end's: ``recv`` waits up
to a timeout (None: until something comes or ``wake`` is called from another thread) and
raises :class:`~positioner.bus.unix_link.LinkClosed` when the other end is gone, which only
the unix link can tell at once (the kernel ends the socket of a dead process).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Protocol

from positioner.bus import unix_link
from positioner.bus.protocol import Bus, BusError, Publisher
from positioner.bus.security import Credentials, is_local
from positioner.datasets import channels as ch
from positioner.datasets import events

LINKS = ("unix", "zenoh")
LinkClosed = unix_link.LinkClosed
LinkTimeout = unix_link.LinkTimeout


class LoopEnd(Protocol):
    """One end of the loop link."""

    kind: str  # "unix" or "zenoh"
    direct: bool  # False: the loop goes through the router (its messages are the log's too)

    def send(self, out: ch.Out) -> None:
        """The loop's messages of a step's output (the others are not the link's)."""
        ...

    def recv(self, timeout_s: float | None) -> ch.Out | None:
        """The other end's next messages; None after ``timeout_s`` or a ``wake``."""
        ...

    def wake(self) -> None:
        """End a ``recv`` waiting in another thread."""
        ...

    def stats(self) -> dict[str, float]:
        """What the link measured of itself (the spin's CPU, messages), for the run's end."""
        ...

    def close(self) -> None: ...


def default_socket(rig: str) -> Path:
    """Where two nodes started by hand on one host meet: a directory of this user's own."""
    return Path(tempfile.gettempdir()) / f"positioner-{os.getuid()}" / rig / unix_link.SOCKET_NAME


def _private_parent(path: Path) -> list[Path]:
    """The socket's directory, mode 0700, made where missing; the directories it made."""
    made = []
    for d in (path.parent.parent, path.parent):
        if not d.exists():
            d.mkdir(mode=0o700)
            made.append(d)
    path.parent.chmod(0o700)
    return made


class UnixListening:
    """The controller's side before the source connects: ``accept`` gives its end."""

    def __init__(self, path: Path, spin_us: float) -> None:
        self._made = _private_parent(path)
        with contextlib.suppress(FileNotFoundError):
            path.unlink()  # a socket left by a killed run: nobody listens on it
        self._listener = unix_link.UnixLoopListener(path, spin_us)

    def accept(self, timeout_s: float) -> UnixEnd:
        """The end of the source that connected (:class:`LinkTimeout` after ``timeout_s``).
        The socket's file and the directories made for it go at once: a connection needs
        neither, and a process killed later leaves nothing behind."""
        end = UnixEnd(self._listener.accept(timeout_s))
        self.close()
        return end

    def close(self) -> None:
        self._listener.close()
        for d in reversed(self._made):  # what it made, where nothing else is in it now
            with contextlib.suppress(OSError):
                d.rmdir()


class UnixEnd:
    """The unix link's end (``bus.unix_link``) as a :class:`LoopEnd`."""

    kind = "unix"
    direct = True

    def __init__(self, end: unix_link.UnixLoopEnd) -> None:
        self._end = end

    def send(self, out: ch.Out) -> None:
        self._end.send(out)

    def recv(self, timeout_s: float | None) -> ch.Out | None:
        return self._end.recv(timeout_s)

    def wake(self) -> None:
        self._end.wake()

    def stats(self) -> dict[str, float]:
        e = self._end
        return {"sent": e.sent, "received": e.received,
                "spin_cpu_s": round(e.spent_spinning_ns * 1e-9, 6)}

    def close(self) -> None:
        self._end.close()


def unix_connect(path: Path, spin_us: float, timeout_s: float) -> UnixEnd:
    return UnixEnd(unix_link.connect(path, spin_us, timeout_s))


class ZenohEnd:
    """The loop over zenoh: a direct peer session with ``endpoint`` (DESIGN.md section 4),
    or without one through the node's own session to the router. The link follows the
    router's rules (section 8): loopback or a unix socket, or else credentials: the listener
    then admits only the user the nodes logged in as.

    ``counts``: the node's count of what it put on the router, which this adds to when the
    loop goes through the router. A wait with a timeout blocks in the subscription and a
    timer thread wakes it (a timed receive polls: tens of microseconds a sample, and the CPU
    taken from the other end)."""

    kind = "zenoh"

    def __init__(self, bus: Bus, endpoint: str | None, channels: tuple[ch.Channel, ...],
                 inbox: str, wake: ch.Channel, *, connect: bool,
                 credentials: Credentials | None = None,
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
        self._pubs = {c.suffix: self.bus.publisher(c) for c in channels}
        self._inbox = self.bus.subscribe(inbox, capacity=4096)
        self._wake_key = wake.suffix
        self._waker = self.bus.publisher(wake)
        self._alarm = _Alarm(self._waker)
        self._channels = {c.suffix: c for c in (ch.HALL, ch.LASER, ch.CURRENTS)}

    def send(self, out: ch.Out) -> None:
        for channel, payload in out:
            pub = self._pubs.get(channel.suffix)
            if pub is not None:
                pub.put(payload)
                if self._counts is not None:
                    self._counts.add(channel.suffix)

    def recv(self, timeout_s: float | None) -> ch.Out | None:
        ticket = None if timeout_s is None else \
            self._alarm.set(time.monotonic_ns() + int(timeout_s * 1e9))
        while True:
            m = self._inbox.recv(None)
            if m is None:
                return None
            suffix = m.key.split("/", 2)[-1]
            if suffix == self._wake_key:
                if ticket is not None and not self._alarm.rang(ticket) and m.payload != b"!":
                    continue  # a wake-up left over from an earlier wait
                return None
            channel = self._channels.get(suffix)
            if channel is not None:
                out = [(channel, m.payload)]
                out += [(c, x.payload) for x in self._inbox.drain()
                        if (c := self._channels.get(x.key.split("/", 2)[-1])) is not None]
                return out

    def wake(self) -> None:
        with contextlib.suppress(BusError):
            self._waker.put(b"!")  # "!": from ``wake``, not the alarm

    def stats(self) -> dict[str, float]:
        return {}

    def close(self) -> None:
        self._alarm.close()
        if self.direct:
            self.bus.close()
        if self._secrets is not None:
            shutil.rmtree(self._secrets, ignore_errors=True)


class _Alarm(threading.Thread):
    """Wakes a blocking receive at a deadline: ``set`` arms it and returns a ticket,
    ``rang(ticket)`` tells whether that arming has fired."""

    def __init__(self, pub: Publisher) -> None:
        super().__init__(daemon=True, name="loop-alarm")
        self.pub = pub
        self.cv = threading.Condition()
        self.deadline_ns = 0
        self.ticket = 0
        self.rung = 0
        self.closed = False
        self.start()

    def set(self, deadline_ns: int) -> int:
        with self.cv:
            self.ticket += 1
            self.deadline_ns = deadline_ns
            self.cv.notify()
            return self.ticket

    def rang(self, ticket: int) -> bool:
        return self.rung >= ticket

    def close(self) -> None:
        with self.cv:
            self.closed = True
            self.cv.notify()

    def run(self) -> None:
        while True:
            with self.cv:
                while not self.closed and self.rung >= self.ticket:
                    self.cv.wait(0.1)
                if self.closed:
                    return
                deadline, ticket = self.deadline_ns, self.ticket
            left = deadline - time.monotonic_ns()
            if left > 0:
                time.sleep(left * 1e-9)
            with self.cv:
                if self.closed:  # the link (and this publisher) may be gone by now
                    return
                if self.ticket != ticket:  # re-armed meanwhile
                    continue
                self.rung = ticket
            with contextlib.suppress(BusError):  # closed meanwhile
                self.pub.put(b"{}")
