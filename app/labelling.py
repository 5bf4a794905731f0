"""One tab's labelling view: the name prompt, the pair on screen, the four choices, undo, playback.

The view builds the widgets and draws what its `app.session.LabellingSession` says: a click or a
hotkey calls the session once and draws the `Update` it returns, and so do the monitor's tick
and the clip worker's news. The session holds the lease, the undo and the idle time; rendering
happens in the clip worker, never here.

Once the session ends the labelling, the choices go and the area shows what the labels did, as
the Progress tab says it, with its clip of the robot now.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import Any, Literal

import viser

from app.clips import SPEEDS, EvalClip, clip_html, eval_clip_html, notice_html
from app.messages import plain
from app.page import run_page_script
from app.panels import outcome_text, success_data, success_plot
from app.runs import ActiveRun, instruction
from app.session import LabellingSession, Screen, Update
from app.session import after_choice_text as after_choice_text
from app.stats import RunSnapshot
from rune.types import Choice, Query

CHOICES: tuple[tuple[Choice, str, Literal["1", "2", "3", "4"]], ...] = (
    ("left", "Left is better", "1"),
    ("right", "Right is better", "2"),
    ("equal", "Equally good", "3"),
    ("skip", "Can't tell", "4"),
)
"""Each choice with its button label and hotkey."""

UNDO_LABEL = "Undo last label"

ROBOT_WIDTH = 360
"""The widest the labelling area shows the robot's latest evaluation episode, in pixels: it sits
under what the labels did and their success curve, which should stay in view."""

CURVE_ASPECT = 3.5
"""Width to height of the success curve under what the labels did: flatter than the Progress tab's,
as it spans the labelling area."""

CONTINUE_LABEL = "Continue labelling"

RUN_HELD = {"paused": "training paused by the operator", "failed": "the trainer has stopped"}
"""What the status line adds while the run is held: the pairs already asked can still be labelled,
but no new ones come."""

NAME_KEY = "rune-annotator"
"""localStorage key that remembers the name typed in this browser."""

LINK_LABELS_JS = """
(() => {
  const link = () => {
    for (const label of document.querySelectorAll("label[for]")) {
      if (document.getElementById(label.htmlFor)) continue;
      const input = label.closest(".mantine-Flex-root")?.querySelector("input, textarea");
      if (input && input.id) label.htmlFor = input.id;
    }
  };
  link();
  new MutationObserver(link).observe(document.body, { childList: true, subtree: true });
})();
"""
"""Point each text input's `<label for>` at the input. viser's text inputs render a `<label
for=UUID>` beside an input whose id is another (Mantine's own), so neither a screen reader nor a
click on the label finds the input; this script (static, no data in it) links them as the page
changes."""


NAME_LABEL, START_LABEL = "Your name", "Start labelling"

SEND_WAIT_MS = 200
"""How long Enter in the name field waits before it presses Start: viser sends a typed value at
most every 50 ms, and a click at once, which would otherwise reach the server before the name."""

START_ON_ENTER_JS = f"""
(() => {{
  document.addEventListener("keydown", (event) => {{
    if (event.key !== "Enter" || event.target.labels?.[0]?.textContent !== {json.dumps(NAME_LABEL)}) return;
    const buttons = [...document.querySelectorAll("button")];
    const start = buttons.find((button) => button.textContent.trim() === {json.dumps(START_LABEL)});
    if (start) setTimeout(() => start.click(), {SEND_WAIT_MS});
  }});
}})();
"""
"""Enter in the name field presses Start labelling, as a form's Enter does (static: the labels are
the app's own). It finds the field by its label, which `LINK_LABELS_JS` ties to it."""


CALL_BACK_LABEL = "Call me back when pairs come"

CALL_BACK_AFTER_S = 20.0
"""A pair that comes after the tab waited at least this long calls its person back (when asked): a
pair that follows the one just answered does not."""

CALL_BACK_ON_JS = """
(() => {
  const state = window.runeCallBack ?? (window.runeCallBack = { on: false, audio: null });
  state.on = true;
  // Sent at once after the click, so the browser still counts it as the person's gesture.
  if ("Notification" in window && Notification.permission === "default") Notification.requestPermission();
  const Audio = window.AudioContext ?? window.webkitAudioContext;
  if (Audio && !state.audio) state.audio = new Audio();
  state.audio?.resume();
})();
"""
"""The person asked to be called back: ask the browser for notifications, and ready the chime
(browsers start sound only from a person's gesture)."""

CALL_BACK_OFF_JS = "(() => { if (window.runeCallBack) window.runeCallBack.on = false; })();"

CALL_BACK_JS = """
((title, body) => {
  const state = window.runeCallBack;
  if (!state?.on) return;
  if (document.hidden && "Notification" in window && Notification.permission === "granted") {
    const notice = new Notification(title, { body, tag: "rune-pairs" });
    notice.onclick = () => { window.focus(); notice.close(); };
  }
  const audio = state.audio;
  if (audio && audio.state === "running") {
    const tone = audio.createOscillator(), gain = audio.createGain();
    tone.frequency.value = 880;
    gain.gain.setValueAtTime(0.15, audio.currentTime);
    gain.gain.exponentialRampToValueAtTime(0.001, audio.currentTime + 0.4);
    tone.connect(gain).connect(audio.destination);
    tone.start();
    tone.stop(audio.currentTime + 0.4);
  }
})"""
"""Called with a notification's title and text: a notification if the tab is out of sight, and a
short chime, if the person asked for them (`CALL_BACK_ON_JS`)."""


def page_title(task: str, waiting: int) -> str:
    """The tab's title: the task, after the count of pairs waiting for a label, if any."""
    title = f"rune · {task}"
    return f"({waiting}) {title}" if waiting else title


def link_labels_to_inputs(client: viser.ClientHandle) -> None:
    """Run `LINK_LABELS_JS` and `START_ON_ENTER_JS` in the tab."""
    run_page_script(client, LINK_LABELS_JS)
    run_page_script(client, START_ON_ENTER_JS)


def pair_description(query: Query, question: str) -> str:
    """What a screen reader says of a pair's clip: which two segments, side by side, and the question."""
    return (
        f"Pair #{query.id}: segment {query.segment0_id} on the left and segment {query.segment1_id}"
        f" on the right, side by side. {question}"
    )


class LabellingView:
    """A tab's labelling widgets, drawing its session."""

    def __init__(self, client: viser.ClientHandle, session: LabellingSession) -> None:
        self.client, self.session = client, session
        self.speed = 1.0
        self._run: ActiveRun = session.run
        """The run the title names."""
        self._nonce = 0
        self._snapshot = RunSnapshot(self._run.run_id, exists=False)
        """The run as the monitor last read it."""
        self._robot: EvalClip | None = None
        """The latest evaluation episode, for the end of the labelling."""
        self._robot_shown: int | None = None
        self._title_shown: str | None = None
        """The tab's title as last sent."""
        self._waiting_since: float | None = None
        """When the tab last began to wait with no pair to show; None while it shows one."""
        self._ended = False
        """The labelling area shows what the labels did instead of a pair and the choices."""
        self._lock = threading.Lock()  # a session call and its drawing, one at a time
        self._build(client.gui)

    @property
    def annotator(self) -> str | None:
        """The name typed into the prompt; None until labelling starts."""
        return self.session.annotator

    @property
    def labelled(self) -> int:
        """Labels given in this tab to the current run (undo takes one back)."""
        return self.session.labelled

    # Widgets.

    def _build(self, gui: viser.GuiApi) -> None:
        self._title = gui.add_markdown(f"#### {plain(instruction(self._run.config.task))}")
        self._status = gui.add_markdown("")
        self._clip = gui.add_html(notice_html(f"Type your name below and press Enter or {START_LABEL}."))
        self._outcome = gui.add_markdown("", visible=False)
        self._curve = success_plot(gui, CURVE_ASPECT, visible=False)
        self._curve_points = 0
        self._robot_title = gui.add_markdown("**What the robot does now**", visible=False)
        self._robot_clip = gui.add_html("", visible=False)
        self._name = gui.add_text(NAME_LABEL, "", hint="Recorded with every label you give")
        link_labels_to_inputs(self.client)
        self._start = gui.add_button(START_LABEL, color="green")
        self._start.on_click(lambda _: self._on_start())
        self._choices = [
            gui.add_button(label, visible=False, hint=f"Hotkey {key}") for _, label, key in CHOICES
        ]
        for (choice, _, _), button in zip(CHOICES, self._choices, strict=True):
            button.on_click(self._choice_handler(choice))
        self._playback = gui.add_button_group("Playback", ("Replay", *SPEEDS), visible=False)
        self._playback.on_click(lambda event: self._on_playback(event.target.value))
        self._undo = gui.add_button(UNDO_LABEL, visible=False, hint="Hotkey U", color="gray")
        self._undo.on_click(lambda _: self._call(self.session.undo))
        self._continue = gui.add_button(CONTINUE_LABEL, visible=False, color="green")
        self._continue.on_click(lambda _: self._call(self.session.resume))
        self._note = gui.add_markdown("")
        self._call_back = gui.add_checkbox(
            CALL_BACK_LABEL, False, visible=False,
            hint="A notification while this tab is out of sight, and a chime, when pairs come after a wait",
        )  # fmt: skip
        self._call_back.on_update(lambda _: self._on_call_back())
        self._set_title(0)
        if not self._run.human:
            self._show_scripted()

    def _show_scripted(self) -> None:
        self._name.visible = self._start.visible = False
        teacher = self._run.config.teacher.name
        self._clip.content = notice_html(
            f"This run is labelled by the scripted teacher “{teacher}”: its progress is on the right."
        )

    def _show_labelling_widgets(self) -> None:
        self._name.visible = self._start.visible = False
        for button in (*self._choices, self._playback, self._undo, self._call_back):
            button.visible = True
        gui = self.client.gui
        for choice, label, key in CHOICES:
            gui.add_command(label, hotkey=key).on_trigger(self._choice_handler(choice))
        gui.add_command(UNDO_LABEL, hotkey="U").on_trigger(lambda _: self._call(self.session.undo))

    def _choice_handler(self, choice: Choice) -> Callable[[Any], None]:
        return lambda _: self._call(lambda: self.session.choose(choice))

    def prefill_name(self) -> None:
        """Fill the name prompt with the name this browser used last (waits briefly for it)."""
        try:
            name = self.client.local_storage.get_item(NAME_KEY, timeout=2.0)
        except (RuntimeError, TimeoutError):
            return
        if name and not self._name.value:
            self._name.value = name  # type: ignore[misc]  # viser's setter is typed wider than its getter

    # Callbacks.

    def _call(self, action: Callable[[], Update | None]) -> None:
        with self._lock:
            self._draw(action())

    def _on_start(self) -> None:
        with self._lock:
            update = self.session.start(self._name.value)
            if update is not None and update.started:
                self._show_labelling_widgets()
                self._note.content = (
                    f"Labelling as **{plain(self.session.annotator)}**. "
                    "Hotkeys: 1 left, 2 right, 3 equal, 4 can't tell, U undo"
                )
            self._draw(update)
        if update is not None and update.started and self.session.annotator is not None:
            self.client.local_storage.set_item(NAME_KEY, self.session.annotator)

    def _on_call_back(self) -> None:
        run_page_script(self.client, CALL_BACK_ON_JS if self._call_back.value else CALL_BACK_OFF_JS)

    def _on_playback(self, value: str) -> None:
        with self._lock:
            self.speed = SPEEDS.get(value, self.speed)
            self._draw(self.session.replay())

    # Calls from the app's threads.

    def refresh(self, snapshot: RunSnapshot, robot: EvalClip | None = None) -> None:
        """The monitor's tick: the session follows the run and its idle time; the status line;
        once no more labels are asked, what they did (`robot`: the latest evaluation episode)."""
        with self._lock:
            self._snapshot, self._robot = snapshot, robot
            update = self.session.tick(snapshot)
            if update is None:  # closed
                return
            if self.session.run is not self._run:
                self._run = self.session.run
                self._title.content = f"#### {plain(instruction(self._run.config.task))}"
                if not self._run.human:
                    self._show_scripted()
            self._draw(update)
            self._status.content = self._status_text(snapshot)
            same_run = snapshot.exists and snapshot.run_id == self._run.run_id
            asked = self.session.annotator is not None and not self.session.ended and same_run
            self._set_title(snapshot.session_waiting if asked else 0)

    def clip_ready(self, query_id: int) -> None:
        """The clip worker finished a clip: show it if this tab waits for it, or for any pair."""
        self._call(lambda: self.session.clip_ready(query_id))

    def close(self) -> None:
        """The tab is gone: give its pair back to the queue; nothing it does afterwards counts."""
        with self._lock:
            self.session.close()

    # Drawing; the lock is held.

    def _draw(self, update: Update | None) -> None:
        if update is None:
            return
        if update.screen is not None:
            self._draw_screen(update.screen)
        if update.note is not None:
            self._note.content = update.note

    def _draw_screen(self, screen: Screen) -> None:
        if screen.ended != self._ended:
            self._show_ended(screen.ended)
        if screen.ended:
            self._draw_outcome(screen.notice or "")
            return
        query_id = None if screen.query is None else screen.query.id
        self._follow_wait(screen)
        if screen.clip is not None and screen.query is not None:
            self._nonce += 1
            alt = pair_description(screen.query, instruction(self._run.config.task))
            self._clip.content = clip_html(screen.query.id, screen.clip, self.speed, self._nonce, alt)
        elif screen.away:
            self._clip.content = notice_html(f"{screen.notice} Press “{CONTINUE_LABEL}” when you are back.")
        else:
            self._clip.content = notice_html(screen.notice or "", query_id)
        for button in self._choices:
            button.disabled = not screen.answerable
        self._continue.visible = screen.away

    def _follow_wait(self, screen: Screen) -> None:
        """Note when the tab begins to wait for pairs, and call its person back if a pair comes
        after a long wait."""
        if screen.away:  # the person comes back by pressing Continue: no call needed
            self._waiting_since = None
            return
        if screen.query is None:
            if self._waiting_since is None and self.session.annotator is not None:
                self._waiting_since = time.monotonic()
            return
        waited = None if self._waiting_since is None else time.monotonic() - self._waiting_since
        self._waiting_since = None
        if waited is not None and waited >= CALL_BACK_AFTER_S and self._call_back.value:
            waiting = max(1, self._snapshot.session_waiting)
            pairs = "1 pair is" if waiting == 1 else f"{waiting} pairs are"
            text = f"{pairs} waiting for your label: {instruction(self._run.config.task)}"
            args = ", ".join(json.dumps(v) for v in ("rune: pairs to label", text))
            run_page_script(self.client, f"{CALL_BACK_JS}({args});")

    def _set_title(self, waiting: int) -> None:
        """Send the tab's title (`page_title`) if it changed."""
        title = page_title(self._run.config.task, waiting)
        if title != self._title_shown:
            self._title_shown = title
            run_page_script(self.client, f"document.title = {json.dumps(title)};")

    def _show_ended(self, ended: bool) -> None:
        """Swap the pair and its choices for what the labels did, or back (a new run)."""
        self._ended = ended
        self._clip.visible = not ended
        self._outcome.visible = ended
        self._robot_title.visible = self._robot_clip.visible = ended and self._robot_shown is not None
        self._curve.visible = ended and self._curve_points > 0
        started = self.session.annotator is not None
        for button in (*self._choices, self._playback, self._undo, self._call_back):
            button.visible = started and not ended
        self._continue.visible = False

    def _draw_outcome(self, notice: str) -> None:
        """The Progress tab's account of the labels, its success curve and its clip of the robot, in
        the labelling area (the curve and the clip sent again only when they change)."""
        outcome = outcome_text(self._snapshot, self.session.labelled)
        self._outcome.content = f"**{notice}**\n\n{outcome}" if outcome else f"**{notice}**"
        success = self._snapshot.success
        if len(success) and len(success) != self._curve_points:
            self._curve_points = len(success)
            self._curve.data = success_data(success)
            self._curve.visible = True
        robot = self._robot
        if robot is not None and robot.segment_id != self._robot_shown:
            self._robot_shown = robot.segment_id
            self._robot_clip.content = f'<div style="max-width:{ROBOT_WIDTH}px">{eval_clip_html(robot)}</div>'
            self._robot_title.visible = self._robot_clip.visible = True

    def _status_text(self, snapshot: RunSnapshot) -> str:
        same_run = snapshot.exists and snapshot.run_id == self._run.run_id
        session = self.session
        parts = []
        if session.current is not None:
            parts.append(f"Pair #{session.current.id}")
        continuous = snapshot.schedule is not None and snapshot.schedule.continuous
        queue = same_run and not session.ended  # once no label is asked, the pairs left are never shown
        if queue and continuous:
            parts.append(f"{snapshot.session_waiting} pairs in the queue")
        elif queue and snapshot.session is not None and snapshot.session_waiting:
            parts.append(f"{snapshot.session_waiting} unanswered in feedback session {snapshot.session}")
        if session.annotator is not None:
            parts.append(f"{plain(session.annotator)}: {session.labelled} labels")
        if same_run:
            parts.append(f"run: {snapshot.labels_used} of {snapshot.budget} labels")
        if same_run and snapshot.status in RUN_HELD:
            parts.append(RUN_HELD[snapshot.status])
        return " · ".join(parts)
