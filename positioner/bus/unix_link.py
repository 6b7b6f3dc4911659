"""The loop link on one host: an AF_UNIX SOCK_SEQPACKET socket between source and controller.

Why a socket of its own (DESIGN.md section 4): a zenoh-python round trip is 110-400 us here
(the binding's thread hand-offs and the GIL), a unix socketpair's ~14 us. SEQPACKET keeps
message boundaries (one datagram per step), needs no dependency, and the kernel ends the
connection when a process dies, so a killed peer is an end of file at once.

Who may connect: the socket sits in a private directory (mode 0700) that the listener makes,
and the listener checks the connecting process's uid (SO_PEERCRED): nobody else on the host
can inject currents, the rule the router's access control keeps for the bus.

A datagram holds the messages of one step, each framed ``[channel tag: 1 byte][length: 4
bytes, little-endian][payload]``; the tags are the loop's channels (:data:`LOOP_CHANNELS`).

Waiting is spin-then-block: ``recv`` tries a non-blocking receive for ``spin_us``, then
sleeps in ``poll`` on the socket and a wake-up pipe (``wake`` from another thread ends the
wait); without a spin it polls first (a failed receive costs a system call and an exception).
The CPU the spinning costs is counted (``spent_spinning_ns``).
"""

from __future__ import annotations

import errno
import os
import select
import shutil
import socket
import struct
import tempfile
import time
from pathlib import Path

from positioner.bus.protocol import BusError
from positioner.datasets import channels as ch

# the loop's channels, by their one-byte tag on the link
LOOP_CHANNELS: tuple[ch.Channel, ...] = (ch.HALL, ch.LASER, ch.CURRENTS)
_TAG = {c.suffix: i for i, c in enumerate(LOOP_CHANNELS)}
_FRAME = struct.Struct("<BI")
MAX_DATAGRAM = 1 << 16  # far above one step's messages (~300 B)
SOCKET_NAME = "loop.sock"
_SO_PEERCRED = getattr(socket, "SO_PEERCRED", 17)  # Linux
_UCRED = struct.Struct("3i")  # pid, uid, gid
ACCEPT_TIMEOUT_S = 30.0


class LinkClosed(BusError):
    """The other end of the loop link went away (its process ended or closed it)."""


class LinkTimeout(BusError):
    """No peer connected to the listener in time."""


def pack(out: ch.Out) -> bytes:
    """The loop messages of ``out`` as one datagram (others are skipped)."""
    parts = []
    for channel, payload in out:
        tag = _TAG.get(channel.suffix)
        if tag is not None:
            parts.append(_FRAME.pack(tag, len(payload)))
            parts.append(payload)
    return b"".join(parts)


def unpack(datagram: bytes) -> ch.Out:
    """The messages of one datagram; a malformed one is a BusError that says where."""
    out: ch.Out = []
    at, n = 0, len(datagram)
    while at < n:
        if n - at < _FRAME.size:
            raise BusError(f"loop link: a frame header cut at byte {at} of {n}")
        tag, size = _FRAME.unpack_from(datagram, at)
        at += _FRAME.size
        if tag >= len(LOOP_CHANNELS) or at + size > n:
            raise BusError(f"loop link: bad frame (tag {tag}, {size} bytes) at byte {at}")
        out.append((LOOP_CHANNELS[tag], datagram[at:at + size]))
        at += size
    return out


class UnixLoopEnd:
    """One end of the link: ``send`` a step's messages, ``recv`` the other end's."""

    def __init__(self, sock: socket.socket, spin_us: float = 0.0,
                 owned_dir: Path | None = None) -> None:
        self._sock = sock
        self._sock.setblocking(False)
        self.spin_ns = int(spin_us * 1e3)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._poll = select.poll()
        self._poll.register(self._sock.fileno(), select.POLLIN | select.POLLHUP | select.POLLERR)
        self._poll.register(self._wake_r, select.POLLIN)
        self._dir = owned_dir
        self.closed = False
        self.peer_gone = False
        self.spent_spinning_ns = 0  # CPU the spin-then-block wait cost
        self.sent = 0
        self.received = 0

    def send(self, out: ch.Out) -> None:
        data = pack(out)
        if not data:
            return
        try:
            self._sock.send(data)
        except BlockingIOError:  # the peer is not reading (stopped): wait for room, bounded
            _, w, _ = select.select([], [self._sock], [], 1.0)
            if not w:
                raise BusError("loop link: the other end has not read for 1 s") from None
            self._sock.send(data)
        except (BrokenPipeError, ConnectionResetError):
            self.peer_gone = True
            raise LinkClosed("loop link: the other end went away") from None
        self.sent += 1

    def _take(self) -> ch.Out | None:
        try:
            data = self._sock.recv(MAX_DATAGRAM)
        except BlockingIOError:
            return None
        except ConnectionResetError:
            data = b""
        if not data:
            self.peer_gone = True
            raise LinkClosed("loop link: the other end went away")
        self.received += 1
        return unpack(data)

    def recv(self, timeout_s: float | None = None) -> ch.Out | None:
        """The next datagram's messages; None when ``timeout_s`` passed or ``wake`` was
        called. The other end gone: :class:`LinkClosed`."""
        if self.spin_ns > 0:
            t0 = time.monotonic_ns()
            end = t0 + self.spin_ns
            while True:
                got = self._take()
                now = time.monotonic_ns()
                if got is not None or now >= end:
                    self.spent_spinning_ns += now - t0
                    if got is not None:
                        return got
                    break
            if timeout_s is not None:
                timeout_s = max(0.0, timeout_s - self.spin_ns * 1e-9)
        ms = -1 if timeout_s is None else max(0, int(timeout_s * 1e3 + 0.999))
        while True:
            try:
                ready = self._poll.poll(ms)
            except InterruptedError:
                continue
            break
        for fd, _ in ready:
            if fd == self._wake_r:
                self._drain_wake()
                return None
        return self._take() if ready else None

    def wake(self) -> None:
        """End a ``recv`` waiting in another thread (it returns None)."""
        try:
            os.write(self._wake_w, b"\0")
        except (BlockingIOError, OSError):
            pass  # a wake-up is pending already, or the end is closed

    def _drain_wake(self) -> None:
        try:
            while os.read(self._wake_r, 64):
                pass
        except (BlockingIOError, OSError):
            pass

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for close in (self._sock.close, lambda: os.close(self._wake_r),
                      lambda: os.close(self._wake_w)):
            try:
                close()
            except OSError:
                pass
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)


def private_dir(prefix: str = "positioner-loop-") -> Path:
    """A directory only this user can enter (mode 0700), for the link's socket."""
    d = Path(tempfile.mkdtemp(prefix=prefix))
    d.chmod(0o700)
    return d


def peer_uid(sock: socket.socket) -> int:
    """The uid of the process at the other end of a unix socket (SO_PEERCRED)."""
    creds = sock.getsockopt(socket.SOL_SOCKET, _SO_PEERCRED, _UCRED.size)
    return int(_UCRED.unpack(creds)[1])


class UnixLoopListener:
    """The listening end (the controller's): a socket in a private directory; ``accept``
    admits one peer of this user's uid and returns its end."""

    def __init__(self, path: Path | None = None, spin_us: float = 0.0) -> None:
        self._owned = path is None
        directory = private_dir() if path is None else path.parent
        if not self._owned:
            _check_private(directory)
        self.path = directory / SOCKET_NAME if path is None else path
        self.spin_us = spin_us
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._sock.bind(str(self.path))
            self._sock.listen(1)
        except OSError as e:
            self._sock.close()
            raise BusError(f"loop link: cannot listen on {self.path}: {e.strerror}") from None

    def accept(self, timeout_s: float = ACCEPT_TIMEOUT_S) -> UnixLoopEnd:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise LinkTimeout(f"loop link: no peer connected to {self.path} within "
                                  f"{timeout_s:g} s")
            r, _, _ = select.select([self._sock], [], [], min(left, 0.2))
            if not r:
                continue
            conn, _ = self._sock.accept()
            uid = peer_uid(conn)
            if uid != os.getuid():  # another user: refused, and the wait goes on
                conn.close()
                continue
            return UnixLoopEnd(conn, self.spin_us)

    def close(self) -> None:
        self._sock.close()
        try:
            self.path.unlink()
        except OSError:
            pass
        if self._owned:
            shutil.rmtree(self.path.parent, ignore_errors=True)


def connect(path: Path, spin_us: float = 0.0, timeout_s: float = ACCEPT_TIMEOUT_S
            ) -> UnixLoopEnd:
    """The connecting end (the source's): waits for the listener's socket to appear."""
    deadline = time.monotonic() + timeout_s
    while True:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.connect(str(path))
            return UnixLoopEnd(sock, spin_us)
        except OSError as e:
            sock.close()
            if e.errno not in (errno.ENOENT, errno.ECONNREFUSED) or \
                    time.monotonic() > deadline:
                raise BusError(f"loop link: cannot connect to {path}: {e.strerror}") from None
            time.sleep(0.01)


def _check_private(directory: Path) -> None:
    st = directory.stat()
    if st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise BusError(f"loop link: {directory} must be this user's own, mode 0700 "
                       f"(is {st.st_mode & 0o777:o})")
