"""What the server hears from a tab: only what its page sends, small, at a person's pace.

viser 1.1.1 acts on whatever a connected client sends. Some of it is relayed: a
`GuiFormDirtyMessage` or `GuiFormSubmitMessage` goes to every other tab and stays in the
broadcast buffer that every tab opened later replays, so one labeller's websocket could flood
every page, the operator's included. Some of it is kept: a file upload's parts wait in memory
until the last one. And a message that does not decode, or decodes to fields its handler does
not expect, ends the connection with a traceback in the server's log.

The app's pages send four kinds of message, none of which viser relays:

- `ViewerCameraMessage`: the page's first message (viser builds the tab on it: the handshake)
  and again whenever the 3D view moves;
- `GuiUpdateMessage`: a click on a button or a typed value, for one of that tab's own widgets;
- `CommandTriggerMessage`: a hotkey, for one of that tab's own commands;
- `LocalStorageGetItemResponseMessage`: the browser's answer when the tab reads the name it
  remembers.

`Inbox.admit` lets exactly those through, each checked field by field, for widgets of the tab's
own client only (so a labeller cannot press the operator's buttons even by naming their ids), and
only while the tab keeps within `RATE` messages a second. Everything else is dropped before viser
sees it, with one log line per tab at most every `LOG_SECONDS`; a tab that goes on sending what
its page never sends (`STRIKES` dropped messages with no pause) is disconnected with close code
1008. Frames larger than `MAX_MESSAGE_BYTES` never get that far: websockets closes such a
connection (1009) as soon as the frame's header says how large it is, before reading it.

Where it hooks in. viser reads a connection's frames in one place, its `_message_consumer`,
which calls the connection's `recv()` and hands each frame to `Message.deserialize`.
`app.access.Gate.handler` gives viser a `FilteredConnection` in place of the websockets
connection: the same connection, except that `recv()` returns only frames that `Inbox.admit`
accepts. Everything the inbox holds belongs to its connection and goes with it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from typing import Any

import msgspec
import viser
import websockets.exceptions
from websockets.asyncio.server import ServerConnection

log = logging.getLogger(__name__)

MAX_MESSAGE_BYTES = 64 * 1024
"""The largest frame a tab may send (its largest real one, a typed name or run option, is <1 KiB)."""

RATE = 60.0
"""Messages a second a tab may send for long (viser's page sends its camera at most 50 times a
second while the view is dragged; clicks and keys are far fewer)."""

BURST = 120
"""Messages a tab may send at once above `RATE`."""

STRIKES = 50
"""Dropped messages in a row (one forgiven a second) after which a tab is disconnected."""

LOG_SECONDS = 10.0
"""At most one log line per tab this often about what it sent that was dropped."""


class _Camera(msgspec.Struct, tag="ViewerCameraMessage", tag_field="type", forbid_unknown_fields=True):
    wxyz: tuple[float, float, float, float]
    position: tuple[float, float, float]
    fov: float
    near: float
    far: float
    image_height: int
    image_width: int
    look_at: tuple[float, float, float]
    up_direction: tuple[float, float, float]


class _WidgetUpdate(msgspec.Struct, tag="GuiUpdateMessage", tag_field="type", forbid_unknown_fields=True):
    uuid: str
    updates: dict[str, Any]


class _Command(msgspec.Struct, tag="CommandTriggerMessage", tag_field="type", forbid_unknown_fields=True):
    uuid: str


class _StoredName(
    msgspec.Struct, tag="LocalStorageGetItemResponseMessage", tag_field="type", forbid_unknown_fields=True
):
    value: str | None
    error: str | None
    request_uuid: str


_PAGE_MESSAGES = msgspec.msgpack.Decoder(_Camera | _WidgetUpdate | _Command | _StoredName)
"""Decodes what the app's pages send, field by field; anything else fails to decode."""

_PAGE_KINDS = frozenset(
    str(kind.__struct_config__.tag) for kind in (_Camera, _WidgetUpdate, _Command, _StoredName)
)
"""The `type`s of those messages."""


@dataclasses.dataclass
class _Bucket:
    """A token bucket: `capacity` tokens, refilled at `rate` a second."""

    capacity: float
    rate: float
    tokens: float
    at: float

    def take(self, now: float) -> bool:
        """Spend a token if there is one."""
        self.tokens = min(self.capacity, self.tokens + (now - self.at) * self.rate)
        self.at = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class Inbox:
    """The filter on one connection's incoming frames (see the module docstring)."""

    def __init__(self, role: str, where: str, clock: Any = time.monotonic) -> None:
        """An inbox for a `role` tab connected from `where` (an address, for the log)."""
        self.role, self.where = role, where
        self.client: viser.ClientHandle | None = None
        """The tab's client once viser has built it; until then only the handshake is accepted."""
        self._clock = clock
        now = clock()
        self._pace = _Bucket(BURST, RATE, BURST, now)
        self._patience = _Bucket(STRIKES, 1.0, STRIKES, now)
        self.dropped = 0
        """Frames dropped so far."""
        self._unlogged = 0
        self._logged_at: float | None = None

    def admit(self, frame: bytes | str) -> bool | None:
        """True to pass `frame` on to viser, False to drop it, None to drop it and disconnect."""
        now = self._clock()
        why = self._refusal(frame, now)
        if why is None:
            return True
        self.dropped += 1
        self._unlogged += 1
        if self._logged_at is None or now - self._logged_at >= LOG_SECONDS:
            count = "" if self._unlogged == 1 else f" (and {self._unlogged - 1} more since the last report)"
            log.warning("dropped a message from the %s tab at %s: %s%s", self.role, self.where, why, count)
            self._logged_at, self._unlogged = now, 0
        if not self._patience.take(now):
            log.warning(
                "disconnected the %s tab at %s: it kept sending what its page never sends (%d dropped)",
                self.role,
                self.where,
                self.dropped,
            )
            return None
        return False

    def _refusal(self, frame: bytes | str, now: float) -> str | None:
        """Why `frame` is dropped, in a few words; None if it passes."""
        if not isinstance(frame, bytes):
            return "a text frame (pages send binary msgpack)"
        if not self._pace.take(now):
            return f"more than {RATE:.0f} messages a second"
        try:
            message = _PAGE_MESSAGES.decode(frame)
        except msgspec.DecodeError as error:  # ValidationError included: the wrong kind or fields
            kind = _kind(frame)
            if kind in _PAGE_KINDS:
                return f"a {kind} whose fields are not those its page sends ({_printable(error)})"
            if kind is not None:
                return f"a {_printable(kind)}, which its page never sends"
            return f"a frame that is not a message ({_printable(error)})"
        if isinstance(message, _Camera):
            return None
        if self.client is None:
            return f"a {type(message).__name__.lstrip('_')} before its tab was built"
        if isinstance(message, _WidgetUpdate):
            return _update_refusal(self.client, message)
        if isinstance(message, _Command):
            commands = self.client.gui._command_handle_from_uuid  # viser has no public lookup by id
            return None if message.uuid in commands else "a hotkey that is not one of its own"
        return None  # _StoredName: viser matches it to the request it answers, or ignores it


def _kind(frame: bytes) -> str | None:
    """The `type` a frame names, if it is a msgpack map that names one."""
    try:
        mapping = msgspec.msgpack.decode(frame)
    except msgspec.DecodeError:
        return None
    kind = mapping.get("type") if isinstance(mapping, dict) else None
    return kind if isinstance(kind, str) else None


def _printable(text: object) -> str:
    """At most 80 characters of `text`, on one line, escaped: it comes from the tab."""
    return repr(str(text)[:80])[1:-1]


def _update_refusal(client: viser.ClientHandle, message: _WidgetUpdate) -> str | None:
    """Why a widget update is refused: not this tab's widget, or not a value of that widget's kind."""
    handle = client.gui._gui_input_handle_from_uuid.get(message.uuid)  # viser has no public lookup by id
    if handle is None:
        return "a GuiUpdateMessage for a widget that is not one of its own"
    if set(message.updates) != {"value"}:
        return "a GuiUpdateMessage that sets more than a widget's value"
    if not _same_kind(handle.value, message.updates["value"]):
        return f"a GuiUpdateMessage with a value unlike its widget's ({type(handle.value).__name__})"
    return None


def _same_kind(current: object, value: object) -> bool:
    """Whether `value` can stand for a widget's `current` value, as viser's page would send it."""
    if isinstance(current, bool):
        return isinstance(value, bool)
    if isinstance(current, int | float):
        return isinstance(value, int | float) and not isinstance(value, bool)
    if isinstance(current, str):
        return isinstance(value, str)
    if isinstance(current, tuple):
        return (
            isinstance(value, list | tuple)
            and len(value) == len(current)
            and all(_same_kind(c, v) for c, v in zip(current, value, strict=True))
        )
    return False


class FilteredConnection:
    """A websockets server connection whose `recv` returns only the frames its `Inbox` admits.

    Everything else (sending, closing, the subprotocol) is the connection's own.
    """

    def __init__(self, connection: ServerConnection, inbox: Inbox) -> None:
        self._connection, self.inbox = connection, inbox

    def __getattr__(self, name: str) -> Any:
        return getattr(self._connection, name)

    async def recv(self, decode: bool | None = None) -> str | bytes:
        """The next admitted frame; a tab that will not stop is closed (1008) and this raises."""
        while True:
            frame = await self._connection.recv(decode)
            verdict = self.inbox.admit(frame)
            if verdict:
                return frame
            if verdict is None:
                await self._close()

    async def _close(self) -> None:
        """Close with 1008, discarding what the tab sends meanwhile; raises once it is closed."""
        # Read on while closing: a tab still sending would otherwise fill the connection's queue,
        # stop the reading, and never get to answer the close (10 s of close_timeout).
        closing = asyncio.ensure_future(self._connection.close(1008, "sent messages its page never sends"))
        try:
            while True:
                await self._connection.recv()
        except websockets.exceptions.ConnectionClosed:
            await closing
            raise
