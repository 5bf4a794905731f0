"""What the labelling area says in each state of a run, met in one real Chromium tab (Playwright).

One app and one operator tab serve the whole module, and its tests walk the run through its states
in the order a labeller meets them, each test starting where the one before left off: the name
prompt, typed and sent by keyboard alone, before the first pairs are asked; a pair on screen,
labelled by keyboard alone; the pace holding the next pair back; the operator's pause; a failed
trainer, resumed; the label budget spent; the run finished; the server gone. The store is written
as the trainer would write it (the launcher is a fake: nothing trains). Each state is kept as a
screenshot (conftest's `screenshots`); `test_browser.py` keeps the idle tab's. Run the module
whole: a test picked alone finds the run in the state the module starts in.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import pytest
from conftest import Screenshots
from test_app import FakeLauncher, make_run, rollout_segments, wait_until
from test_browser import browser, serious_violations, shown_query

from app.config import ServeConfig
from app.labelling import CALL_BACK_LABEL, page_title
from app.server import App
from app.session import PAUSED, TRAINER_STOPPED
from rune import metrics
from rune.store import NewQuery, Store
from rune.train import EVAL_CLIP_EVENT

expect = pytest.importorskip("playwright.sync_api").expect

__all__ = ["browser"]  # the fixture, shared with test_browser

pytestmark = pytest.mark.browser

RUN = "states"
SEED_STEPS, BUDGET, QUEUE_MAX = 1000, 4, 2
"""The run's pace: the first `QUEUE_MAX` pairs from step `SEED_STEPS`, the rest of the `BUDGET`
open bit by bit until half the run."""

NAME = """(e) => e.classList.contains("mantine-ScrollArea-viewport")
  ? `${e.closest("[data-dock-region]")?.dataset.dockRegion} panel`
  : (e.labels?.[0]?.textContent || e.getAttribute("aria-label") || e.innerText || "").trim().slice(0, 60)"""
"""A control's name as a person finds it: its label, or its text; a scrolling panel by its side."""

FOCUSED = f"""(() => {{
  const e = document.activeElement;
  const style = getComputedStyle(e);
  const ring = e.matches(":focus-visible") && style.outlineStyle !== "none";
  return {{tag: e.tagName, name: ({NAME})(e), ring: ring ? parseFloat(style.outlineWidth) : 0}};
}})()"""
"""The focused element: its tag, its name, and its focus ring's width in px (0: none shows)."""

CONTROLS = f"""(() => [...document.querySelectorAll("button, input, textarea, [role=tab], [tabindex='0']")]
  .filter((e) => e.checkVisibility() && e.getBoundingClientRect().width > 0 && !e.disabled)
  .filter((e) => e.tabIndex >= 0 && !e.closest("[aria-hidden=true]"))
  .map({NAME}))()"""
"""The names of the page's visible, enabled controls, less those a widget keeps out of the Tab order
on purpose (a number field's step arrows: its arrow keys step it)."""


class Journey:
    """The module's app, its fake trainer launcher, the labeller's tab and its store."""

    def __init__(self, app: App, launcher: FakeLauncher, page: Any, store: Store) -> None:
        self.app, self.launcher, self.page, self.store = app, launcher, page, store
        self.asked = 0
        """Queries asked so far (their ids are 1 to `asked`)."""

    def area(self) -> Any:
        """The labelling area (the panel docked left)."""
        return self.page.locator('[data-dock-region="left"]')

    def says(self, text: str, timeout: float = 15_000) -> None:
        """Wait until the labelling area shows `text`."""
        self.area().get_by_text(text, exact=False).first.wait_for(timeout=timeout)

    def tab_to(self, name: str, presses: int = 40) -> int:
        """Press Tab until the control named `name` has the focus; how many presses it took."""
        for count in range(1, presses + 1):
            self.page.keyboard.press("Tab")
            if self.page.evaluate(FOCUSED)["name"] == name:
                return count
        raise AssertionError(f"{name!r} is not reached by Tab in {presses} presses")

    def tab_around(self, presses: int = 70) -> set[str]:
        """Press Tab `presses` times (round the page and more); the names of the controls it
        reached, each of which showed its focus ring."""
        reached = set()
        for _ in range(presses):
            self.page.keyboard.press("Tab")
            focused = self.page.evaluate(FOCUSED)
            assert focused["tag"] == "BODY" or focused["ring"] >= 3, focused
            reached.add(focused["name"])
        return reached

    def trainer_step(self, step: int) -> None:
        """The trainer reports an episode's end at env step `step`."""
        self.store.add_metrics(RUN, step, {metrics.TRAIN_RETURN: 10.0})

    def ask(self, count: int, session: int) -> None:
        """The trainer asks for `count` more pairs, in feedback batch `session`."""
        pairs = [NewQuery(1 + i, 2 + i, 1.0, 0.5, 0.01) for i in range(self.asked, self.asked + count)]
        self.store.add_queries(RUN, session, pairs)
        self.asked += count

    def leased(self) -> list[int]:
        """The queries some tab holds."""
        return [i for i in range(1, self.asked + 1) if self.store.get_query(i).status == "leased"]

    def labels(self) -> dict[int, tuple[str, str]]:
        """Each answered query's choice and annotator."""
        return {lq.query.id: (lq.label.choice, lq.label.annotator) for lq in self.store.labelled_queries(RUN)}


@pytest.fixture(scope="module")
def journey(browser: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Journey]:
    run_dir = tmp_path_factory.mktemp("states") / "runs" / RUN
    config = make_run(
        run_dir, rollout_segments(steps=80), queries=0, schedule="continuous", feedback=BUDGET,
        seed_steps=SEED_STEPS, steps=100_000, spend_by=0.5, queue_min=1, queue_max=QUEUE_MAX,
    )  # fmt: skip
    launcher = FakeLauncher()
    app = App(ServeConfig(port=0, train=config, clip_width=64, clip_height=64), launcher=launcher)
    app.start()
    page = browser.new_context(viewport={"width": 1280, "height": 800}).new_page()
    with Store.open(run_dir) as store:
        store.add_event(RUN, "phase", "collecting")
        store.add_metrics(RUN, 200, {metrics.TRAIN_RETURN: 3.0})
        page.goto(app.operator_url)
        yield Journey(app, launcher, page, store)
    page.context.close()
    app.stop()


def test_the_name_prompt_is_used_by_keyboard_alone_before_the_first_pairs(
    journey: Journey, screenshots: Screenshots
) -> None:
    page = journey.page
    page.get_by_role("button", name="Start labelling", exact=True).wait_for(timeout=30_000)
    journey.tab_to("Your name")
    assert page.evaluate(FOCUSED) == {"tag": "INPUT", "name": "Your name", "ring": 3}
    page.keyboard.type("Kim")
    page.keyboard.press("Tab")
    assert page.evaluate(FOCUSED) == {"tag": "BUTTON", "name": "Start labelling", "ring": 3}
    page.keyboard.press("Shift+Tab")
    assert page.evaluate(FOCUSED)["name"] == "Your name"
    page.keyboard.press("Enter")  # in the name field: as a form's Enter, it starts
    journey.says("Nothing to label right now: the trainer is collecting.")
    journey.says(
        "The first pairs come once the random seed steps are done, in about 800 more environment steps."
    )
    assert page.get_by_role("status").filter(has_text="first pairs").count() == 1  # said to a screen reader
    screenshots.take(page, "waiting-for-the-first-pairs")


def test_every_control_of_a_pair_on_screen_is_reached_by_tab_and_the_side_tabs_open_by_keyboard(
    journey: Journey, screenshots: Screenshots
) -> None:
    page, store = journey.page, journey.store
    store.add_event(RUN, "phase", "learning")
    journey.trainer_step(SEED_STEPS)
    journey.ask(1, session=0)
    shown_query(page)
    page.wait_for_function("document.querySelector('.rune-pair video').readyState >= 3", timeout=10_000)
    screenshots.take(page, "pair-on-screen")
    controls = set(page.evaluate(CONTROLS))
    assert {"Left is better", "Right is better", "Equally good", "Can't tell", "Undo last label"} <= controls
    assert controls <= journey.tab_around(), controls
    journey.tab_to("Run")
    page.keyboard.press("Enter")
    page.get_by_role("button", name="Pause training", exact=True).wait_for(timeout=10_000)
    journey.tab_to("New run")  # a folder's title
    assert page.evaluate("document.activeElement.getAttribute('aria-expanded')") == "false"
    page.keyboard.press("Enter")
    page.get_by_role("button", name="Start new run", exact=True).wait_for(timeout=10_000)
    assert page.get_by_role("button", name="New run", exact=True).get_attribute("aria-expanded") == "true"
    controls = set(page.evaluate(CONTROLS))
    assert {"Task", "Method", "Label budget", "Start new run", "Download the labels"} <= controls
    assert controls <= journey.tab_around(), controls
    # After the Tab walk the task family's dropdown is open: Mantine's open listbox wraps its
    # options in a group axe does not accept (aria-required-children), a finding of viser's
    # component rather than of this page, so the check reads the form with its dropdowns closed.
    page.keyboard.press("Escape")
    assert serious_violations(page) == []  # the operator's Run tab, its form open
    journey.tab_to("Progress")
    page.keyboard.press("Enter")
    page.get_by_role("button", name="Pause training", exact=True).wait_for(state="hidden", timeout=10_000)


def test_a_pair_is_labelled_by_keyboard_alone_with_the_focus_on_a_button(journey: Journey) -> None:
    page = journey.page
    first = shown_query(page)
    journey.tab_to("Left is better")
    assert page.evaluate(FOCUSED)["ring"] == 3
    page.wait_for_timeout(300)  # people look before they choose
    page.keyboard.press("Enter")
    journey.says("Nothing to label right now")  # the choices disabled: the browser drops their focus
    journey.ask(1, session=0)
    second = shown_query(page)
    page.wait_for_function("document.activeElement.tagName === 'BUTTON'", timeout=10_000)
    assert page.evaluate(FOCUSED) == {"tag": "BUTTON", "name": "Left is better", "ring": 3}  # given back
    page.wait_for_timeout(300)
    page.keyboard.press("2")  # a hotkey, with a screen reader's focus on a button
    journey.says("Saved: right is better")
    assert journey.labels() == {first: ("left", "Kim"), second: ("right", "Kim")}


def test_the_pace_holding_the_next_pair_back_says_when_it_comes(
    journey: Journey, screenshots: Screenshots
) -> None:
    journey.trainer_step(1500)  # a step rate within the learning phase: the wait gets a time
    journey.says(
        "The labels are paced over the run (2 of 4 open now): the next pair comes after about 24,000"
        " more environment steps (about "
    )
    screenshots.take(journey.page, "paced-waiting")


RECORD_NOTIFICATIONS = """(() => {
  window.notified = [];
  window.Notification = class {
    static permission = "granted";
    static requestPermission() { return Promise.resolve("granted"); }
    constructor(title, options) { window.notified.push([title, options.body]); }
    close() {}
  };
  Object.defineProperty(document, "hidden", { value: true, configurable: true });
})()"""
"""A browser that has granted notifications (each one recorded in `window.notified`), with the tab
out of sight."""


def test_a_pair_after_a_wait_calls_the_person_back_and_the_title_counts_it(
    journey: Journey, monkeypatch: pytest.MonkeyPatch
) -> None:
    page, task = journey.page, journey.app.active.config.task
    page.wait_for_function(f"document.title === {json.dumps(page_title(task, 0))}", timeout=10_000)
    page.evaluate(RECORD_NOTIFICATIONS)
    monkeypatch.setattr("app.labelling.CALL_BACK_AFTER_S", 0.0)  # the tab has waited since the last test
    page.get_by_label(CALL_BACK_LABEL).check()
    page.wait_for_function("window.runeCallBack?.on === true", timeout=10_000)
    journey.ask(1, session=1)
    query = shown_query(page)
    page.wait_for_function("window.notified.length === 1", timeout=10_000)
    title, body = page.evaluate("window.notified[0]")
    assert title == "rune: pairs to label" and body.startswith("1 pair is waiting for your label: ")
    page.wait_for_function(f"document.title === {json.dumps(page_title(task, 1))}", timeout=10_000)
    page.wait_for_timeout(300)
    page.get_by_role("button", name="Left is better", exact=True).click()  # the checkbox holds the focus
    journey.says("Saved: left is better")
    page.wait_for_function(f"document.title === {json.dumps(page_title(task, 0))}", timeout=10_000)
    page.evaluate("delete document.hidden")
    assert journey.labels()[query] == ("left", "Kim")
    assert page.evaluate("window.notified.length") == 1  # answering it called nobody


def test_the_operators_pause_is_said_in_the_labelling_area(
    journey: Journey, screenshots: Screenshots
) -> None:
    page = journey.page
    page.get_by_role("tab", name="Run").click()
    page.get_by_role("button", name="Pause training", exact=True).click()
    journey.says(PAUSED)
    expect(journey.area()).to_contain_text("training paused by the operator")  # the status line
    screenshots.take(page, "paused-by-the-operator")
    page.get_by_role("button", name="Continue training", exact=True).click()
    journey.says("The labels are paced over the run")
    expect(journey.area()).not_to_contain_text("paused")


def test_a_failed_trainer_is_said_in_the_labelling_area_until_it_is_resumed(
    journey: Journey, screenshots: Screenshots
) -> None:
    page, app = journey.page, journey.app
    journey.store.set_error(RUN, "RuntimeError: out of patience")
    journey.launcher.trainers[-1].exitcode = 1
    journey.says(TRAINER_STOPPED)
    expect(journey.area()).to_contain_text("the trainer has stopped")  # the status line
    page.get_by_role("button", name="Resume training", exact=True).wait_for(timeout=15_000)
    screenshots.take(page, "trainer-failed")
    (app.active.run_dir / "checkpoint.pt").touch()
    page.get_by_role("button", name="Resume training", exact=True).click()
    wait_until(lambda: len(journey.launcher.configs) == 2, timeout=30)
    journey.store.set_run_status(RUN, "running")  # as the resumed trainer does
    journey.says("The labels are paced over the run")
    page.get_by_role("tab", name="Progress").click()


def test_the_spent_budget_shows_what_the_labels_did(journey: Journey, screenshots: Screenshots) -> None:
    page, store = journey.page, journey.store
    for step, success in [(2000, 0.0), (30_000, 0.5), (60_000, 1.0)]:
        store.add_metrics(RUN, step, {metrics.EVAL_SUCCESS: success, metrics.EVAL_RETURN: 100 * success})
    store.add_event(RUN, EVAL_CLIP_EVENT, "1 60000 solved")  # a rollout segment, as the episode
    needed = BUDGET - len(journey.labels())
    journey.ask(needed + 1, session=2)  # the whole budget is open by step 50,000, and one more
    for key in ("1", "3")[:needed]:
        query = shown_query(page)
        page.wait_for_timeout(300)
        page.keyboard.press(key)
        page.wait_for_function(f"document.querySelector('.rune-pair')?.dataset.queryId !== '{query}'")
    journey.says("The run has all its 4 labels: thank you for labelling!")
    area = journey.area()
    area.locator(".rune-eval").wait_for(timeout=20_000)
    area.locator(".uplot").wait_for(timeout=10_000)
    page.wait_for_timeout(500)
    text = area.inner_text()
    assert "with 4 labels in all (4 from this tab)" in text
    assert "succeeded in 0%, 50%, 100% of its episodes" in text
    assert "What the robot does now" in text and "Success rate (evaluation)" in text
    said = area.locator(".rune-eval").get_attribute("aria-label")
    assert said == "The robot's latest evaluation episode, at environment step 60,000: it solved the task."
    assert area.locator(".uplot").bounding_box()["width"] >= 800  # the curve, across the area
    for name in ("Left is better", "Right is better", "Equally good", "Can't tell", "Undo last label"):
        assert not page.get_by_role("button", name=name, exact=True).is_visible()  # hidden, not grey
    assert not page.get_by_role("button", name="Continue labelling", exact=True).is_visible()
    assert "Nothing was chosen" not in text
    assert store.pending_count(RUN) == 1 and journey.leased() == []  # the pair it held went back at once
    screenshots.take(page, "budget-spent")


def test_the_finished_run_shows_what_the_labels_did_and_passes_axe(
    journey: Journey, screenshots: Screenshots
) -> None:
    journey.store.set_run_status(RUN, "finished")
    journey.says("The run is finished: thank you for labelling!")
    text = journey.area().inner_text()
    assert "The run has finished at environment step 60,000 of 100,000, with 4 labels in all" in text
    assert "What the robot does now" in text and "Success rate (evaluation)" in text
    screenshots.take(journey.page, "run-finished")
    assert serious_violations(journey.page) == []


def test_a_page_whose_server_is_gone_says_so(journey: Journey, screenshots: Screenshots) -> None:
    page = journey.page
    journey.app.stop()
    alert = page.get_by_role("alert").filter(has_text="The labelling server is not answering")
    alert.wait_for(timeout=10_000)
    assert "Every label given so far is saved" in alert.inner_text()
    screenshots.take(page, "server-gone")
