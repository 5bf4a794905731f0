"""Who can reach the labelling app: tokens, Host and Origin checks, silent connections, warnings.

Everything here talks to a real app on 127.0.0.1 with raw HTTP and websocket clients, so the
requests can carry headers no browser would send (a foreign Origin, a rebound Host).
"""

from __future__ import annotations

import contextlib
import http.client
import logging
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest
import viser
import websockets.exceptions
from store_writer import make_segment
from test_app import FakeLauncher, make_run
from websockets.sync.client import connect

from app.config import ServeConfig
from app.server import App

SUBPROTOCOL = f"viser-v{viser.__version__}"


@contextlib.contextmanager
def served(tmp_path: Path) -> Iterator[App]:
    """An app on 127.0.0.1 serving a small scripted-teacher run (no clips, no trainer)."""
    rng = np.random.default_rng(0)
    config = make_run(tmp_path / "runs" / "demo", [make_segment(rng) for _ in range(3)], 2, "oracle")
    app = App(ServeConfig(port=0, train=config), launcher=FakeLauncher())
    app.start()
    try:
        yield app
    finally:
        app.stop()


@pytest.fixture
def app(tmp_path: Path) -> Iterator[App]:
    with served(tmp_path) as app:
        yield app


def _port(app: App) -> int:
    assert app.server is not None
    return app.server.get_port()


def _get(app: App, path: str, headers: dict[str, str] | None = None) -> http.client.HTTPResponse:
    """GET `path` from the app at 127.0.0.1 with the given headers (Host defaults to the app's)."""
    conn = http.client.HTTPConnection("127.0.0.1", _port(app), timeout=10)
    sent = {"Host": f"127.0.0.1:{_port(app)}", **(headers or {})}
    conn.putrequest("GET", path, skip_host=True, skip_accept_encoding=True)
    for name, value in sent.items():
        conn.putheader(name, value)
    conn.endheaders()
    response = conn.getresponse()
    response.read()
    conn.close()
    return response


def _websocket(app: App, query: str = "", **headers: str) -> None:
    """Open and close a websocket to the app at 127.0.0.1, as viser's client opens it."""
    origin = headers.pop("origin", f"http://127.0.0.1:{_port(app)}")
    url = f"ws://127.0.0.1:{_port(app)}/{query}"
    with connect(url, origin=origin, subprotocols=[SUBPROTOCOL], additional_headers=headers, open_timeout=10):
        pass


def test_the_page_needs_a_token_of_this_launch(app: App) -> None:
    assert _get(app, "/").status == 403
    assert _get(app, "/?token=guess").status == 403
    labeller, operator = app.tokens.labeller, app.tokens.operator
    assert labeller != operator and len(labeller) >= 40
    assert app.url.endswith(f"/?token={labeller}") and app.operator_url.endswith(f"/?token={operator}")
    assert _get(app, f"/?token={labeller}x").status == 403
    page = _get(app, f"/?token={labeller}")
    assert page.status == 200 and page.getheader("X-Frame-Options") == "DENY"
    cookie = page.getheader("Set-Cookie") or ""
    assert cookie.startswith(f"rune-token-{_port(app)}={labeller};")
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
    assert _get(app, "/", {"Cookie": f"rune-token-{_port(app)}={labeller}"}).status == 200
    assert _get(app, "/", {"Cookie": f"rune-token-1={labeller}"}).status == 403  # another port's
    assert _get(app, f"/?token={operator}").status == 200


def test_a_foreign_host_or_origin_is_refused_even_with_the_token(app: App) -> None:
    port = _port(app)
    assert _get(app, "/", {"Host": f"evil.example:{port}", "Origin": "http://evil.example"}).status == 403
    token = app.tokens.labeller
    for host in (f"localhost:{port}", f"[::1]:{port}", f"127.0.0.1:{port}"):
        assert _get(app, f"/?token={token}", {"Host": host}).status == 200
    for host in (f"evil.example:{port}", f"127.0.0.1:{port + 1}", "127.0.0.1", "", "[::1"):
        assert _get(app, f"/?token={token}", {"Host": host}).status == 403, host  # DNS rebinding
    assert _get(app, f"/?token={token}", {"Origin": f"http://127.0.0.1:{port}"}).status == 200
    for origin in ("http://evil.example", f"http://evil.example:{port}", "null", f"https://127.0.0.1:{port}"):
        assert _get(app, f"/?token={token}", {"Origin": origin}).status == 403, origin


def test_the_websocket_refuses_a_foreign_origin_and_a_missing_token(app: App) -> None:
    port = _port(app)
    for refusal in ({"query": "", "origin": "http://evil.example"}, {"query": ""}, {"query": "?token=guess"}):
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            _websocket(app, **refusal)
        assert refused.value.response.status_code == 403, refusal
    token = app.tokens.labeller
    for origin in ("http://evil.example", f"http://localhost.evil.example:{port}"):
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            _websocket(app, f"?token={token}", origin=origin)
        assert refused.value.response.status_code == 403, origin
    _websocket(app, f"?token={token}")
    _websocket(app, Cookie=f"rune-token-{port}={token}")  # as a page opens it, with its cookie


def test_no_tab_can_publish_the_server_through_a_share_tunnel(
    app: App, monkeypatch: pytest.MonkeyPatch
) -> None:
    opened: list[object] = []

    class Tunnel:  # stands in for viser's tunnel to share.viser.studio
        def __init__(self, *args: object) -> None:
            opened.append(args)
            raise OSError("no tunnels in tests")

    monkeypatch.setattr(viser._viser, "ViserTunnel", Tunnel)
    url = f"ws://127.0.0.1:{_port(app)}/?token={app.tokens.labeller}"
    with connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10) as client:  # type: ignore[list-item]
        client.send(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
        time.sleep(0.5)
    assert opened == []


def test_a_connection_that_sends_nothing_prints_no_traceback(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    # viser adds a filter of its own to this logger at its first page request, in every server of
    # the process, and it stays: start without it, as a fresh `rune serve` does.
    monkeypatch.setattr(logging.getLogger("websockets.server"), "filters", [])
    caplog.set_level(logging.DEBUG, logger="websockets")
    with served(tmp_path) as app:
        for payload in (b"", b"\x16\x03\x01\x02\x00"):  # nothing; a TLS hello to the HTTP port
            with socket.create_connection(("127.0.0.1", _port(app)), timeout=5) as raw:
                raw.sendall(payload)
            time.sleep(0.3)
        assert not [record for record in caplog.records if record.exc_info]
        assert _get(app, f"/?token={app.tokens.labeller}").status == 200  # still serving


def test_quiet_handshakes_keeps_the_servers_own_errors() -> None:
    from app.access import QuietHandshakes

    def record(error: BaseException) -> logging.LogRecord:
        return logging.LogRecord(
            "websockets.server", logging.ERROR, __file__, 1, "opening handshake failed", (),
            (type(error), error, None),
        )  # fmt: skip

    quiet = QuietHandshakes()
    assert not quiet.filter(record(websockets.exceptions.InvalidMessage("no HTTP request")))
    assert not quiet.filter(record(EOFError()))
    assert quiet.filter(record(RuntimeError("a bug in process_request")))
    assert quiet.filter(logging.LogRecord("websockets.server", logging.ERROR, __file__, 1, "other", (), None))


def test_rune_serve_prints_both_addresses_and_warns_when_exposed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.access import exposure_warning
    from app.server import startup_lines

    with served(tmp_path) as app:
        assert "Websocket" not in capsys.readouterr().out  # viser's banner: addresses without the token
        lines = startup_lines(app)
    assert lines[0].startswith(f"{app.url}  (run demo in ")
    assert app.operator_url in lines[1] and not any("warning" in line for line in lines)
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        assert exposure_warning(host, 8080) is None, host
    everywhere = exposure_warning("0.0.0.0", 8080)
    assert everywhere is not None and "every network interface" in everywhere and "no TLS" in everywhere
    lan = exposure_warning("192.168.1.20", 8080)
    assert lan is not None and "192.168.1.20" in lan and "anyone" in lan
