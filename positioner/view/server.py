"""The HTTP server of ``positioner view``: the page, its status, and Rerun behind one port.

Routes:

- ``/`` the page (``page.html``); ``/stream`` the status (``LiveView`` or ``RecordingView``)
  pushed to it ``rate_hz`` times a second (server-sent events, one JSON snapshot each);
  ``/status.json`` one snapshot; ``POST /seek?t=S`` and ``POST /play?on=0|1&speed=X``
  (recordings), answered with the snapshot after the change;
- ``/rerun/...`` Rerun's web viewer, which ``rerun_server`` serves on a loopback port; its
  ``index.html`` asks Google for a font, so that link is cut here and the page loads nothing
  from the internet (the viewer falls back to its built-in font);
- every ``/rerun.*`` path (the viewer's gRPC-web calls) goes to the Rerun relay, also on
  loopback, streamed through as it comes.

Every snapshot carries ``view.seq``, numbered in the order they were made (one lock around
the source's read and the number): a seek's answer and a pushed snapshot made just before the
seek can reach the page in either order, and the page shows only a snapshot newer than the one
it shows (the older one had the clock and the numbers of before the seek).

Only this server listens beyond loopback, when told to; it then asks every request for the
user and password the view logged in to the router with (HTTP basic authentication), so the
relay and the viewer are never open to others. Basic authentication sends the password with
every request: beyond a closed lab network put TLS in front (a reverse proxy).
"""

from __future__ import annotations

import base64
import hmac
import http.client
import ipaddress
import json
import re
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib.resources import files
from typing import Protocol
from urllib.parse import parse_qs, urlsplit

from positioner.datasets.events import Json

from .player import RecordingView

# headers that belong to one hop, never forwarded
_HOP = {"connection", "keep-alive", "proxy-authenticate", "proxy-authorization", "te",
        "trailers", "transfer-encoding", "upgrade", "host", "authorization", "content-length"}
# the web viewer's links to fonts.googleapis.com / fonts.gstatic.com (preconnect, stylesheet)
_EXTERNAL_LINK = re.compile(r"<link\b[^>]*https://fonts\.(?:googleapis|gstatic)\.com[^>]*>",
                            re.DOTALL)


class Source(Protocol):
    """What the page shows: a live run (``LiveView``) or a recording (``RecordingView``)."""

    mode: str
    rerun_url: str | None

    def status(self) -> Json: ...


def parse_listen(listen: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080`` for IPv6; port 0: a free one) -> (host, port)."""
    m = re.fullmatch(r"\[?([^\[\]]+?)\]?:(\d{1,5})", listen.strip())
    if m is None or int(m.group(2)) > 65535:
        raise ValueError(f"--listen {listen!r}: give HOST:PORT, e.g. 127.0.0.1:8765 or "
                         "0.0.0.0:8765")
    return m.group(1), int(m.group(2))


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: it may resolve anywhere


class ViewServer:
    """The page and its data on ``host:port``; ``login`` = (user, password) asks for it."""

    def __init__(self, source: Source, host: str, port: int, *,
                 login: tuple[str, str] | None = None, web_viewer_port: int | None = None,
                 rate_hz: float = 20.0) -> None:
        if not 0 < rate_hz <= 100:
            raise ValueError(f"rate {rate_hz:g} Hz: allowed above 0, up to 100")
        self.source = source
        self.period_s = 1.0 / rate_hz
        self._seq = 0  # the number of the newest snapshot made
        self.boot_ns = time.time_ns()  # which server numbered them (a page outlives one)
        self._status_lock = threading.Lock()
        self._closing = threading.Event()
        self.web_viewer_port = web_viewer_port
        relay = urlsplit(source.rerun_url.removeprefix("rerun+")) if source.rerun_url else None
        self.relay_port = relay.port if relay is not None else None
        self.page = files("positioner.view").joinpath("page.html").read_bytes()
        self._auth = None if login is None else "Basic " + base64.b64encode(
            f"{login[0]}:{login[1]}".encode()).decode()
        self._index: bytes | None = None  # the web viewer's index.html, cut off the internet
        self._lock = threading.Lock()
        handler = type("Handler", (_Handler,), {"view": self})
        self.httpd = ThreadingHTTPServer((host, port), handler)
        self.httpd.daemon_threads = True
        self.port = int(self.httpd.server_address[1])
        self.host = host
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="view-http",
                                        daemon=True)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> ViewServer:
        self._thread.start()
        return self

    def close(self) -> None:
        self._closing.set()  # ends the pages' streams
        self.httpd.shutdown()
        self.httpd.server_close()

    def authorized(self, header: str | None) -> bool:
        return self._auth is None or (header is not None and hmac.compare_digest(
            header.encode(), self._auth.encode()))

    def status(self) -> bytes:
        """The source's snapshot now, as JSON, numbered (``view.seq``) in the order made."""
        with self._status_lock:
            s = self.source.status()
            self._seq += 1
            s["view"]["seq"], s["view"]["boot_ns"] = self._seq, self.boot_ns
        s["rerun"] = self.source.rerun_url is not None and self.web_viewer_port is not None
        return json.dumps(s, allow_nan=False, default=str).encode()

    def stream(self, write: Callable[[bytes], object]) -> None:
        """Snapshots to ``write`` (server-sent events) every ``period_s`` on a fixed schedule
        until the server closes or ``write`` raises (the page went). Pushed, not polled: a
        page's rate no longer depends on how long a request takes on a loaded machine."""
        t_next = time.monotonic()
        while not self._closing.is_set():
            write(b"data: " + self.status() + b"\n\n")
            t_next += self.period_s
            delay = t_next - time.monotonic()
            if delay < 0:  # late (a busy machine): the next one now, the schedule anew
                t_next, delay = time.monotonic(), 0.0
            if self._closing.wait(delay):
                return

    def viewer_index(self, raw: bytes) -> bytes:
        with self._lock:
            if self._index is None:
                self._index = _EXTERNAL_LINK.sub("", raw.decode()).encode()
            return self._index


class _Handler(BaseHTTPRequestHandler):
    view: ViewServer
    protocol_version = "HTTP/1.1"
    server_version = "positioner-view"

    def log_message(self, format: str, *args: object) -> None:  # quiet: a page polls 20/s
        pass

    def _send(self, code: int, body: bytes, ctype: str = "application/json") -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _error(self, code: int, text: str) -> None:
        self._send(code, json.dumps({"error": text}).encode())

    def _gate(self) -> bool:
        if self.view.authorized(self.headers.get("Authorization")):
            return True
        self.send_response(401)
        self.send_header("WWW-Authenticate", 'Basic realm="positioner view"')
        self.send_header("Content-Length", "0")
        self.end_headers()
        return False

    def do_GET(self) -> None:
        if not self._gate():
            return
        url = urlsplit(self.path)
        if url.path in ("/", "/index.html"):
            self._send(200, self.view.page, "text/html; charset=utf-8")
        elif url.path == "/status.json":
            self._send(200, self.view.status())
        elif url.path == "/stream":
            self._stream()
        elif url.path.startswith("/rerun/") and self.view.web_viewer_port is not None:
            rest = self.path[len("/rerun"):]
            self._proxy(self.view.web_viewer_port, rest,
                        index=urlsplit(rest).path in ("/", "/index.html"))
        elif url.path.startswith("/rerun.") and self.view.relay_port is not None:
            self._proxy(self.view.relay_port, self.path)
        else:
            self._error(404, f"no {url.path} here")

    def do_POST(self) -> None:
        if not self._gate():
            return
        url = urlsplit(self.path)
        if url.path.startswith("/rerun.") and self.view.relay_port is not None:
            self._proxy(self.view.relay_port, self.path)
            return
        self._drain()
        src = self.view.source
        q = {k: v[-1] for k, v in parse_qs(url.query).items()}
        if url.path not in ("/seek", "/play"):
            self._error(404, f"no {url.path} here")
            return
        if not isinstance(src, RecordingView):
            self._error(409, f"{url.path[1:]}: only a recording has a clock")
            return
        try:
            if url.path == "/seek":
                src.seek(float(q.get("t", "nan")))
            else:
                speed = q.get("speed")
                src.play(q.get("on", "1") not in ("0", "false"),
                         None if speed is None else float(speed))
        except ValueError as e:
            self._error(400, str(e))
            return
        self._send(200, self.view.status())

    def do_OPTIONS(self) -> None:
        if self.path.startswith("/rerun.") and self.view.relay_port is not None \
                and self._gate():
            self._proxy(self.view.relay_port, self.path)
        else:
            self._error(404, "nothing to ask about here")

    def _stream(self) -> None:
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")  # the body lasts until one side closes
        self.end_headers()
        self.close_connection = True

        def write(chunk: bytes) -> None:
            self.wfile.write(chunk)
            self.wfile.flush()

        try:
            self.view.stream(write)
        except (ConnectionError, TimeoutError):
            pass  # the page went

    def _drain(self) -> bytes:
        n = int(self.headers.get("Content-Length") or 0)
        return self.rfile.read(n) if n else b""

    def _proxy(self, port: int, path: str, *, index: bool = False) -> None:
        """Forward this request to ``127.0.0.1:port``; stream the answer back as it comes
        (the relay's answer to the viewer is a stream that lasts as long as the page)."""
        body = self._drain()
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        try:
            headers = {k: v for k, v in self.headers.items() if k.lower() not in _HOP}
            conn.request(self.command, path, body=body or None, headers=headers)
            resp = conn.getresponse()
            if conn.sock is not None:
                conn.sock.settimeout(None)  # a live stream may be quiet for long
            if index and resp.status == 200:
                self._send(200, self.view.viewer_index(resp.read()),
                           resp.getheader("Content-Type") or "text/html")
                return
            self.send_response(resp.status)
            for k, v in resp.getheaders():
                if k.lower() not in _HOP:
                    self.send_header(k, v)
            length = resp.getheader("Content-Length")
            if length is not None:
                self.send_header("Content-Length", length)
                self.end_headers()
                while chunk := resp.read(1 << 16):
                    self.wfile.write(chunk)
                return
            self.send_header("Transfer-Encoding", "chunked")
            self.end_headers()
            while chunk := resp.read1(1 << 16):
                self.wfile.write(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                self.wfile.flush()
            self.wfile.write(b"0\r\n\r\n")
        except (ConnectionError, TimeoutError, http.client.HTTPException):
            self.close_connection = True  # the page went, or the upstream did
        finally:
            conn.close()
