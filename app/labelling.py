"""One tab's labelling view: the name prompt, the pair on screen, the four choices, undo, playback.

Each tab is its own lease holder: it claims one query at a time, so two tabs never see the same
pair, and a closed tab's lease goes back to the queue. A lease ends `lease_seconds` after the
person's last click or key press in the tab, however long the tab stays open: a forgotten tab
gives its pair back, says so, and claims nothing until the person presses "Continue labelling".
A callback reads the widgets, makes one store call and updates the widgets; rendering happens in
the clip worker, never here.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal

import viser

from app.clips import SPEEDS, clip_html, notice_html
from app.messages import plain
from app.runs import ActiveRun, instruction
from app.stats import RunSnapshot
from rune.store import StoreError, clean_annotator
from rune.types import Choice, Query

if TYPE_CHECKING:
    from app.server import App

CHOICES: tuple[tuple[Choice, str, Literal["1", "2", "3", "4"]], ...] = (
    ("left", "Left is better", "1"),
    ("right", "Right is better", "2"),
    ("equal", "Equally good", "3"),
    ("skip", "Can't tell", "4"),
)
"""Each choice with its button label and hotkey."""

UNDO_LABEL = "Undo last label"

CHOICE_WORDS: dict[Choice, str] = {
    "left": "left is better",
    "right": "right is better",
    "equal": "equally good",
    "skip": "can't tell",
}

REPEAT_GUARD_SECONDS = 0.25
"""A choice this soon after a pair appeared is ignored: a double click or a held key must not
answer a pair nobody has looked at yet."""

CONTINUE_LABEL = "Continue labelling"

NAME_KEY = "rune-annotator"
"""localStorage key that remembers the name typed in this browser."""


def after_choice_text(choice: Choice, query: Query) -> str:
    """What the tab says about a pair once it is answered (never before: it would bias the choice)."""
    return (
        f"Saved: *{CHOICE_WORDS[choice]}*. The reward models' disagreement on that pair was "
        f"{query.disagreement:.3f} (their mean P[right better] {query.mean_pref:.2f})."
    )


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} seconds" if seconds < 90 else f"{seconds / 60:.0f} minutes"


class LabellingView:
    """A tab's labelling state (lease holder, annotator, pair on screen) and the widgets showing it."""

    def __init__(self, client: viser.ClientHandle, app: App, holder: str) -> None:
        self.client, self.app, self.holder = client, app, holder
        self.run: ActiveRun = app.active
        self.annotator: str | None = None
        """The name typed into the prompt; None until labelling starts."""
        self.current: Query | None = None
        """The pair this tab holds the lease of."""
        self.shown_at: float | None = None
        """When its clip appeared (None while it renders); a label's `seconds` count from here."""
        self.active_at = time.monotonic()
        """When the person last clicked or pressed a key here; every lease ends `lease_seconds` later."""
        self.away = False
        """True once the tab went that long without a click: it holds no pair until they continue."""
        self.labelled = 0
        """Labels given in this tab to the current run (undo takes one back)."""
        self.speed = 1.0
        self._nonce = 0
        self._closed = False
        self._lock = threading.Lock()
        self._build(client.gui)

    # Widgets.

    def _build(self, gui: viser.GuiApi) -> None:
        self._title = gui.add_markdown(f"#### {plain(instruction(self.run.config.task))}")
        self._status = gui.add_markdown("")
        self._clip = gui.add_html(notice_html("Type your name below and press Start labelling."))
        self._name = gui.add_text("Your name", "", hint="Recorded with every label you give")
        self._start = gui.add_button("Start labelling", color="green")
        self._start.on_click(lambda _: self._on_start())
        self._choices = [
            gui.add_button(label, visible=False, hint=f"Hotkey {key}") for _, label, key in CHOICES
        ]
        for (choice, _, _), button in zip(CHOICES, self._choices, strict=True):
            button.on_click(self._choice_handler(choice))
        self._playback = gui.add_button_group("Playback", ("Replay", *SPEEDS), visible=False)
        self._playback.on_click(lambda event: self._on_playback(event.target.value))
        self._undo = gui.add_button(UNDO_LABEL, visible=False, hint="Hotkey U", color="gray")
        self._undo.on_click(lambda _: self._on_undo())
        self._continue = gui.add_button(CONTINUE_LABEL, visible=False, color="green")
        self._continue.on_click(lambda _: self._on_continue())
        self._note = gui.add_markdown("")
        if not self.run.human:
            self._show_scripted()

    def _show_scripted(self) -> None:
        self._name.visible = self._start.visible = False
        teacher = self.run.config.teacher
        self._clip.content = notice_html(
            f"This run is labelled by the scripted teacher “{teacher}”: its progress is on the right."
        )

    def _show_labelling_widgets(self) -> None:
        self._name.visible = self._start.visible = False
        for button in (*self._choices, self._playback, self._undo):
            button.visible = True
        gui = self.client.gui
        for choice, label, key in CHOICES:
            gui.add_command(label, hotkey=key).on_trigger(self._choice_handler(choice))
        gui.add_command(UNDO_LABEL, hotkey="U").on_trigger(lambda _: self._on_undo())

    def _choice_handler(self, choice: Choice) -> Callable[[Any], None]:
        return lambda _: self._on_choice(choice)

    def prefill_name(self) -> None:
        """Fill the name prompt with the name this browser used last (waits briefly for it)."""
        try:
            name = self.client.local_storage.get_item(NAME_KEY, timeout=2.0)
        except (RuntimeError, TimeoutError):
            return
        if name and not self._name.value:
            self._name.value = name  # type: ignore[misc]  # viser's setter is typed wider than its getter

    # Callbacks.

    def _on_start(self) -> None:
        name = clean_annotator(self._name.value)
        if not name:
            self._note.content = "**Type your name first:** it is recorded with every label."
            return
        with self._lock:
            if self.annotator is not None or not self.run.human:
                return
            self.annotator, self.active_at = name, time.monotonic()
            self._show_labelling_widgets()
            self._note.content = (
                f"Labelling as **{plain(name)}**. Hotkeys: 1 left, 2 right, 3 equal, 4 can't tell, U undo"
            )
            self._advance()
        self.client.local_storage.set_item(NAME_KEY, name)

    def _on_choice(self, choice: Choice) -> None:
        with self._lock:
            query, shown_at = self.current, self.shown_at
            if self.annotator is None or query is None or shown_at is None:
                return
            self.active_at = time.monotonic()
            seconds = self.active_at - shown_at
            if seconds < REPEAT_GUARD_SECONDS:
                return
            try:
                self.run.store.submit_label(query.id, self.holder, choice, self.annotator, "human", seconds)
            except StoreError as error:
                self._trouble("That answer was not saved", error)
            else:
                self.app.problems.clear()  # the store takes writes again
                self.labelled += 1
                self._note.content = after_choice_text(choice, query)
            self._advance()

    def _on_undo(self) -> None:
        with self._lock:
            if self.annotator is None or self.away:
                return
            self.active_at = time.monotonic()
            try:
                query = self.run.store.undo_last(self.holder, self.app.config.lease_seconds)
            except StoreError as error:
                self._trouble("Cannot undo", error)
                return
            if query is None:
                self._note.content = "Nothing to undo: this tab has given no label in this session."
                return
            self.labelled -= 1
            self.current, self.shown_at = query, None
            self._note.content = "Label taken back: choose again."
            self._show()

    def _on_playback(self, value: str) -> None:
        with self._lock:
            self.speed = SPEEDS.get(value, self.speed)
            if self.shown_at is not None:
                self.active_at = time.monotonic()
                self._show()

    def _on_continue(self) -> None:
        with self._lock:
            if not self.away:
                return
            self.away, self.active_at, self._continue.visible = False, time.monotonic(), False
            self._note.content = "Welcome back."
            self._advance()

    # Calls from the app's threads.

    def refresh(self, snapshot: RunSnapshot) -> None:
        """The monitor's tick: follow a new run, pick up waiting pairs, give up an idle tab's pair."""
        with self._lock:
            if self._closed:
                return
            if self.app.active is not self.run:
                self._follow(self.app.active)
            if self.annotator is not None and self.run.human and not self.away:
                if self._lease_left() <= 0:
                    self._step_away()
                elif self.current is None and snapshot.run_id == self.run.run_id and snapshot.session_waiting:
                    self._advance()
                elif self.current is None or self.shown_at is None:
                    self._show()  # the idle text follows the trainer; a rendered clip appears
            self._status.content = self._status_text(snapshot)

    def clip_ready(self, query_id: int) -> None:
        """The clip worker finished a clip: show it if this tab waits for it, or for any pair."""
        with self._lock:
            if self._closed or self.annotator is None or not self.run.human or self.away:
                return
            if self.current is None:
                self._advance()
            elif self.current.id == query_id and self.shown_at is None:
                self._show()

    def close(self) -> None:
        """The tab is gone: give its pair back to the queue; nothing it does afterwards counts."""
        with self._lock:
            self._closed = True
            try:
                self.run.store.release(self.holder)
            except StoreError as error:  # its lease runs out on its own
                self.app.problems.report(str(error))

    # Helpers; the lock is held.

    def _follow(self, run: ActiveRun) -> None:
        """A new run started from some tab: drop this tab's lease in the old one, start over."""
        try:
            self.run.store.release(self.holder)
        except StoreError as error:  # its lease runs out on its own
            self.app.problems.report(str(error))
        self.run, self.current, self.shown_at, self.labelled = run, None, None, 0
        self._title.content = f"#### {plain(instruction(run.config.task))}"
        if not run.human:
            self._show_scripted()
        elif self.annotator is not None:
            self._advance()

    def _lease_left(self) -> float:
        """Seconds until the lease time has passed since the person's last click or key press."""
        return self.app.config.lease_seconds - (time.monotonic() - self.active_at)

    def _advance(self) -> None:
        """Lease the next pair, until the lease time after the last click, and show it (or say why
        there is none). Leases are never renewed: a tab nobody uses must give its pair back."""
        if self.away:
            return
        self.current, self.shown_at = None, None
        if (left := self._lease_left()) <= 0:
            self._step_away()
            return
        try:
            self.current = self.run.store.claim_next(self.run.run_id, self.holder, left)
        except StoreError as error:
            self._trouble("Cannot fetch a pair", error)
        if self.current is not None:
            self.app.clips.wake()
        self._show()

    def _step_away(self) -> None:
        """Nobody clicked for the lease time: give the pair back now and wait for the person."""
        try:
            self.run.store.release(self.holder)  # its lease ends now anyway; say so to the queue at once
        except StoreError as error:
            self.app.problems.report(str(error))
        self.away, self.current, self.shown_at = True, None, None
        self._set_enabled(False)
        self._continue.visible = True
        self._clip.content = notice_html(
            f"Nothing was chosen for {_minutes(self.app.config.lease_seconds)}, so your pair went back to"
            f" the others. Press “{CONTINUE_LABEL}” when you are back."
        )

    def _trouble(self, what: str, error: StoreError) -> None:
        """Say in the tab what went wrong, and print it once in the terminal."""
        self._note.content = f"**{what}:** {plain(error)}"
        self.app.problems.report(str(error))

    def _show(self) -> None:
        query = self.current
        if query is None:
            self._set_enabled(False)
            self._clip.content = notice_html(self._idle_text(self.app.snapshot))
            return
        clip, clips = self.app.clips.clip(query.id), self.app.clips
        failure = None if clips.broken else clips.failure(query.id)
        if clip is not None:
            self._nonce += 1
            self._clip.content = clip_html(query.id, clip, self.speed, self._nonce)
        elif failure is not None:  # this pair only: it can be skipped
            self._clip.content = notice_html(
                f"This pair cannot be shown ({failure}). Answer “Can't tell”.", query.id
            )
        else:
            self._clip.content = notice_html(clips.broken or "Rendering this pair…", query.id)
        if clip is not None or failure is not None:
            self.shown_at = self.shown_at or time.monotonic()
        self._set_enabled(self.shown_at is not None)

    def _set_enabled(self, enabled: bool) -> None:
        for button in self._choices:
            button.disabled = not enabled

    def _idle_text(self, snapshot: RunSnapshot) -> str:
        if not snapshot.exists or snapshot.run_id != self.run.run_id:
            return "Waiting for the trainer to start the run…"
        if snapshot.status == "finished":
            return "The run is finished: thank you for labelling!"
        if snapshot.status == "failed":
            return "The trainer has stopped; the operator can resume it (Run tab). Your labels are saved."
        phase = snapshot.phase or "starting"
        return f"Nothing to label right now: the trainer is {phase}. {snapshot.next_pairs}"

    def _status_text(self, snapshot: RunSnapshot) -> str:
        same_run = snapshot.exists and snapshot.run_id == self.run.run_id
        parts = []
        if self.current is not None:
            parts.append(f"Pair #{self.current.id}")
        if same_run and snapshot.session is not None and snapshot.session_waiting:
            parts.append(f"{snapshot.session_waiting} unanswered in feedback session {snapshot.session}")
        if self.annotator is not None:
            parts.append(f"{plain(self.annotator)}: {self.labelled} labels")
        if same_run:
            parts.append(f"run: {snapshot.labels_used} of {snapshot.budget} labels")
        return " · ".join(parts)
