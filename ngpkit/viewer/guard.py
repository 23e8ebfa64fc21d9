"""What the viewer's server accepts: hosts, origins, connections, message sizes, and one-line logs.

viser serves the page and its websocket with the `websockets` library, on one asyncio thread (no
thread per connection). `hardened_serve` wraps the `websockets.asyncio.server.serve` call that
viser makes while a `ViserServer` starts (viser==1.1.1, pinned; `Guard.applied` proves the wrap
took effect, and the viewer refuses to run without it):

- Host: a request whose Host header names anything but this machine (loopback names, the bound
  address, and with a wildcard bind any IP literal or this machine's names) is refused with 403,
  so a web page on another domain that re-binds its DNS to 127.0.0.1 cannot drive the viewer.
- Origin: a request that carries an Origin (every browser websocket does) must come from the
  page this server served (Origin host = Host), so other sites' pages cannot open the socket.
- Connections: at most `max_connections` TCP connections at a time (more are closed at once);
  the HTTP request / websocket handshake must complete within `open_timeout` seconds; an open
  websocket that stops answering pings for `ping_timeout` seconds is closed.
- Messages: at most `max_message` bytes per client message; a malformed one closes that
  connection with one log line (no traceback).
- Logs: every record of the server's loggers and its event loop is one line, rate limited.
"""

from __future__ import annotations

import contextlib
import http
import ipaddress
import logging
import socket
import threading
import time
from dataclasses import dataclass
from urllib.parse import urlsplit

log = logging.getLogger("ngpkit.viewer")
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
_PATCH_LOCK = threading.Lock()


@dataclass(frozen=True)
class Limits:
    max_connections: int = 32  # TCP connections at once (page loads, websockets, half-open sockets)
    open_timeout: float = 10.0  # seconds to send a complete HTTP request / websocket handshake
    ping_interval: float = 20.0  # seconds between keepalive pings on an open websocket
    ping_timeout: float = 20.0  # a websocket that does not answer a ping within this is closed
    close_timeout: float = 5.0
    max_message: int = 1 << 20  # bytes per message from a client


def host_name(value: str | None) -> str | None:
    """The lower-case host name of a Host header value ('name:port', '[v6]:port'), or None."""
    if not value or any(c.isspace() for c in value) or "@" in value or "/" in value:
        return None
    value = value.lower()
    if value.startswith("["):
        end = value.find("]")
        rest = value[end + 1:]
        if end < 0 or (rest and not rest.startswith(":")):
            return None
        name, port = value[1:end], rest[1:]
    else:
        name, _, port = value.partition(":")
    if port and not port.isdigit():
        return None
    return name.rstrip(".") or None


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


class HostPolicy:
    """Which Host and Origin headers the server answers (module docstring)."""

    def __init__(self, bind_host: str):
        bind = bind_host.strip("[]").lower()
        self.wildcard = bind in ("", "0.0.0.0", "::")
        names = set(LOOPBACK_NAMES) | ({bind} if not self.wildcard else set())
        if self.wildcard:
            names |= {socket.gethostname().lower(), socket.getfqdn().lower()}
        self.names = frozenset(names)

    def allows_host(self, value: str | None) -> bool:
        name = host_name(value)
        if name is None:
            return False
        if name in self.names or name.endswith(".localhost"):
            return True
        return self.wildcard and _is_ip(name)

    def refusal(self, headers) -> str | None:
        """Why a request with these headers is refused, or None to accept it."""
        hosts = headers.get_all("Host")
        if len(hosts) != 1:
            return "the request must carry exactly one Host header"
        if not self.allows_host(hosts[0]):
            return f"Host '{hosts[0][:80]}' is not this viewer's address"
        origins = headers.get_all("Origin")
        if len(origins) > 1:
            return "the request carries several Origin headers"
        if origins:
            parts = urlsplit(origins[0])
            if parts.scheme not in ("http", "https") or parts.netloc.lower() != hosts[0].lower():
                return f"Origin '{origins[0][:80]}' is not a page of this viewer"
        return None


class OneLine(logging.Filter):
    """Drops tracebacks (the exception's one-line summary is kept) and limits the rate: at most
    `burst` records per `window` seconds, then one 'suppressed' line per window."""

    def __init__(self, burst: int = 20, window: float = 10.0):
        super().__init__()
        self.burst, self.window = burst, window
        self._start, self._count = 0.0, 0
        self._lock = threading.Lock()

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and record.exc_info[1] is not None:
            exc = record.exc_info[1]
            record.msg, record.args = f"{record.getMessage()}: {type(exc).__name__}: {exc}", None
        record.exc_info, record.exc_text, record.stack_info = None, None, None
        with self._lock:
            now = time.monotonic()
            if now - self._start > self.window:
                if self._count > self.burst:
                    record.msg = f"({self._count - self.burst} more messages suppressed) {record.getMessage()}"
                    record.args = None
                self._start, self._count = now, 0
            self._count += 1
            return self._count <= self.burst


def transport_logger() -> logging.Logger:
    """The logger given to websockets: warnings and errors only, one line each, under ngpkit.viewer."""
    logger = logging.getLogger("ngpkit.viewer.transport")
    logger.setLevel(logging.WARNING)
    if not any(isinstance(f, OneLine) for f in logger.filters):
        logger.addFilter(OneLine())
    return logger


def loop_exception_handler(loop, context: dict) -> None:
    """asyncio's handler for errors nobody awaited (e.g. viser handling a crafted message): one line."""
    exc = context.get("exception")
    what = f"{type(exc).__name__}: {exc}" if exc is not None else context.get("message", "unknown error")
    log.warning("ignored a bad client message (%s)", what)


class Guard:
    """The policy and limits of one server, and the wrappers that enforce them."""

    def __init__(self, bind_host: str, limits: Limits | None = None):
        self.policy, self.limits = HostPolicy(bind_host), limits or Limits()
        self.applied = False
        self.refused = 0  # requests and connections refused so far

    def process_request(self, inner):
        def process(connection, request):
            reason = self.policy.refusal(request.headers)
            if reason is not None:
                self.refused += 1
                log.warning("refused a request: %s", reason)
                return connection.respond(http.HTTPStatus.FORBIDDEN, f"{reason}\n")
            return inner(connection, request) if inner is not None else None

        return process

    def handler(self, inner):
        async def handle(connection) -> None:
            try:
                await inner(connection)
            except Exception as exc:  # a malformed message: close this connection, keep serving
                log.warning("closed a client connection after a bad message (%s: %s)", type(exc).__name__,
                            str(exc)[:120])
                await connection.close(1008, "bad message")

        return handle

    def connection_class(self):
        from websockets.asyncio.server import ServerConnection

        guard = self

        class CappedConnection(ServerConnection):
            refused = False

            def connection_made(self, transport) -> None:
                if len(self.server.handlers) >= guard.limits.max_connections:
                    self.refused = True
                    guard.refused += 1
                    log.warning("refused a connection: %d open already", guard.limits.max_connections)
                    transport.abort()
                    return
                super().connection_made(transport)

            def data_received(self, data: bytes) -> None:
                if not self.refused:
                    super().data_received(data)

            def eof_received(self):
                return None if self.refused else super().eof_received()

            def connection_lost(self, exc) -> None:
                if not self.refused:
                    super().connection_lost(exc)

        return CappedConnection

    @contextlib.contextmanager
    def hardened_serve(self):
        """While entered, `websockets.asyncio.server.serve` (what viser calls to start) applies this
        guard; sets `applied` when it did."""
        import websockets.asyncio.server as ws_server

        real = ws_server.serve
        limits = self.limits

        def serve(handler, host=None, port=None, *, process_request=None, **kwargs):
            kwargs.update(open_timeout=limits.open_timeout, ping_interval=limits.ping_interval,
                          ping_timeout=limits.ping_timeout, close_timeout=limits.close_timeout,
                          max_size=limits.max_message, logger=transport_logger(),
                          create_connection=self.connection_class(), server_header=None)
            self.applied = True
            return real(self.handler(handler), host, port, process_request=self.process_request(process_request),
                        **kwargs)

        with _PATCH_LOCK:
            ws_server.serve = serve
            try:
                yield self
            finally:
                ws_server.serve = real
