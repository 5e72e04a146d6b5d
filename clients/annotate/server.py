"""The annotation form's HTTP server (stdlib ThreadingHTTPServer): one page and a small JSON API.

Routes
- `GET /` the page; `GET /static/app.js`, `/static/style.css` (a fixed list: no path from the URL is ever opened).
- `GET /api/state` the session state with the rendered view (a PNG data URL).
- `POST /api/<action>` with a JSON body, for action in view, click, rename, delete, undo, clear, seed, load,
  save, retry. Each answers the new state, or `{"error": message}` with a 4xx/5xx status.

Limits and checks
- A POST body over `max_body` bytes (1 MiB) gets 413 before it is read; a POST without Content-Length gets 411.
- Slow clients: the whole body must arrive within BODY_TIMEOUT_S (5 s) of the headers, however it trickles in,
  else 408 and the connection is closed; any other read (request line, headers, an idle keep-alive connection)
  gives up after IDLE_TIMEOUT_S (30 s) without data. Each connection has its own thread, so a stalled one never
  delays the others.
- A POST must be `Content-Type: application/json`: a cross-site HTML form cannot send that type without a CORS
  preflight, which this server never grants, so other web sites cannot drive the form.
- When bound to loopback, the Host header must name the loopback server (a DNS-rebinding guard).
- File paths from the page are confined to the start folder (clients/annotate/paths.py).
- Errors reach the page as sentences (session.UserError); an unexpected exception is logged here and the page
  gets a one-line message, never a stack trace.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from .session import Session, UserError

log = logging.getLogger("keyloc.annotate")

STATIC = Path(__file__).resolve().parent / "static"
FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/static/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/static/style.css": ("style.css", "text/css; charset=utf-8"),
}
MAX_BODY = 1 << 20  # 1 MiB
# A 1 MiB body takes milliseconds on loopback or a LAN; one slower than this is stalled (or an attack that holds
# a thread and a socket per connection).
BODY_TIMEOUT_S = 5.0
IDLE_TIMEOUT_S = 30.0  # no byte for this long: close (also ends idle keep-alive connections)
LOOPBACK = ("127.0.0.1", "localhost", "::1")
CSP = "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; frame-ancestors 'none'"


class AnnotateServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], session: Session, max_body: int = MAX_BODY) -> None:
        super().__init__(address, Handler)
        self.session = session
        self.max_body = max_body
        host = address[0]
        port = self.server_address[1]
        # Host names the page may be reached by; None (any) when serving beyond loopback (docker, LAN).
        self.allowed_hosts = (
            {f"{h}:{port}" for h in ("127.0.0.1", "localhost", "[::1]")} if host in LOOPBACK else None
        )

    def handle_error(self, request, client_address) -> None:
        """A browser that hangs up mid-reply (a closed tab, a reload) is no error: socketserver would print a
        20-line BrokenPipeError traceback; anything else goes to the log with its traceback."""
        exc = sys.exc_info()[1]
        if isinstance(exc, ConnectionError | TimeoutError):
            log.debug("annotate: %s hung up (%s)", client_address, type(exc).__name__)
            return
        log.exception("annotate: request from %s failed", client_address)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        if host in ("0.0.0.0", "::", ""):  # listening on every interface: this machine reaches it on loopback
            host = "127.0.0.1"
        return f"http://{host}:{port}/" if ":" not in host else f"http://[{host}]:{port}/"


class BodyTimeout(Exception):
    """The declared body did not arrive within BODY_TIMEOUT_S."""


class Handler(BaseHTTPRequestHandler):
    server: AnnotateServer
    server_version = "keyloc-annotate"
    sys_version = ""
    protocol_version = "HTTP/1.1"
    # socketserver's per-read socket timeout: a request line, header or idle connection that sends nothing for
    # this long ends the connection (BaseHTTPRequestHandler catches the TimeoutError and closes it).
    timeout = IDLE_TIMEOUT_S

    def log_message(self, fmt: str, *args) -> None:
        log.debug("%s " + fmt, self.address_string(), *args)

    # ------------------------------------------------------------------------------------------ replies

    def _send(self, status: int, body: bytes, ctype: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Content-Security-Policy", CSP)
        self.send_header("Referrer-Policy", "no-referrer")
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: dict) -> None:
        self._send(status, json.dumps(obj).encode("utf-8"), "application/json; charset=utf-8")

    def _error(self, status: int, message: str) -> None:
        self._json(status, {"error": message})

    def _host_ok(self) -> bool:
        allowed = self.server.allowed_hosts
        if allowed is None:
            return True
        if self.headers.get("Host", "") in allowed:
            return True
        self.close_connection = True
        self._error(HTTPStatus.MISDIRECTED_REQUEST, "unexpected Host header")
        return False

    # ------------------------------------------------------------------------------------------ GET

    def do_GET(self) -> None:
        if not self._host_ok():
            return
        path = self.path.split("?", 1)[0]
        if path in FILES:
            name, ctype = FILES[path]
            self._send(HTTPStatus.OK, (STATIC / name).read_bytes(), ctype)
        elif path == "/api/state":
            self._dispatch(lambda s: s.get())
        elif path == "/favicon.ico":
            self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon")
        else:
            self._error(HTTPStatus.NOT_FOUND, f"no such page: {path[:100]}")

    # ------------------------------------------------------------------------------------------ POST

    # POST /api/<action> -> Session method
    ACTIONS = {
        "view": "change_view",
        "click": "click",
        "rename": "rename",
        "delete": "delete",
        "undo": "undo",
        "clear": "clear",
        "seed": "seed",
        "load": "load",
        "save": "save",
        "retry": "retry",
    }

    def do_POST(self) -> None:
        if not self._host_ok():
            return
        length = self.headers.get("Content-Length")
        if self.headers.get("Transfer-Encoding") or length is None:
            self.close_connection = True
            return self._error(HTTPStatus.LENGTH_REQUIRED, "a Content-Length is required")
        try:
            n = int(length)
            if n < 0:
                raise ValueError
        except ValueError:
            self.close_connection = True
            return self._error(HTTPStatus.BAD_REQUEST, "bad Content-Length")
        if n > self.server.max_body:
            self.close_connection = True  # the body stays unread: drop the connection after the reply
            return self._error(
                HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                f"request body of {n} bytes exceeds {self.server.max_body} bytes",
            )
        try:
            raw = self._read_body(n, time.monotonic() + BODY_TIMEOUT_S)
        except BodyTimeout:
            self.close_connection = True  # the rest of the body may still come: never read it as a request
            return self._error(
                HTTPStatus.REQUEST_TIMEOUT, f"the request body did not arrive within {BODY_TIMEOUT_S:g} s"
            )
        if self.headers.get("Content-Type", "").split(";")[0].strip().lower() != "application/json":
            return self._error(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "the body must be application/json")
        try:
            body = json.loads(raw or b"{}")
        except (ValueError, UnicodeDecodeError):
            return self._error(HTTPStatus.BAD_REQUEST, "the body is not valid JSON")
        if not isinstance(body, dict):
            return self._error(HTTPStatus.BAD_REQUEST, "the body must be a JSON object")
        path = self.path.split("?", 1)[0]
        action = path[len("/api/") :] if path.startswith("/api/") else ""
        if action not in self.ACTIONS:
            return self._error(HTTPStatus.NOT_FOUND, f"no such action: {path[:100]}")
        method = self.ACTIONS[action]
        self._dispatch(lambda s: getattr(s, method)(body))

    def _read_body(self, n: int, deadline: float) -> bytes:
        """n bytes of body by `deadline` (a total budget: each read waits only for the time left)."""
        parts, got = [], 0
        try:
            while got < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise BodyTimeout
                self.connection.settimeout(left)
                chunk = self.rfile.read1(n - got)
                if not chunk:  # the client closed its side before sending everything
                    raise BodyTimeout
                parts.append(chunk)
                got += len(chunk)
        except TimeoutError:
            raise BodyTimeout from None
        finally:
            self.connection.settimeout(self.timeout)
        return b"".join(parts)

    def _dispatch(self, fn) -> None:
        try:
            out = fn(self.server.session)
        except UserError as e:
            return self._error(e.status, e.message)
        except Exception as e:  # never a stack trace on the page; the log has it
            log.exception("annotate: request %s failed", self.path)
            return self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"Internal error: {type(e).__name__}: {e}")
        self._json(HTTPStatus.OK, out)


def make_server(
    session: Session, host: str = "127.0.0.1", port: int = 8765, max_body: int = MAX_BODY
) -> AnnotateServer:
    return AnnotateServer((host, port), session, max_body=max_body)


def serve_in_thread(server: AnnotateServer) -> threading.Thread:
    t = threading.Thread(target=server.serve_forever, name="annotate-http", daemon=True)
    t.start()
    return t
