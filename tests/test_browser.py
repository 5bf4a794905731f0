"""The labelling app in a real Chromium page (Playwright, /usr/bin/chromium, software WebGL).

One app serves the whole module: a run whose store holds pairs of a real MetaWorld rollout,
64x64 clips, and a fake trainer launcher (no training; the test decides when the trainer "dies").
"""

from __future__ import annotations

import json
import logging
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import Screenshots
from test_app import FakeLauncher, make_run, rollout_segments, wait_until

from app.config import ServeConfig
from app.server import App
from rune.render.clips import PairLayout
from rune.store import Store

playwright_sync = pytest.importorskip("playwright.sync_api")

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]  # WebGL stays on: viser counts a tab as connected only once its canvas has drawn
VIEWPORT = {"width": 1280, "height": 800}
NAME_INPUT = "xpath=//label[text()='Your name']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
SHOWN = "document.querySelector('.rune-pair video') !== null"


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[App, FakeLauncher]]:
    run_dir = tmp_path_factory.mktemp("browser") / "runs" / "demo"
    config = make_run(run_dir, rollout_segments(steps=120), queries=30)
    with Store.open(run_dir) as store:  # a little history for the progress view to plot
        for step, success, ret in [
            (2000, 0.0, 41.0),
            (4000, 0.1, 55.0),
            (6000, 0.3, 80.0),
            (8000, 0.2, 97.0),
        ]:
            store.add_metrics(
                "demo", step, {"eval/success_rate": success, "eval/return": ret, "train/return": ret}
            )
        store.add_metrics("demo", 8000, {"reward/accuracy": 0.81})
    launcher = FakeLauncher()
    app = App(ServeConfig(port=0, train=config, clip_width=64, clip_height=64), launcher=launcher)
    app.start()
    yield app, launcher
    app.stop()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.skip("needs Chromium at /usr/bin/chromium")
    with playwright_sync.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield browser
        browser.close()


def open_tab(
    browser: Any,
    url: str,
    name: str | None,
    dialogs: list[str] | None = None,
    viewport: dict[str, int] = VIEWPORT,
) -> Any:
    """A new browser context on `url`; with a name, labelling started and the first pair shown.

    Every alert, confirm or prompt the page opens is dismissed and its text added to `dialogs`.
    """
    page = browser.new_context(viewport=viewport).new_page()
    seen = [] if dialogs is None else dialogs
    page.on("dialog", lambda dialog: (seen.append(dialog.message), dialog.dismiss()))
    page.goto(url)
    page.get_by_role("button", name="Start labelling", exact=True).wait_for(timeout=30_000)
    if name is not None:
        page.locator(NAME_INPUT).fill(name)
        page.locator(NAME_INPUT).blur()
        page.wait_for_timeout(300)  # the typed name reaches the server before the click does
        page.get_by_role("button", name="Start labelling", exact=True).click()
        page.wait_for_function(SHOWN, timeout=30_000)
    return page


def shown_query(page: Any) -> int:
    page.wait_for_function(SHOWN, timeout=30_000)
    return int(page.locator(".rune-pair").get_attribute("data-query-id"))


def answer(page: Any, button: str | None = None, key: str | None = None) -> int:
    """Answer the pair on screen by button or hotkey; returns its query id once the next one shows."""
    query = shown_query(page)
    page.wait_for_timeout(300)  # people look before they choose; the app ignores instant repeats
    if button is not None:
        page.get_by_role("button", name=button, exact=True).click()
    else:
        page.keyboard.press(key)
    page.wait_for_function(
        f"(document.querySelector('[data-query-id]') || {{dataset: {{}}}}).dataset.queryId !== '{query}'",
        timeout=30_000,
    )
    return query


def labels(app: App) -> dict[int, tuple[str, str, str]]:
    with Store.open(app.active.run_dir) as store:
        return {
            lq.query.id: (lq.label.choice, lq.label.annotator, lq.label.source)
            for lq in store.labelled_queries(app.active.run_id)
        }


@pytest.fixture(scope="module")
def ada(browser: Any, served: tuple[App, FakeLauncher]) -> Iterator[Any]:
    page = open_tab(browser, served[0].operator_url, "Ada Lovelace")
    yield page
    page.context.close()


def test_the_page_connects_and_shows_a_large_clip(ada: Any) -> None:
    page = ada
    assert page.get_by_text("Which robot closes the door better?").is_visible()
    for name in ("Left is better", "Right is better", "Equally good", "Can't tell"):
        assert page.get_by_role("button", name=name, exact=True).is_enabled()
    width = page.evaluate("document.querySelector('.rune-pair video').getBoundingClientRect().width")
    assert width >= 800  # each segment of the pair at least 400 px wide in a 1280x800 window
    page.wait_for_function("document.querySelector('.rune-pair video').readyState >= 3", timeout=10_000)


LAYOUT = """(() => {
  const box = (e) => {
    const r = e.getBoundingClientRect();
    return {left: r.left, right: r.right, top: r.top, bottom: r.bottom, width: r.width, height: r.height};
  };
  const shown = (e) => e.checkVisibility() && e.getBoundingClientRect().width > 0;
  const named = (e) => (e.getAttribute("aria-label") || e.innerText || e.tagName).trim().slice(0, 40);
  const [main, side] = ["left", "right"].map((edge) => document.querySelector(`[data-dock-region=${edge}]`));
  const parts = [main.querySelector(".rune-pair video"), ...main.querySelectorAll("button, h4, p")];
  return {main: box(main), side: box(side), height: innerHeight, text: document.body.innerText,
          pair: box(main.querySelector(".rune-pair video")).width,
          parts: parts.filter(shown).map((e) => ({name: named(e), ...box(e)})),
          curves: [...side.querySelectorAll(".u-over")].filter(shown).map(box)};
})()"""
"""The labelling panel (`main`), the side panel, and the boxes of what they show: the pair, the
buttons and the text of the labelling panel (`parts`), and the side panel's curves' plotting areas."""

_CLIP = ServeConfig()
SEGMENT_SHARE = _CLIP.clip_width / PairLayout(_CLIP.clip_width, _CLIP.clip_height).size[0]
"""The share of a pair's width that each segment takes at `rune serve`'s clip size (the rest is the
separator between them): the page scales the tests' small clips to the same width."""

CHOICES_AND_UNDO = ("Left is better", "Right is better", "Equally good", "Can't tell", "Undo last label")


def overlaps(boxes: list[dict[str, Any]]) -> list[tuple[str, str]]:
    """The pairs of boxes that share more than a pixel's width of area, by name."""
    found = []
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            across = min(a["right"], b["right"]) - max(a["left"], b["left"])
            down = min(a["bottom"], b["bottom"]) - max(a["top"], b["top"])
            if across > 1 and down > 1:
                found.append((a.get("name", "curve"), b.get("name", "curve")))
    return found


@pytest.mark.parametrize("width, height", [(1280, 800), (1024, 768), (1920, 1080)])
def test_the_pair_and_the_panel_share_the_window_and_nothing_overlaps(
    browser: Any, served: tuple[App, FakeLauncher], screenshots: Screenshots, width: int, height: int
) -> None:
    page = open_tab(browser, served[0].operator_url, "Hal", viewport={"width": width, "height": height})
    try:
        page.wait_for_timeout(1000)  # viser shows its notice once its canvas has a WebGL context
        layout = page.evaluate(LAYOUT)
        screenshots.take(page, f"labelling-{width}x{height}")
        main, side, parts = layout["main"], layout["side"], layout["parts"]
        assert "WebGL" not in layout["text"]
        assert layout["pair"] * SEGMENT_SHARE >= 400  # at least 400 px a segment
        assert side["left"] == main["right"]  # no empty 3D canvas between the pair and the side panel
        assert overlaps(parts) == [] and overlaps(layout["curves"]) == []
        assert all(main["left"] <= part["left"] and part["right"] <= main["right"] for part in parts)
        assert all(side["left"] <= c["left"] and c["right"] <= side["right"] for c in layout["curves"])
        named = {part["name"]: part for part in parts}
        assert all(named[name]["bottom"] <= height for name in CHOICES_AND_UNDO)  # in view, unscrolled
        plotted = min(curve["width"] for curve in layout["curves"])  # the plotting areas, axes aside
        assert plotted >= (280 if width >= 1280 else 90)  # at 1024 the pair takes the width: trends only
    finally:
        page.context.close()


def test_a_narrow_window_puts_the_panel_under_the_pair(
    browser: Any, served: tuple[App, FakeLauncher], screenshots: Screenshots
) -> None:
    page = open_tab(browser, served[0].url, "Ida", viewport={"width": 768, "height": 1024})
    try:
        layout = page.evaluate(LAYOUT)
        screenshots.take(page, "labelling-768x1024")
        main, side = layout["main"], layout["side"]
        assert side["top"] == main["bottom"] and side["width"] == 768  # stacked, each across the window
        assert layout["pair"] >= 760
        assert overlaps(layout["parts"]) == []
    finally:
        page.context.close()


def test_the_curves_have_labelled_axes_with_units_and_tell_their_lines_apart_without_colour(
    served: tuple[App, FakeLauncher], ada: Any
) -> None:
    app, _ = served
    (tab,) = [tab for tab in app._tabs.values() if tab.labelling.annotator == "Ada Lovelace"]
    axes = {plot.title: [axis["label"] for axis in plot.axes or ()] for plot in tab.progress.plots}
    assert axes == {
        "Success rate (evaluation)": ["environment steps", "episodes solved (%)"],
        "Return (evaluation)": ["environment steps", "return per episode"],
        "Reward model accuracy": ["environment steps", "labels predicted (%)"],
    }
    (accuracy,) = [plot for plot in tab.progress.plots if len(plot.series) == 3]
    assert [series.get("dash") for series in accuracy.series[1:]] == [None, (6.0, 4.0)]  # one dashed


def test_the_name_prompt_is_found_by_its_label(browser: Any, served: tuple[App, FakeLauncher]) -> None:
    page = open_tab(browser, served[0].url, None)
    try:
        page.get_by_label("Your name").fill("Grace Hopper")
        assert page.locator(NAME_INPUT).input_value() == "Grace Hopper"
        page.get_by_text("Your name", exact=True).click()  # the label focuses its input
        assert page.evaluate("document.activeElement.value") == "Grace Hopper"
    finally:
        page.context.close()


SERIOUS = ("serious", "critical")


def serious_violations(page: Any) -> list[str]:
    """axe-core's serious and critical findings on the page as it is, one line each."""
    axe = pytest.importorskip("axe_playwright_python.sync_playwright").Axe()
    found = axe.run(page).response["violations"]
    return [f"{v['id']}: {v['nodes'][0]['html']}" for v in found if v["impact"] in SERIOUS]


def test_the_name_prompt_and_a_pair_pass_axe(
    browser: Any, served: tuple[App, FakeLauncher], ada: Any
) -> None:
    page = open_tab(browser, served[0].url, None)
    try:
        page.wait_for_timeout(1000)  # viser's notices come once its canvas has drawn
        assert serious_violations(page) == []
    finally:
        page.context.close()
    query = shown_query(ada)
    assert serious_violations(ada) == []
    said = ada.locator(".rune-pair video").get_attribute("aria-label")
    assert said.startswith(f"Pair #{query}: segment ")
    assert said.endswith("Which robot closes the door better?")


def test_labels_by_click_and_by_hotkey_are_stored_with_the_name(
    ada: Any, served: tuple[App, FakeLauncher]
) -> None:
    app, _ = served
    clicks = [
        ("Left is better", "left"), ("Right is better", "right"), ("Equally good", "equal"),
        ("Can't tell", "skip"), ("Left is better", "left"),
    ]  # fmt: skip
    keys = [("1", "left"), ("2", "right"), ("3", "equal"), ("4", "skip"), ("2", "right")]
    answered = [(answer(ada, button=button), choice) for button, choice in clicks]
    answered += [(answer(ada, key=key), choice) for key, choice in keys]
    stored = labels(app)
    assert len({q for q, _ in answered}) == 10
    for query, choice in answered:
        assert stored[query] == (choice, "Ada Lovelace", "human")
    assert ada.get_by_text("disagreement on that pair").is_visible()  # said after the choice only


def test_undo_brings_back_the_last_pair(ada: Any, served: tuple[App, FakeLauncher]) -> None:
    app, _ = served
    last = answer(ada, button="Right is better")
    assert last in labels(app)
    ada.wait_for_timeout(300)
    ada.keyboard.press("U")
    ada.wait_for_function(
        f"document.querySelector('[data-query-id=\"{last}\"] video') !== null", timeout=10_000
    )
    assert last not in labels(app)
    assert answer(ada, button="Equally good") == last
    assert labels(app)[last][0] == "equal"


def test_playback_speed_changes_the_clip_rate(ada: Any) -> None:
    ada.get_by_role("button", name="2x", exact=True).click()
    ada.wait_for_function("document.querySelector('.rune-pair video').playbackRate === 2", timeout=10_000)
    ada.get_by_role("button", name="1x", exact=True).click()
    ada.wait_for_function("document.querySelector('.rune-pair video').playbackRate === 1", timeout=10_000)


def test_two_tabs_never_get_the_same_pair_and_a_closed_tab_returns_its_lease(
    browser: Any, served: tuple[App, FakeLauncher], ada: Any
) -> None:
    app, _ = served
    bob, cyd = open_tab(browser, app.url, "bob"), open_tab(browser, app.url, "cyd")
    seen = {"ada": [shown_query(ada)], "bob": [shown_query(bob)], "cyd": [shown_query(cyd)]}
    for _ in range(2):
        answer(bob, button="Left is better")
        answer(cyd, key="2")
        seen["bob"].append(shown_query(bob))
        seen["cyd"].append(shown_query(cyd))
    everything = [q for queries in seen.values() for q in queries]
    assert len(everything) == len(set(everything))
    held = seen["cyd"][-1]
    with Store.open(app.active.run_dir) as store:
        assert store.get_query(held).status == "leased"
        cyd.context.close()
        wait_until(lambda: store.get_query(held).status == "pending", timeout=15)
    bob.context.close()


def test_a_tab_closed_in_the_middle_of_a_label_leaves_the_store_sound(
    browser: Any, served: tuple[App, FakeLauncher], ada: Any
) -> None:
    app, _ = served
    dan = open_tab(browser, app.url, "dan")
    held = shown_query(dan)
    dan.wait_for_timeout(300)
    dan.keyboard.press("1")
    dan.context.close()  # at once: the label may or may not have arrived

    def leased() -> list[int]:
        with Store.open(app.active.run_dir) as store:
            queries = [store.get_query(i) for i in range(1, 31)]
        return [q.id for q in queries if q.status == "leased"]

    wait_until(lambda: leased() == [shown_query(ada)], timeout=15)  # only ada's pair is out
    stored = labels(app)
    assert held not in stored or stored[held][1] == "dan"
    assert answer(ada, button="Left is better") in labels(app)  # the app carries on


RUN_CONTROLS = ("Pause training", "Continue training", "Resume training", "Download NPZ", "Start new run")


def test_a_labellers_tab_has_no_run_controls(
    browser: Any, served: tuple[App, FakeLauncher], ada: Any
) -> None:
    app, _ = served
    gus = open_tab(browser, app.url, "gus")
    assert ada.get_by_role("tab", name="Run").is_visible()  # the operator's tab has them
    assert gus.get_by_role("tab", name="Run").count() == 0
    assert all(gus.get_by_role("button", name=name).count() == 0 for name in RUN_CONTROLS)
    tabs = list(app._tabs.values())  # and the server built none for it: nothing a message could trigger
    assert {tab.role for tab in tabs if tab.controls is None} == {"labeller"}
    assert {tab.role for tab in tabs if tab.controls is not None} == {"operator"}
    gus.context.close()


def test_a_name_is_shown_as_the_text_typed_never_as_html(
    browser: Any, served: tuple[App, FakeLauncher]
) -> None:
    app, _ = served
    name, dialogs = "<img src=x onerror=alert(1)>", []
    page = open_tab(browser, app.url, name, dialogs)
    query = answer(page, button="Left is better")
    page.get_by_text(f"{name}: 1 labels").first.wait_for(timeout=10_000)  # status line, after the label
    assert page.get_by_text(f"{name}: 1 label in this tab").is_visible()  # the progress panel
    assert page.evaluate("document.querySelectorAll('img[src=\"x\"]').length") == 0 and dialogs == []
    assert labels(app)[query] == ("left", name, "human")
    page.context.close()


def test_a_very_long_name_is_cut_to_100_characters(browser: Any, served: tuple[App, FakeLauncher]) -> None:
    app, _ = served
    page = open_tab(browser, app.url, "y" * 50_000)  # a frame over 64 KiB closes the connection instead
    query = answer(page, key="2")
    assert labels(app)[query] == ("right", "y" * 100, "human")
    page.get_by_text(f"{'y' * 100}: 1 label in this tab").wait_for(timeout=10_000)
    assert not page.evaluate("document.body.innerText.includes('y'.repeat(101))")
    page.context.close()


class FullDisk:
    """A store's connection on a full disk: reads work, and every write fails as SQLite's does."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn

    def __getattr__(self, name: str) -> Any:
        return getattr(self.conn, name)

    def execute(self, sql: str, params: Any = ()) -> sqlite3.Cursor:
        if sql.split()[0].upper() in ("INSERT", "UPDATE", "DELETE"):
            error = sqlite3.OperationalError("database or disk is full")
            error.sqlite_errorcode, error.sqlite_errorname = sqlite3.SQLITE_FULL, "SQLITE_FULL"  # type: ignore[attr-defined]
            raise error
        return self.conn.execute(sql, params)


def test_a_full_disk_is_shown_in_the_tab_and_printed_once(
    browser: Any, served: tuple[App, FakeLauncher], caplog: pytest.LogCaptureFixture
) -> None:
    app, _ = served
    page = open_tab(browser, app.url, "eve")
    store = app.active.store
    store._conn = FullDisk(store._conn)  # type: ignore[assignment]
    try:
        page.wait_for_timeout(300)
        page.keyboard.press("1")  # the answer, then every tick's claim, meet the full disk
        page.get_by_text("the disk is full: free some space").wait_for(timeout=10_000)
        page.wait_for_timeout(2000)  # four ticks
    finally:
        store._conn = store._conn.conn  # type: ignore[attr-defined]
    full = [record for record in caplog.records if "disk is full" in record.getMessage()]
    assert len(full) == 1 and full[0].levelno == logging.WARNING
    assert not [record for record in caplog.records if record.exc_info]
    shown_query(page)  # space again: the tab takes a pair on its own
    page.context.close()


def test_a_forgotten_tab_gives_its_pair_back_within_the_lease_time(
    browser: Any, tmp_path: Path, screenshots: Screenshots
) -> None:
    lease = 4.0
    config = make_run(tmp_path / "runs" / "idle", rollout_segments(steps=30), queries=2)
    serve = ServeConfig(port=0, train=config, clip_width=64, clip_height=64, lease_seconds=lease)
    app = App(serve, launcher=FakeLauncher())
    app.start()
    page = None
    try:
        page = open_tab(browser, app.url, "fay")
        held, shown = shown_query(page), time.monotonic()
        with Store.open(app.active.run_dir) as store:
            assert store.get_query(held).status == "leased"
            wait_until(lambda: store.get_query(held).status == "pending", timeout=lease + 5)
            assert time.monotonic() - shown < lease + 1.5  # counted from the click, before it showed
            page.get_by_text("your pair went back to the others").wait_for(timeout=5_000)
            screenshots.take(page, "idle-lease-returned")
            page.wait_for_timeout(1500)  # ticks come and go: the forgotten tab claims nothing
            assert [store.get_query(i).status for i in (1, 2)] == ["pending", "pending"]
            page.get_by_role("button", name="Continue labelling", exact=True).click()
            assert shown_query(page) == held and store.get_query(held).status == "leased"
    finally:
        if page is not None:
            page.context.close()
        app.stop()


@pytest.mark.parametrize("suffix", [".jsonl", ".parquet"])
def test_the_labels_download_as_jsonl_and_parquet(
    ada: Any, served: tuple[App, FakeLauncher], suffix: str
) -> None:
    ada.get_by_role("tab", name="Run").click()
    with ada.expect_download(timeout=30_000) as download:
        ada.get_by_role("button", name=f"Download {suffix[1:].upper()}", exact=True).click()
    path = download.value.path()
    # viser says "Received demo.jsonl" over the side panel's tabs and keeps it while the mouse
    # rests on it; moved away, it closes by itself and the tabs are free again.
    ada.mouse.move(VIEWPORT["width"] // 2, VIEWPORT["height"] - 1)
    ada.get_by_text(f"Received demo{suffix}").wait_for(state="hidden", timeout=15_000)
    if suffix == ".jsonl":
        records = [json.loads(line) for line in Path(path).read_text().splitlines()]
    else:
        import pyarrow.parquet as pq

        records = pq.read_table(path, columns=["query_id", "annotator"]).to_pylist()
    assert download.value.suggested_filename == f"demo{suffix}"
    assert {r["query_id"] for r in records} == set(labels(served[0]))
    assert {r["annotator"] for r in records} >= {"Ada Lovelace", "bob", "cyd"}


def test_bad_input_in_the_new_run_form_gets_a_message(ada: Any) -> None:
    ada.get_by_role("tab", name="Run").click()
    ada.get_by_text("New run", exact=True).click()
    task = "xpath=//label[text()='Task']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
    ada.locator(task).fill("door-clse-v3")
    ada.locator(task).blur()
    ada.wait_for_timeout(500)  # the typed value reaches the server before the click does
    ada.get_by_role("button", name="Start new run", exact=True).click()
    ada.get_by_text("Not started:").wait_for(timeout=10_000)
    assert ada.get_by_text("Did you mean door-close-v3").is_visible()


def test_a_dead_trainer_is_reported_and_resumed_from_the_page(
    ada: Any, served: tuple[App, FakeLauncher]
) -> None:
    app, launcher = served
    with Store.open(app.active.run_dir) as store:
        store.set_error(app.active.run_id, "RuntimeError: out of patience")
    launcher.trainers[-1].exitcode = 1
    (app.active.run_dir / "checkpoint.pt").touch()
    ada.get_by_role("tab", name="Run").click()
    resume = ada.get_by_role("button", name="Resume training", exact=True)
    resume.wait_for(timeout=30_000)
    assert ada.get_by_text("RuntimeError: out of patience").is_visible()
    assert ada.get_by_text("exited with code 1").is_visible()
    resume.click()
    wait_until(lambda: len(launcher.configs) == 2, timeout=30)
    assert launcher.configs[-1].resume
    ada.get_by_role("button", name="Resume training", exact=True).wait_for(state="hidden", timeout=30_000)


def test_the_new_run_form_picks_a_family_and_starts_a_run_of_its_task(
    ada: Any, served: tuple[App, FakeLauncher]
) -> None:
    app, launcher = served
    ada.get_by_role("tab", name="Run").click()
    if ada.get_by_role("button", name="Start new run", exact=True).is_hidden():
        ada.get_by_text("New run", exact=True).click()
    field = "xpath=//label[text()='{}']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
    ada.locator(field.format("Task family")).first.click()
    ada.get_by_role("option", name="Gymnasium MuJoCo", exact=True).click()
    task = field.format("Task")
    wait_until(lambda: ada.locator(task).input_value().startswith("gym:"), timeout=10)
    assert ada.get_by_text("For example gym:", exact=False).first.is_visible()  # the family's names
    ada.locator(task).fill("gym:Hopper-v5")
    ada.locator(task).blur()
    ada.wait_for_timeout(500)  # the typed value reaches the server before the click does
    started = len(launcher.configs)
    ada.get_by_role("button", name="Start new run", exact=True).click()
    wait_until(lambda: len(launcher.configs) == started + 1, timeout=30)
    assert launcher.configs[-1].task == "gym:Hopper-v5" and app.active.config.task == "gym:Hopper-v5"
