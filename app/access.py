"""Who may use the app: a token per launch, and Host and Origin checks on every request.

Each launch draws two random tokens: the labeller token (the URL `rune serve` prints for people
who label) and the operator token (a second URL that also shows the Run tab: pause and continue,
downloads, new runs, resuming a dead trainer). A request is let through only if

- its `Host` header names this server: a loopback name (`localhost`, `127.0.0.1`, `::1`), the
  address it was told to bind, or the address the connection came in on, with its own port (a
  page from another site that rebinds its DNS name to 127.0.0.1 sends its own name);
- its `Origin` header, if any, is such an address too (browsers send one with every websocket,
  so another site's page cannot open ours in the background);
- it carries one of the tokens: `?token=` in the URL, or the cookie that the page's first answer
  sets (HttpOnly, SameSite=Strict) so that the websocket, which the page opens without the query,
  proves it too.

Where it hooks in. viser 1.1.1 serves its page and its websocket from a single
`websockets.asyncio.server.serve(ws_handler, host, port, process_request=viser_http_server, ...)`
call, made in the server's thread while `ViserServer.__init__` runs, and offers no hook of its
own. `start_viser` swaps `websockets.asyncio.server.serve` for the length of that constructor
only, and the swap passes viser's arguments through with these changes, all through websockets'
own extension points:

- `Gate.process_request` runs before viser's `process_request` (a refused request never reaches
  viser);
- the connection handler is wrapped so that viser reads the connection through an
  `app.inbox.Inbox`, which drops whatever the tab's page never sends, and so that the tab's role
  and inbox are known when viser calls `on_client_connect` (through a context variable: viser
  runs that callback in a task started from the connection's own task, which inherits it);
- an incoming frame may hold `app.inbox.MAX_MESSAGE_BYTES`, not viser's 50 MB;
- a request that websockets cannot parse (oversized headers) is answered 400, not dropped
  without a word (`_RefusingProtocol`).

If viser stops starting its server this way, `start_viser` refuses to run rather than serve
without the checks.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import http
import http.cookies
import io
import ipaddress
import logging
import secrets
import socket
import threading
from collections.abc import Awaitable, Callable, Generator
from typing import Any, Literal
from urllib.parse import parse_qs, urlsplit

import viser
import websockets.asyncio.server
from websockets.asyncio.server import ServerConnection
from websockets.exceptions import InvalidHandshake, InvalidMessage
from websockets.http11 import Request, Response
from websockets.protocol import CONNECTING, Protocol
from websockets.server import ServerProtocol

from app.inbox import MAX_MESSAGE_BYTES, FilteredConnection, Inbox

Role = Literal["labeller", "operator"]
"""What a tab may do: label (everyone with a token), or also run the trainer (the operator)."""

LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
"""Names of this machine that only this machine can use."""

WILDCARD_HOSTS = frozenset({"0.0.0.0", "::", ""})
"""Bind addresses that mean every network interface."""

SECURITY_HEADERS = {"X-Frame-Options": "DENY", "Referrer-Policy": "no-referrer"}
"""Sent with every page: no other site may frame it, and no link carries the token away."""

_INBOX: contextvars.ContextVar[Inbox | None] = contextvars.ContextVar("rune_inbox", default=None)

_SWAP_LOCK = threading.Lock()
"""Held while `websockets.asyncio.server.serve` is swapped, so two servers starting at once in one
process (tests) each get their own gate and the original comes back."""


@dataclasses.dataclass(frozen=True)
class AccessTokens:
    """The two secrets of one launch."""

    labeller: str
    """Lets a tab label."""
    operator: str
    """Lets a tab label and run the trainer."""

    @classmethod
    def generate(cls) -> AccessTokens:
        """Two fresh random tokens."""
        return cls(secrets.token_urlsafe(32), secrets.token_urlsafe(32))

    def role(self, token: str | None) -> Role | None:
        """The role `token` grants, or None; compared in constant time."""
        if not token:
            return None
        if secrets.compare_digest(token, self.operator):
            return "operator"
        if secrets.compare_digest(token, self.labeller):
            return "labeller"
        return None


def cookie_name(port: int) -> str:
    """The token cookie of the server on `port` (cookies ignore ports: each server needs its own)."""
    return f"rune-token-{port}"


def _host_and_port(value: str, default_port: int) -> tuple[str, int] | None:
    """`name:port` (or `[v6]:port`) as a lower-case name and a port; None if it does not parse."""
    try:
        parts = urlsplit(f"//{value}")
        name, port = parts.hostname, parts.port
    except ValueError:
        return None
    return (name, default_port if port is None else port) if name else None


@dataclasses.dataclass(frozen=True)
class Admission:
    """What a request may do."""

    role: Role | None
    """The role its token grants; None if it is refused."""
    reason: str = ""
    """Why it is refused, in one line for the browser."""
    status: http.HTTPStatus = http.HTTPStatus.FORBIDDEN
    """The answer to a refused request: 403, or 400 for one that is not well formed."""


@dataclasses.dataclass(frozen=True)
class Gate:
    """Lets a request through to viser, or refuses it with 403 and one line saying why."""

    tokens: AccessTokens
    """This launch's tokens."""
    bind_host: str
    """The address the server was told to bind (`--host`)."""

    def own_names(self, local_host: str) -> frozenset[str]:
        """The names this server answers to, for a connection that came in on `local_host`."""
        names = {*LOOPBACK_NAMES, self.bind_host.lower(), local_host.lower()}
        if self.bind_host in WILDCARD_HOSTS:  # on every interface: also the machine's own name
            names |= {socket.gethostname().lower(), socket.getfqdn().lower()}
        return frozenset(names)

    def admit(self, request: Request, local_address: Any) -> Admission:
        """The role `request` may act as, or why it is refused.

        Args:
            request: The HTTP request (a page, a file or a websocket upgrade).
            local_address: Where it came in: the connection's `(host, port, ...)` socket address.
        """
        local_host, local_port = str(local_address[0]), int(local_address[1])
        names = self.own_names(local_host)
        hosts, origins = request.headers.get_all("Host"), request.headers.get_all("Origin")
        if len(hosts) > 1 or len(origins) > 1:  # which one counts is up to whoever reads them: none
            return Admission(
                None, "refused: more than one Host or Origin header", http.HTTPStatus.BAD_REQUEST
            )
        host = _host_and_port(hosts[0] if hosts else "", 80)
        if host is None or host[1] != local_port or host[0] not in names:
            return Admission(None, "refused: the Host header does not name this server")
        if origins:
            parts = urlsplit(origins[0])
            where = _host_and_port(parts.netloc, 80) if parts.scheme == "http" else None
            if where is None or where[1] != local_port or where[0] not in names:
                return Admission(None, "refused: requests from pages of other sites are not accepted")
        role = self.tokens.role(_token(request, local_port))
        if role is None:
            return Admission(None, "refused: open the address that rune serve printed, with its ?token=")
        return Admission(role)

    def process_request(
        self,
        inner: Callable[[ServerConnection, Request], Response | Awaitable[Response | None] | None] | None,
    ) -> Callable[[ServerConnection, Request], Awaitable[Response | None]]:
        """A websockets `process_request` that checks the request first, then runs `inner`."""

        async def check(connection: ServerConnection, request: Request) -> Response | None:
            admission = self.admit(request, connection.local_address)
            if admission.role is None:
                return connection.respond(admission.status, f"{admission.reason}\n")
            response = None if inner is None else inner(connection, request)
            if isinstance(response, Awaitable):
                response = await response
            if response is not None:  # a page or a file (None: the websocket goes ahead)
                for name, value in SECURITY_HEADERS.items():
                    response.headers[name] = value
                token = _query_token(request)
                if token is not None:
                    port = int(connection.local_address[1])
                    response.headers["Set-Cookie"] = (
                        f"{cookie_name(port)}={token}; Path=/; HttpOnly; SameSite=Strict"
                    )
            return response

        return check

    def handler(
        self, inner: Callable[[ServerConnection], Awaitable[None]]
    ) -> Callable[[ServerConnection], Awaitable[None]]:
        """A websockets connection handler that runs `inner` on the connection seen through an inbox."""

        async def handle(connection: ServerConnection) -> None:
            assert connection.request is not None  # the handshake, checked above, is done
            role = self.admit(connection.request, connection.local_address).role or "labeller"
            address = connection.remote_address
            inbox = Inbox(role, f"{address[0]}:{address[1]}" if address else "an unknown address")
            _INBOX.set(inbox)
            await inner(FilteredConnection(connection, inbox))  # type: ignore[arg-type]

        return handle


class _RefusingProtocol(ServerProtocol):
    """websockets' server side, except that a request it cannot read is answered 400 Bad Request.

    websockets closes a connection whose request it cannot parse (a header line over 8 KiB, more
    than 128 headers, something that is not HTTP) without a word; a person's script is better
    told. Everything else, the failed handshake that websockets logs included, is unchanged.
    """

    def parse(self) -> Generator[None]:
        if self.state is CONNECTING:
            try:
                request = yield from Request.parse(self.reader.read_line)
            except Exception as error:
                self.handshake_exc = InvalidMessage("did not receive a valid HTTP request")
                self.handshake_exc.__cause__ = error
                reason = (
                    f"refused: not an HTTP request this server can read ({error or type(error).__name__})"
                )
                self.send_response(self.reject(http.HTTPStatus.BAD_REQUEST, f"{reason}\n"))
                yield
            self.events.append(request)
        yield from Protocol.parse(self)


def _refusing_connection(protocol: ServerProtocol, *args: Any, **kwargs: Any) -> ServerConnection:
    """websockets' `create_connection`, with `protocol` made a `_RefusingProtocol`.

    websockets builds the protocol just before calling this, so it has read nothing yet and its
    parser can start again as the subclass's.
    """
    protocol.__class__ = _RefusingProtocol
    protocol.parser = protocol.parse()
    next(protocol.parser)
    return ServerConnection(protocol, *args, **kwargs)


def _query_token(request: Request) -> str | None:
    values = parse_qs(urlsplit(request.path).query).get("token")
    return values[0] if values else None


def _token(request: Request, port: int) -> str | None:
    """The token of `request`: from the URL, else from this server's cookie."""
    token = _query_token(request)
    if token is not None:
        return token
    cookies = http.cookies.SimpleCookie()
    try:
        cookies.load("; ".join(request.headers.get_all("Cookie")))
    except http.cookies.CookieError:
        return None
    morsel = cookies.get(cookie_name(port))
    return None if morsel is None else morsel.value


def claim_tab(client: viser.ClientHandle) -> Role:
    """The role of `client`, whose connection runs this code; its inbox admits its widgets from now.

    A labeller if it cannot be told. Valid only in viser's async `on_client_connect` callbacks
    (see the module docstring).
    """
    inbox = _INBOX.get()
    if inbox is None:
        return "labeller"
    inbox.client = client
    return "operator" if inbox.role == "operator" else "labeller"


def start_viser(host: str, port: int, gate: Gate) -> viser.ViserServer:
    """A started `viser.ViserServer` whose every request passes `gate` first.

    Raises:
        RuntimeError: viser no longer starts its server with `websockets.asyncio.server.serve`,
            so the checks cannot be put in front of it.
    """
    original = websockets.asyncio.server.serve
    calls: list[bool] = []

    def serve(handler: Any, *args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        calls.append(True)
        kwargs["max_size"] = MAX_MESSAGE_BYTES  # viser asks for 50 MB, for uploads the app never takes
        kwargs["create_connection"] = _refusing_connection
        return original(
            gate.handler(handler), *args, process_request=gate.process_request(process_request), **kwargs
        )

    # viser prints a banner with its address but not the token, which the gate refuses: rune serve
    # prints the addresses that work instead.
    with _SWAP_LOCK, contextlib.redirect_stdout(io.StringIO()):
        websockets.asyncio.server.serve = serve  # type: ignore[misc,assignment]
        try:
            server = viser.ViserServer(host=host, port=port, verbose=False)
        finally:
            websockets.asyncio.server.serve = original  # type: ignore[misc]
    if not calls:
        server.stop()
        raise RuntimeError(
            f"viser {viser.__version__} no longer starts its server with websockets.asyncio.server.serve,"
            " so rune serve cannot check tokens: install the viser version pyproject.toml names"
        )
    # viser opens a public tunnel (share.viser.studio) to the server when any connected tab asks,
    # hidden share button or not. No tab may publish this server: those requests go unheard.
    for message in (viser._messages.ShareUrlRequest, viser._messages.ShareUrlDisconnect):
        server._websock_server.unregister_handler(message)
    return server


class QuietHandshakes(logging.Filter):
    """Drops websockets' report of a handshake that failed because of the client.

    A connection that sends nothing and closes (a port scan, a browser's speculative connection)
    or sends something that is not HTTP makes `websockets.server` log "opening handshake failed"
    with a traceback at ERROR. Those say nothing about this server and are dropped; any other
    record, a failure of the server's own handshake code included, is kept.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage() != "opening handshake failed" or not record.exc_info:
            return True
        error = record.exc_info[1]
        return not isinstance(error, InvalidHandshake | EOFError | ConnectionError | TimeoutError)


def is_loopback(host: str) -> bool:
    """Whether binding `host` keeps the server reachable from this machine only."""
    if host in WILDCARD_HOSTS:
        return False
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        addresses = {info[4][0] for info in socket.getaddrinfo(host, None)}
    except OSError:
        return False
    return all(ipaddress.ip_address(str(address)).is_loopback for address in addresses)


def exposure_warning(host: str, port: int) -> str | None:
    """What `rune serve` warns of when `--host` lets other machines in; None on a loopback host."""
    if is_loopback(host):
        return None
    where = "every network interface of this machine" if host in WILDCARD_HOSTS else host
    return (
        f"warning: listening on {where}, port {port}: anyone on a network that reaches it can open"
        " the page, and anyone who has the labeller URL can label; nothing is encrypted (no TLS),"
        " so the tokens can be read on the way. Use --host 127.0.0.1 unless that is what you want"
    )


def base_url(host: str, port: int) -> str:
    """`http://host:port/` as people open it (the machine's name for a wildcard bind)."""
    name = socket.gethostname() if host in WILDCARD_HOSTS else host
    if ":" in name:  # an IPv6 literal
        name = f"[{name}]"
    return f"http://{name}:{port}/"
