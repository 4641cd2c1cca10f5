"""The HTTP side of ``fnc-feedback --web``: a page on 127.0.0.1 to watch and rate an instance.

::

    fnc-feedback --web                       # http://127.0.0.1:7480/
    fnc-feedback --web robot1 --port 0       # a free port; the URL is printed

**Why the standard library** (``http.server.ThreadingHTTPServer``): the console is a
local tool for one person and a few tabs; the standard library parses HTTP for us (no
hand-rolled parsing), needs no new dependency for every user of ``fnc-feedback``, and a
thread per connection is what the blocking Zenoh client calls underneath want anyway.
An async framework (aiohttp, Starlette) would buy throughput the console never needs.

**Why Server-Sent Events** for live updates (``GET /api/live?name=``): the service's
news flows one way (steps, predictions, events), a push sends each change at once
without a request per update, ``EventSource`` is built into every browser and reconnects
by itself, and it is plain HTTP (no WebSocket upgrade to implement). Ratings go the
other way as ordinary ``POST /api/rate``. Pushes are capped at 10 a second per page.

Routes: ``GET /`` the page; ``GET /static/<file>`` its files (package data,
``clients/web/static/``, no build step); ``GET /api/instances``; ``GET
/api/state?name=``; ``GET /api/live?name=`` (SSE); ``POST /api/rate`` (JSON, see
:mod:`clients.web.console`). Errors are JSON ``{error, message}`` with a fitting status
(400 bad input, 404 unknown instance, 411/413/415 a body that is missing, too large or
not JSON, 503 service unreachable).

**Safety.** It binds 127.0.0.1 by default and refuses any other address unless
``--allow-remote`` says so (the page has no authentication). While bound to loopback it
also refuses requests whose ``Host`` header is not a loopback name (DNS rebinding), and
a POST whose ``Origin`` is another site; POSTs must be ``application/json``, which a
cross-site form cannot send without a CORS preflight this server never grants.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import signal
import sys
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

from protocol.errors import FncError, InvalidError, NotFoundError

from ..config import ConnectionOptions
from ..exits import EXIT_OK, EXIT_UNREACHABLE, EXIT_USAGE
from .console import Console

__all__ = ["DEFAULT_PORT", "MAX_BODY", "make_server", "run", "is_loopback"]

log = logging.getLogger(__name__)

#: The console's port unless ``--port`` says otherwise (``--port 0``: any free one).
DEFAULT_PORT = 7480
#: The largest request body taken (a rating is ~150 bytes).
MAX_BODY = 4096
_MAX_DRAIN = 1024 * 1024  # a body up to this size is read before it is refused
_STATIC = {
    "index.html": "text/html; charset=utf-8",
    "app.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}
_LOOPBACK_NAMES = {"localhost", "127.0.0.1", "[::1]", "::1"}


def is_loopback(host: str) -> bool:
    """``host`` (an address or ``localhost``) names this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _static(name: str) -> bytes:
    return resources.files("clients.web").joinpath("static", name).read_bytes()


#: Live streams open at once (each holds a thread); more get 503.
MAX_LIVE = 32


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    server_version = "fnc-feedback-web"
    protocol_version = "HTTP/1.1"
    timeout = 30  # seconds: a client that stops sending or reading loses its connection

    # ----------------------------------------------------------------- plumbing
    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base's name
        log.debug("%s %s", self.address_string(), format % args)

    def _send(
        self, status: int, body: bytes, content_type: str, extra: dict[str, str] | None = None
    ) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header(
            "Content-Security-Policy",
            "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
        )
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: Any) -> None:
        self._send(
            status, json.dumps(obj, allow_nan=False).encode(), "application/json; charset=utf-8"
        )

    def _error(self, status: int, code: str, message: str) -> None:
        self._json(status, {"error": code, "message": message})

    def _host_ok(self) -> bool:
        if self.server.allow_remote:
            return True
        host = self.headers.get("Host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        if name not in _LOOPBACK_NAMES:
            self._error(
                HTTPStatus.FORBIDDEN,
                "invalid",
                f"Host header {host!r} is not a loopback name: open the page as "
                f"http://127.0.0.1:{self.server.server_port}/",
            )
            return False
        return True

    def _name(self, query: dict[str, list[str]]) -> str | None:
        names = query.get("name")
        if not names:
            self._error(HTTPStatus.BAD_REQUEST, "invalid", "missing query parameter 'name'")
            return None
        return names[0]

    # ----------------------------------------------------------------- GET
    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        if not self._host_ok():
            return
        url = urlsplit(self.path)
        query = parse_qs(url.query)
        path = url.path
        if path in ("/", "/index.html"):
            self._send(HTTPStatus.OK, _static("index.html"), _STATIC["index.html"])
        elif path.startswith("/static/") and path[len("/static/") :] in _STATIC:
            file = path[len("/static/") :]
            self._send(HTTPStatus.OK, _static(file), _STATIC[file])
        elif path == "/favicon.ico":
            self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon")
        elif path == "/api/instances":
            self._json(HTTPStatus.OK, self.server.console.instances())
        elif path == "/api/state":
            name = self._name(query)
            if name is not None:
                self._with_state(name, lambda state: self._json(HTTPStatus.OK, state))
        elif path == "/api/live":
            name = self._name(query)
            if name is not None:
                self._live(name)
        else:
            self._error(HTTPStatus.NOT_FOUND, "not_found", f"no such page: {url.path}")

    def _with_state(self, name: str, then: Any) -> None:
        try:
            state = self.server.console.state(name)
        except NotFoundError as exc:
            self._error(HTTPStatus.NOT_FOUND, "not_found", exc.message)
        except InvalidError as exc:
            self._error(HTTPStatus.BAD_REQUEST, "invalid", exc.message)
        except (FncError, ConnectionError, TimeoutError) as exc:
            self._error(HTTPStatus.SERVICE_UNAVAILABLE, "unreachable", str(exc))
        else:
            then(state)

    def _live(self, name: str) -> None:
        """Server-Sent Events: the state, pushed on every change (at most 10 a second),
        and at least every 10 s (so a dead connection is noticed)."""
        console = self.server.console
        if not self.server.live_slots.acquire(blocking=False):
            return self._error(
                HTTPStatus.SERVICE_UNAVAILABLE,
                "too_large",
                f"{MAX_LIVE} live views are open already; close a tab",
            )
        try:
            self._live_stream(console, name)
        finally:
            self.server.live_slots.release()

    def _live_stream(self, console: Console, name: str) -> None:
        try:
            watch = console.watch(name)
        except NotFoundError as exc:
            return self._error(HTTPStatus.NOT_FOUND, "not_found", exc.message)
        except InvalidError as exc:
            return self._error(HTTPStatus.BAD_REQUEST, "invalid", exc.message)
        except (FncError, ConnectionError, TimeoutError) as exc:
            return self._error(HTTPStatus.SERVICE_UNAVAILABLE, "unreachable", str(exc))
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Accel-Buffering", "no")
        self.end_headers()
        self.close_connection = True  # the stream ends the connection
        version = -1
        try:
            while not console.stopping.is_set() and not watch.closed:
                version = watch.wait(version, timeout=10.0)
                state = console.state(name)
                data = json.dumps(state, allow_nan=False)
                self.wfile.write(f"event: state\ndata: {data}\n\n".encode())
                self.wfile.flush()
                console.stopping.wait(0.1)
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            return  # the page went away
        except (FncError, ConnectionError) as exc:
            log.debug("live stream of %s ended: %s", name, exc)

    # ----------------------------------------------------------------- POST
    def do_POST(self) -> None:
        if not self._host_ok():
            return
        if urlsplit(self.path).path != "/api/rate":
            self.close_connection = True
            return self._error(HTTPStatus.NOT_FOUND, "not_found", f"no such page: {self.path}")
        origin = self.headers.get("Origin")
        host = self.headers.get("Host", "")
        if origin is not None and origin not in (f"http://{host}", f"https://{host}"):
            self.close_connection = True
            return self._error(
                HTTPStatus.FORBIDDEN, "invalid", f"Origin {origin!r} is not this console ({host})"
            )
        length_text = self.headers.get("Content-Length")
        if length_text is None:
            self.close_connection = True
            return self._error(
                HTTPStatus.LENGTH_REQUIRED, "invalid", "a rating needs a Content-Length header"
            )
        try:
            length = int(length_text)
            if length < 0:
                raise ValueError
        except ValueError:
            self.close_connection = True
            return self._error(
                HTTPStatus.BAD_REQUEST,
                "invalid",
                f"Content-Length: expected a whole number, got {length_text!r}",
            )
        if length > MAX_BODY:
            self.close_connection = True
            if length <= _MAX_DRAIN:
                # Read it (and drop it) so that the client, still sending, gets the answer
                # instead of a reset connection; a larger one is cut off unread.
                left = length
                while left > 0:
                    chunk = self.rfile.read(min(65536, left))
                    if not chunk:
                        break
                    left -= len(chunk)
            return self._error(
                HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                "too_large",
                f"body of {length} bytes: a rating takes at most {MAX_BODY}",
            )
        body = self.rfile.read(length)
        ctype = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            return self._error(
                HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                "invalid",
                f"Content-Type: expected application/json, got {ctype!r}",
            )
        try:
            obj = json.loads(body, parse_constant=_no_constant)
        except (ValueError, RecursionError) as exc:
            return self._error(HTTPStatus.BAD_REQUEST, "invalid", f"body is not JSON: {exc}")
        status, answer = self.server.console.rate(obj)
        self._json(status, answer)


def _no_constant(token: str) -> Any:
    raise ValueError(f"{token} is not a number a rating may carry")


class _Server(ThreadingHTTPServer):
    daemon_threads = True  # an open live stream never holds up the exit
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], console: Console, *, allow_remote: bool) -> None:
        self.console = console
        self.allow_remote = allow_remote
        self.live_slots = threading.BoundedSemaphore(MAX_LIVE)
        super().__init__(address, _Handler)


def make_server(
    console: Console,
    host: str = "127.0.0.1",
    port: int = DEFAULT_PORT,
    *,
    allow_remote: bool = False,
) -> _Server:
    """Bind the console's HTTP server (not started). ``InvalidError`` for a non-loopback
    ``host`` without ``allow_remote``; ``OSError`` if the port is taken."""
    if not allow_remote and not is_loopback(host):
        raise InvalidError(
            f"--host {host!r} is not a loopback address: the page has no authentication, "
            "so anyone who reaches it could rate your instances; add --allow-remote to "
            "serve it there anyway"
        )
    return _Server((host, port), console, allow_remote=allow_remote)


def add_web_args(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("web console (--web)")
    group.add_argument(
        "--web",
        action="store_true",
        help="serve the feedback console page (watch and rate in a browser)",
    )
    group.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help=f"port of the page (default {DEFAULT_PORT}; 0: any free port)",
    )
    group.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1; others need --allow-remote)",
    )
    group.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow a non-loopback --host (the page has no authentication)",
    )


def run(
    opts: ConnectionOptions,
    *,
    name: str | None,
    host: str,
    port: int,
    allow_remote: bool,
    timeout: float,
    source: str | None,
) -> int:
    """``fnc-feedback --web``: serve until SIGINT/SIGTERM. Exit codes as for ``fnc``."""
    if not 0 <= port <= 65535:
        print(f"fnc-feedback: --port: expected 0..65535, got {port}", file=sys.stderr)
        return EXIT_USAGE
    if not allow_remote and not is_loopback(host):
        print(
            f"fnc-feedback: --host {host!r} is not a loopback address; the page has no "
            "authentication: add --allow-remote to serve it there anyway",
            file=sys.stderr,
        )
        return EXIT_USAGE
    try:
        console = Console(opts, timeout=timeout, source=source)
    except (ConnectionError, TimeoutError) as exc:
        print(f"fnc-feedback: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    try:
        server = make_server(console, host, port, allow_remote=allow_remote)
    except OSError as exc:
        console.close()
        print(
            f"fnc-feedback: cannot serve on {host}:{port}: {exc.strerror or exc}; choose "
            "another --port (0 picks a free one)",
            file=sys.stderr,
        )
        return EXIT_USAGE
    stop = threading.Event()
    previous = {
        sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)
    }
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    shown = f"[{shown}]" if ":" in shown else shown
    url = f"http://{shown}:{server.server_port}/" + (f"?name={name}" if name else "")
    print(f"fnc-feedback: web console at {url} (Ctrl-C stops)", flush=True)
    thread = threading.Thread(target=server.serve_forever, name="fnc-web-http", daemon=True)
    thread.start()
    try:
        while not stop.wait(0.5):
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        console.stopping.set()
        server.shutdown()
        server.server_close()
        problems = console.close()
    for line in problems:
        print(f"fnc-feedback: {line}", file=sys.stderr)
    print("fnc-feedback: web console stopped", flush=True)
    return EXIT_UNREACHABLE if problems else EXIT_OK
