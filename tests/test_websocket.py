"""What a tab's websocket may send: only what its page sends, small, at a person's pace, to itself.

A raw client with a valid token plays the attacker: it floods, sends what no page sends, names
other tabs' widgets, sends oversized and malformed frames, and connects and disconnects in a loop.
Every test checks that nothing reaches another tab (or a tab that opens later), that the server
logs no traceback and stays usable, and that a connection leaves nothing behind when it closes.
"""

from __future__ import annotations

import contextlib
import gc
import http.client
import logging
import os
import socket
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
import viser
import websockets.exceptions
import zstandard
from store_writer import make_segment
from test_app import FakeLauncher, make_run, wait_until
from websockets.sync.client import ClientConnection, connect

from app.config import ServeConfig
from app.server import App

SUBPROTOCOL = f"viser-v{viser.__version__}"

CAMERA = {
    "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 3.0],
    "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 600, "image_width": 800,
    "look_at": [0.0, 0.0, 0.0], "up_direction": [0.0, 0.0, 1.0],
}  # fmt: skip
"""What viser's page sends first (and when its camera moves): the server builds the tab on it."""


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


def _open(app: App, token: str, handshake: bool = True) -> ClientConnection:
    """A raw websocket as viser's page opens it; with `handshake`, the camera message that builds its tab."""
    port = _port(app)
    client = connect(
        f"ws://127.0.0.1:{port}/?token={token}", origin=f"http://127.0.0.1:{port}",
        subprotocols=[SUBPROTOCOL], open_timeout=10, max_size=None,  # type: ignore[list-item]
    )  # fmt: skip
    if handshake:
        client.send(msgspec.msgpack.encode(CAMERA))
    return client


def _decode(frame: bytes) -> list[dict[str, Any]]:
    """The messages of one frame of viser's wire format (sizes, zstd-compressed msgpack, buffers)."""
    size, compressed = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + compressed], max_output_size=size)
    messages: list[dict[str, Any]] = msgspec.msgpack.decode(inner)["messages"]
    return messages


def _replay(client: ClientConnection, seconds: float = 10.0) -> list[dict[str, Any]]:
    """What a newly opened tab receives until viser says its replay is done."""
    received: list[dict[str, Any]] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        messages = _decode(client.recv(timeout=deadline - time.monotonic()))  # type: ignore[arg-type]
        received += messages
        if any(m["type"] == "ReplayDoneMessage" for m in messages):
            return received
    raise AssertionError("the replay did not end")


def _tabs(app: App) -> int:
    return len(app._tabs)


def _widget(app: App, label: str) -> str:
    """The uuid of the first tab's widget labelled `label` (as its page would name it)."""
    for tab in list(app._tabs.values()):
        views = [tab.labelling, tab.progress, *([tab.controls] if tab.controls else [])]
        for view in views:
            for value in vars(view).values():
                props = getattr(value, "_impl", None)
                if props is not None and getattr(getattr(props, "props", None), "label", None) == label:
                    return str(props.uuid)
    raise AssertionError(f"no widget {label!r}")


def _closed_by_server(client: ClientConnection, seconds: float = 10.0) -> int | None:
    """The close code once the server closes `client` (None if it stays open for `seconds`)."""
    deadline = time.monotonic() + seconds
    try:
        while time.monotonic() < deadline:
            client.recv(timeout=deadline - time.monotonic())
    except TimeoutError:
        return None
    except websockets.exceptions.ConnectionClosed as closed:
        return closed.rcvd.code if closed.rcvd is not None else 1006
    return None


def test_a_labellers_flood_reaches_no_other_tab_and_no_later_one(
    app: App, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="app")
    with _open(app, app.tokens.operator) as operator:
        wait_until(lambda: _tabs(app) == 1)
        _replay(operator)
        with _open(app, app.tokens.labeller) as attacker:
            wait_until(lambda: _tabs(app) == 2)
            with contextlib.suppress(websockets.exceptions.ConnectionClosed):  # until it is cut off
                for kind in ("GuiFormSubmitMessage", "ShareUrlRequest", "FileTransferStartUpload"):
                    attacker.send(msgspec.msgpack.encode({"type": kind, "uuid": "x"}))
                for i in range(2000):  # viser relays these to every tab and keeps them for later ones
                    attacker.send(msgspec.msgpack.encode({"type": "GuiFormDirtyMessage", "uuid": f"x{i}"}))
            code = _closed_by_server(attacker)
        assert code == 1008  # it kept sending what no page sends: disconnected
        relayed = [m for frame in _frames(operator, 1.0) for m in frame]
        assert not [m for m in relayed if m["type"].startswith(("GuiForm", "ShareUrl"))]
    with _open(app, app.tokens.operator) as late:
        started = time.monotonic()
        replay = _replay(late, seconds=3.0)
        assert time.monotonic() - started < 3.0
    assert not [m for m in replay if m["type"].startswith("GuiForm")]
    dropped = [r for r in caplog.records if "dropped" in r.getMessage()]
    assert 1 <= len(dropped) <= 3, [r.getMessage() for r in dropped]  # rate-limited: not one per message
    assert not [r for r in caplog.records if r.exc_info]


def _frames(client: ClientConnection, seconds: float) -> list[list[dict[str, Any]]]:
    """Every frame `client` receives within `seconds`, decoded."""
    frames = []
    deadline = time.monotonic() + seconds
    with contextlib.suppress(TimeoutError, websockets.exceptions.ConnectionClosed):
        while time.monotonic() < deadline:
            frames.append(_decode(client.recv(timeout=deadline - time.monotonic())))  # type: ignore[arg-type]
    return frames


def test_a_labeller_cannot_press_another_tabs_widgets(app: App, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="app")
    with _open(app, app.tokens.operator) as operator, _open(app, app.tokens.labeller) as labeller:
        wait_until(lambda: _tabs(app) == 2)
        pause = _widget(app, "Pause training")
        labeller.send(
            msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": pause, "updates": {"value": True}})
        )
        time.sleep(0.5)
        assert app.active.store.get_run(app.active.run_id).status == "running"  # type: ignore[union-attr]
        assert any(
            "dropped" in r.getMessage() and "GuiUpdateMessage" in r.getMessage() for r in caplog.records
        )
        del operator


def test_an_oversized_message_closes_its_connection_before_it_is_read(app: App) -> None:
    with _open(app, app.tokens.labeller) as attacker:
        wait_until(lambda: _tabs(app) == 1)
        with contextlib.suppress(websockets.exceptions.ConnectionClosed):
            attacker.send(msgspec.msgpack.encode({"type": "GuiFormDirtyMessage", "uuid": "x" * 200_000}))
        assert _closed_by_server(attacker) == 1009
    with _open(app, app.tokens.operator) as late:
        assert not [m for m in _replay(late) if m["type"] == "GuiFormDirtyMessage"]


MALFORMED: list[bytes | str] = [
    os.urandom(64),
    "a text frame",
    msgspec.msgpack.encode({"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0]})[:-3],  # truncated
    msgspec.msgpack.encode([1, 2, 3]),  # not a map
    msgspec.msgpack.encode({"no": "type"}),
    msgspec.msgpack.encode({"type": "NoSuchMessage"}),
    msgspec.msgpack.encode({"type": "ViewerCameraMessage", "wxyz": "north"}),  # the right type, wrong fields
    msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": 5, "updates": []}),
]


def test_malformed_frames_are_dropped_without_a_traceback(app: App, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    with _open(app, app.tokens.labeller) as client:
        wait_until(lambda: _tabs(app) == 1)
        for frame in MALFORMED:
            client.send(frame)
        client.send(msgspec.msgpack.encode(CAMERA))  # still connected, still heard
        assert _closed_by_server(client, seconds=1.0) is None
    assert not [r for r in caplog.records if r.exc_info], [
        r.getMessage() for r in caplog.records if r.exc_info
    ]
    assert not [r for r in caplog.records if "Task exception" in r.getMessage()]


def test_duplicate_and_oversized_headers_are_refused_cleanly(app: App) -> None:
    port = _port(app)
    token = app.tokens.labeller

    def status(headers: list[tuple[str, str]]) -> int:
        with socket.create_connection(("127.0.0.1", port), timeout=10) as raw:
            lines = [f"GET /?token={token} HTTP/1.1", *(f"{name}: {value}" for name, value in headers)]
            raw.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
            response = http.client.HTTPResponse(raw)
            response.begin()
            return response.status

    assert status([("Host", f"127.0.0.1:{port}")]) == 200
    for headers in (
        [("Host", f"evil.example:{port}"), ("Host", f"127.0.0.1:{port}")],
        [("Host", f"127.0.0.1:{port}"), ("Host", f"127.0.0.1:{port}")],
        [
            ("Host", f"127.0.0.1:{port}"),
            ("Origin", "http://evil.example"),
            ("Origin", f"http://127.0.0.1:{port}"),
        ],
        [("Host", f"127.0.0.1:{port}"), ("X-Big", "y" * 10_000)],
        [("Host", f"127.0.0.1:{port}"), *((f"X-{i}", "y") for i in range(200))],
    ):
        assert status(headers) in (400, 403), headers[-1][0]


def _allocated() -> int:
    gc.collect()
    return tracemalloc.get_traced_memory()[0]


def test_connections_leave_nothing_behind(app: App) -> None:
    for _ in range(20):  # caches that fill once (viser's, the app's) are not growth
        with _open(app, app.tokens.labeller):
            pass
        with _open(app, app.tokens.labeller, handshake=False):
            pass
    wait_until(lambda: _tabs(app) == 0)
    tracemalloc.start()
    try:
        before = _allocated()
        for _ in range(150):
            with _open(app, app.tokens.labeller):  # a tab built and torn down
                pass
            with _open(app, app.tokens.labeller, handshake=False):  # a socket that never becomes a tab
                pass
        wait_until(lambda: _tabs(app) == 0 and not app.server._websock_server._live_connections)  # type: ignore[union-attr]
        grown = _allocated() - before
    finally:
        tracemalloc.stop()
    print(f"{grown / 1024:.0f} KiB for 300 connections")
    assert grown < 300 * 1024, f"{grown / 1024:.0f} KiB for 300 connections"
