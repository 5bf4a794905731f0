"""One tab's labelling session without its widgets: the lease it holds, its undo, its idle time.

Each tab is its own lease holder: it claims one query at a time, so two tabs never see the same
pair, and a closed tab's lease goes back to the queue. A lease ends `lease_seconds` after the
person's last interaction with the tab (a choice, undo, replay, "continue"), however long the tab
stays open: a forgotten tab gives its pair back and claims nothing until the person continues.
When the app starts another run, the session gives up its pair in the old one and follows.
Once the run asks for no more labels (its budget is spent, or it has finished), the session gives
its pair back and ends the labelling, whatever the idle time: that is never a forgotten tab.

`LabellingSession` makes the store calls and keeps this state; every method returns an `Update`
saying what the tab should show, and `app.labelling.LabellingView` draws it. Nothing here
imports viser, so the whole state machine is tested on a real store without a browser. A store
fault never leaves a method: it becomes a message in the `Update` (and is printed once).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from typing import Protocol

from app.messages import ProblemLog, plain
from app.runs import ActiveRun
from app.stats import RunSnapshot
from rune.store import StoreError, clean_annotator
from rune.types import Choice, Query

log = logging.getLogger(__name__)

CHOICE_WORDS: dict[Choice, str] = {
    "left": "left is better",
    "right": "right is better",
    "equal": "equally good",
    "skip": "can't tell",
}

REPEAT_GUARD_SECONDS = 0.25
"""A choice this soon after a pair appeared is ignored: a double click or a held key must not
answer a pair nobody has looked at yet."""


TRAINER_STOPPED = (
    "The trainer has stopped, so no new pairs come until the operator resumes it. Every label you"
    " gave is saved."
)
"""What a tab with nothing to label says while the run has failed (a labeller's tab has no Run tab,
so it names who can act, not where)."""

PAUSED = (
    "The operator has paused the training: new pairs come once it goes on. Every label you gave is saved."
)
"""What a tab with nothing to label says while the operator holds the trainer (pairs already asked
are still shown: their labels count when it goes on)."""


def after_choice_text(choice: Choice, query: Query) -> str:
    """What the tab says about a pair once it is answered (never before: it would bias the choice)."""
    return (
        f"Saved: *{CHOICE_WORDS[choice]}*. The reward models' disagreement on that pair was "
        f"{query.disagreement:.3f} (their mean P[right better] {query.mean_pref:.2f})."
    )


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} seconds" if seconds < 90 else f"{seconds / 60:.0f} minutes"


class ClipSource(Protocol):
    """The clips a session shows (`app.clips.ClipWorker`): rendered elsewhere, never by the session."""

    @property
    def broken(self) -> str | None:
        """Why no clip can be rendered at all, or None."""

    @property
    def stalled(self) -> str | None:
        """Why clips are not being saved just now (they go on by themselves), or None."""

    def clip(self, query_id: int) -> bytes | None:
        """The query's rendered clip, or None while it is not rendered (yet)."""

    def failure(self, query_id: int) -> str | None:
        """Why the query's clip could not be rendered, or None."""

    def wake(self) -> None:
        """A pair was claimed: render what is wanted now."""


@dataclasses.dataclass(frozen=True)
class Screen:
    """What the clip area and the choice buttons show."""

    query: Query | None
    """The pair this tab holds, or None (nothing to label, or the person is away)."""
    clip: bytes | None
    """Its clip, to play; None while it renders or when it cannot be shown."""
    notice: str | None
    """Plain text in place of the clip (rendering, a pair that cannot be shown, why there is no
    pair); None exactly when `clip` is shown."""
    answerable: bool
    """The choices count: the pair has been on screen (its clip, or why it cannot be shown)."""
    away: bool
    """The tab gave its pair back for want of a click and waits for the person to continue."""
    ended: bool = False
    """The run asks no one for labels any more (its budget is spent, or it has finished): the tab
    shows what the labels did instead of the choices."""

    def __post_init__(self) -> None:
        if (self.clip is None) == (self.notice is None):
            raise ValueError("a screen shows either a clip or a notice")
        if self.ended and (self.query is not None or self.away):
            raise ValueError("an ended run has no pair to show and no lease to give back")
        if self.clip is not None and self.query is None:
            raise ValueError("a clip belongs to a pair")
        if self.answerable and self.query is None:
            raise ValueError("only a pair can be answered")


@dataclasses.dataclass(frozen=True)
class Update:
    """What one call to the session changes in the tab; a None field leaves that part as it is."""

    screen: Screen | None = None
    """The clip area and the buttons, to redraw."""
    note: str | None = None
    """The message under the buttons (markdown, anything quoted passed through `plain`)."""
    started: bool = False
    """Labelling began with this call: show the choices."""


class LabellingSession:
    """One lease holder's labelling: the pair it holds, who answers, undo, idle time, the run."""

    def __init__(
        self,
        active: Callable[[], ActiveRun],
        holder: str,
        lease_seconds: float,
        clips: ClipSource,
        problems: ProblemLog | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_label: Callable[[], None] = lambda: None,
    ) -> None:
        """Label the run that `active` names (asked again at every `tick`) as `holder`.

        Args:
            active: The run the app serves now; when it changes, the session follows at its next tick.
            holder: The tab's lease holder id in the store.
            lease_seconds: A lease ends this long after the person's last interaction.
            clips: Where the pairs' clips come from.
            problems: Store faults are printed here, once each (default: this module's log).
            clock: Seconds, for the idle time (tests pass their own).
            on_label: Called once each label is saved (the app then reads the run again at once).
        """
        self._active, self.holder, self.lease_seconds = active, holder, lease_seconds
        self._clips, self._clock = clips, clock
        self._problems = ProblemLog(log) if problems is None else problems
        self._on_label = on_label
        self._run = active()
        self._snapshot = RunSnapshot(self._run.run_id, exists=False)
        self._annotator: str | None = None
        self._current: Query | None = None
        self._shown_at: float | None = None
        self._active_at = clock()
        self._away = False
        self._labelled = 0
        self._closed = False
        self._lock = threading.Lock()
        self._screen: Screen | None = None  # what the call in progress has to redraw
        self._note: str | None = None  # what it has to say

    # What the tab shows besides the pair.

    @property
    def run(self) -> ActiveRun:
        """The run this session labels."""
        return self._run

    @property
    def annotator(self) -> str | None:
        """The name labels are given under; None until labelling starts."""
        return self._annotator

    @property
    def current(self) -> Query | None:
        """The pair this tab holds the lease of."""
        return self._current

    @property
    def labelled(self) -> int:
        """Labels given in this session to the current run (undo takes one back)."""
        return self._labelled

    @property
    def away(self) -> bool:
        """True once the lease time passed without an interaction, until the person continues."""
        return self._away

    @property
    def ended(self) -> bool:
        """True while the run, as last read, asks for no more labels: its budget is spent or it has
        finished. Nobody is then sent away for want of a click."""
        snapshot = self._snapshot
        if not snapshot.exists or snapshot.run_id != self._run.run_id:
            return False
        return snapshot.status == "finished" or snapshot.budget_spent

    # The person's actions.

    def start(self, name: str) -> Update | None:
        """Start labelling as `name` (as `clean_annotator` makes it): claim and show the first pair.

        None when it is ignored: labelling already started, or a scripted teacher labels the run.
        """
        name = clean_annotator(name)
        if not name:
            return Update(note="**Type your name first:** it is recorded with every label.")
        with self._lock:
            if self._closed or self._annotator is not None or not self._run.human:
                return None
            self._annotator, self._active_at = name, self._clock()
            return self._finish(self._advance, started=True)

    def choose(self, choice: Choice) -> Update | None:
        """Answer the pair on screen and show the next one.

        None when it is ignored: no pair on screen (rendering, none held, the tab closed), or the
        pair appeared less than `REPEAT_GUARD_SECONDS` ago. A pair whose lease is gone (expired,
        given back) is not answered: the store refuses, and the update says so.
        """
        with self._lock:
            query, shown_at = self._current, self._shown_at
            if self._closed or self._annotator is None or query is None or shown_at is None:
                return None
            self._active_at = self._clock()
            seconds = self._active_at - shown_at
            if seconds < REPEAT_GUARD_SECONDS:
                return None
            return self._finish(lambda: self._submit(query, choice, seconds))

    def undo(self) -> Update | None:
        """Take back this tab's last label, while its feedback session is open, and show its pair again.

        None when it is ignored: labelling not started, the person away, the run asking for no
        more labels, or the tab closed.
        """
        with self._lock:
            if self._closed or self._annotator is None or self._away or self.ended:
                return None
            self._active_at = self._clock()
            return self._finish(self._undo)

    def replay(self) -> Update | None:
        """The person replays the pair (or changes its speed): redraw it; it counts as a click.

        None when no pair is on screen.
        """
        with self._lock:
            if self._closed or self._shown_at is None:
                return None
            self._active_at = self._clock()
            return self._finish(self._show)

    def resume(self) -> Update | None:
        """The person is back after the tab gave its pair back: claim one again.

        None unless the tab is away.
        """
        with self._lock:
            if self._closed or not self._away:
                return None
            self._away, self._active_at = False, self._clock()
            return self._finish(self._welcome)

    # Calls from the app's threads.

    def tick(self, snapshot: RunSnapshot) -> Update | None:
        """The monitor's tick: follow a new run, pick up waiting pairs, give up an idle tab's pair.

        None once the session is closed.
        """
        with self._lock:
            if self._closed:
                return None
            self._snapshot = snapshot
            return self._finish(self._tick)

    def clip_ready(self, query_id: int) -> Update | None:
        """A clip was rendered: show it if this tab waits for it, or claim a pair if it holds none.

        None when that changes nothing here.
        """
        with self._lock:
            if self._closed or self._annotator is None or not self._run.human or self._away or self.ended:
                return None
            if self._current is None:
                return self._finish(self._advance)
            if self._current.id == query_id and self._shown_at is None:
                return self._finish(self._show)
            return None

    def close(self) -> None:
        """The tab is gone: give its pair back to the queue; nothing it does afterwards counts."""
        with self._lock:
            self._closed = True
            self._release()

    # Steps; the lock is held.

    def _finish(self, step: Callable[[], None], started: bool = False) -> Update:
        """Run `step` and collect what it has the tab redraw and say."""
        self._screen, self._note = None, None
        step()
        update = Update(self._screen, self._note, started)
        self._screen, self._note = None, None
        return update

    def _tick(self) -> None:
        if (run := self._active()) is not self._run:
            self._follow(run)
        if self._annotator is None or not self._run.human:
            return
        if self.ended:  # even for a tab that was sent away: the person did nothing wrong
            self._end()
            return
        if self._away:
            return
        snapshot = self._snapshot
        if self._current is not None and self._lease_left() <= 0:  # idle with nothing shown is not away
            self._step_away()
        elif self._current is None and snapshot.run_id == self._run.run_id and snapshot.session_waiting:
            self._advance()
        elif self._current is None or self._shown_at is None:
            self._show()  # the idle text follows the trainer; a rendered clip appears

    def _submit(self, query: Query, choice: Choice, seconds: float) -> None:
        assert self._annotator is not None
        try:
            self._run.store.submit_label(query.id, self.holder, choice, self._annotator, "human", seconds)
        except StoreError as error:
            self._trouble("That answer was not saved", error)
        else:
            self._problems.clear()  # the store takes writes again
            self._labelled += 1
            self._note = after_choice_text(choice, query)
            self._on_label()
        self._advance()

    def _undo(self) -> None:
        try:
            query = self._run.store.undo_last(self.holder, self.lease_seconds)
        except StoreError as error:
            self._trouble("Cannot undo", error)
            return
        if query is None:
            self._note = "Nothing to undo: this tab has given no label in this session."
            return
        self._labelled -= 1
        self._current, self._shown_at = query, None
        self._note = "Label taken back: choose again."
        self._show()

    def _welcome(self) -> None:
        self._note = "Welcome back."
        self._advance()

    def _follow(self, run: ActiveRun) -> None:
        """A new run started from some tab: drop this tab's lease in the old one, start over."""
        self._release()
        self._run, self._current, self._shown_at, self._labelled = run, None, None, 0
        if run.human and self._annotator is not None:
            self._advance()

    def _lease_left(self) -> float:
        """Seconds until the lease time has passed since the person's last interaction."""
        return self.lease_seconds - (self._clock() - self._active_at)

    def _advance(self) -> None:
        """Lease the next pair, until the lease time after the last interaction, and show it (or
        say why there is none). Leases are never renewed: a tab nobody uses must give its pair back."""
        if self._away:
            return
        if self.ended:
            self._end()
            return
        self._current, self._shown_at = None, None
        if (left := self._lease_left()) <= 0:
            self._step_away()
            return
        try:
            self._current = self._run.store.claim_next(
                self._run.run_id, self.holder, left, annotator=self._annotator
            )
        except StoreError as error:
            self._trouble("Cannot fetch a pair", error)
        if self._current is not None:
            self._clips.wake()
        self._show()

    def _step_away(self) -> None:
        """Nobody interacted for the lease time: give the pair back now and wait for the person."""
        held = self._current is not None
        self._release()  # its lease ends now anyway; say so to the queue at once
        self._away, self._current, self._shown_at = True, None, None
        text = f"Nothing was chosen for {_minutes(self.lease_seconds)}"
        text += ", so your pair went back to the others." if held else "; new pairs are waiting."
        self._screen = Screen(None, None, text, answerable=False, away=True)

    def _end(self) -> None:
        """The run asks for no more labels: give back the pair this tab holds (its session is
        closed, so nobody would be shown it again) and say why there are no choices."""
        if self._current is not None:
            self._release()
        self._away, self._current, self._shown_at = False, None, None
        snapshot = self._snapshot
        if snapshot.status == "finished":
            text = "The run is finished: thank you for labelling! Here is what the labels did."
        else:
            text = (
                f"The run has all its {snapshot.budget} labels: thank you for labelling! It trains on"
                " with them; here is what they did so far."
            )
        self._screen = Screen(None, None, text, answerable=False, away=False, ended=True)

    def _release(self) -> None:
        try:
            self._run.store.release(self.holder)
        except StoreError as error:  # its lease runs out on its own
            self._problems.report(str(error))

    def _trouble(self, what: str, error: StoreError) -> None:
        """Say in the tab what went wrong, and print it once in the terminal."""
        self._note = f"**{what}:** {plain(error)}"
        self._problems.report(str(error))

    def _show(self) -> None:
        query = self._current
        if query is None:
            self._screen = Screen(None, None, self._idle_text(), answerable=False, away=False)
            return
        clips = self._clips
        clip = clips.clip(query.id)
        failure = None if clips.broken else clips.failure(query.id)
        notice = None
        if clip is None and failure is not None:  # this pair only: it can be skipped
            notice = f"This pair cannot be shown ({failure}). Answer “Can't tell”."
        elif clip is None:
            notice = clips.broken or clips.stalled or "Rendering this pair…"
        if (clip is not None or failure is not None) and self._shown_at is None:
            self._shown_at = self._clock()
        self._screen = Screen(query, clip, notice, answerable=self._shown_at is not None, away=False)

    def _idle_text(self) -> str:
        snapshot = self._snapshot
        if not snapshot.exists or snapshot.run_id != self._run.run_id:
            return "Waiting for the trainer to start the run…"
        if snapshot.status == "failed":
            return TRAINER_STOPPED
        if snapshot.status == "paused":
            return PAUSED
        phase = snapshot.phase or "starting"
        return f"Nothing to label right now: the trainer is {phase}. {snapshot.next_pairs}"
