"""Three people label one run in three real Chromium tabs, one of them at random; the operator's
Run tab singles that one out, its switch leaves their labels out of training, and its form makes
a pair a gold pair.

The run's pairs come from a real MetaWorld rollout; half of them plan an overlap, the first two are
gold pairs (as an operator marks them), and the reward model's prediction stored with each pair
is confident and right (as a trained model's mostly is), so a few labels each are evidence enough.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_app import FakeLauncher, make_run, rollout_segments
from test_browser import answer, browser, open_tab, serious_violations, shown_query

from app.config import ServeConfig
from app.labellers import GOLD_BUTTON, GOLD_PAIR, GOLD_TRUTH, USE_LABEL
from app.server import App
from rune import crowd
from rune.store import NewQuery, Store

pytest.importorskip("playwright.sync_api")

__all__ = ["browser"]  # the fixture, shared with test_browser

pytestmark = pytest.mark.browser

RUN = "crowd"
PAIRS = 30


@pytest.fixture
def served(tmp_path: Path) -> Iterator[App]:
    segments = rollout_segments(steps=120)
    config = make_run(tmp_path / "runs" / RUN, segments, queries=0, feedback=PAIRS)
    returns = [s.true_return for s in segments]
    with Store.open(config.resolved_run_dir()) as store:
        ids = list(range(1, len(segments) + 1))  # make_run stored them in order in a fresh store
        assert [store.get_segment(i).true_return for i in ids] == returns
        pairs = [(a, b) for a, b in itertools.combinations(ids, 2) if returns[a - 1] != returns[b - 1]]
        right = [returns[b - 1] > returns[a - 1] for a, b in pairs[:PAIRS]]
        asked = [
            NewQuery(a, b, float(PAIRS - i), 0.9 if r else 0.1, 0.05)
            for i, ((a, b), r) in enumerate(zip(pairs, right, strict=False))
        ]
        queries = store.add_queries(RUN, 0, asked)
        store.plan_checks({q: "overlap" for q in queries[2::2]})
        for query_id, r in zip(queries[:2], right, strict=False):  # the first two, marked gold
            store.set_truth(query_id, float(r))
    app = App(ServeConfig(port=0, train=config, clip_width=64, clip_height=64), launcher=FakeLauncher())
    app.start()
    yield app
    app.stop()


def field(label: str) -> str:
    """The input of the side panel's widget labelled `label` (viser does not tie the two)."""
    text = f'"{label}"' if "'" in label else f"'{label}'"
    return f"xpath=//label[text()={text}]/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"


def truthful_choice(app: App, query_id: int) -> str:
    """What a careful person answers: the segment of the higher true return."""
    with Store.open(app.active.run_dir, create=False) as store:
        query = store.get_query(query_id)
        r0, r1 = (store.get_segment(i).true_return for i in (query.segment0_id, query.segment1_id))
    return "Right is better" if r1 > r0 else "Left is better"


def test_the_run_tab_singles_out_the_labeller_answering_at_random(browser: Any, served: App) -> None:
    rng = np.random.default_rng(1)
    tabs = {
        "ada": open_tab(browser, served.operator_url, "ada"),
        "bo": open_tab(browser, served.url, "bo"),
        "cy": open_tab(browser, served.url, "cy"),
    }
    try:
        turns = ["ada", "bo", "cy", "cy"] * 7  # the careless one clicks fastest
        for name in turns:
            page = tabs[name]
            if name == "cy":
                answer(page, button=str(rng.choice(["Left is better", "Right is better"])))
            else:
                answer(page, button=truthful_choice(served, shown_query(page)))
        with Store.open(served.active.run_dir, create=False) as store:
            estimate = crowd.estimate_run(store, RUN)
            checks = store.query_checks(RUN)
            kinds = {checks[lq.query.id].check for lq in store.labelled_queries(RUN, checks=True)}
        assert {"overlap", "gold"} <= kinds  # people were asked the checks, never told which
        careless = estimate.get("cy")
        assert careless is not None and careless.eps_low > 0.2
        ada = tabs["ada"]
        ada.get_by_role("tab", name="Run").click()
        ada.get_by_text("answers look careless").wait_for(timeout=10_000)
        panel = ada.locator('[data-dock-region="right"]')
        text = panel.inner_text()
        flagged = [block.split("\n")[0] for block in text.split("\n\n") if "answers look careless" in block]
        assert flagged and all(line.startswith("cy") for line in flagged), flagged
        assert "bo" in text and "per pair (median)" in text and "Agrees with others" in text
        ada.screenshot(path=str(served.active.run_dir / "labellers.png"))  # to look at
        assert serious_violations(ada) == []  # the list and its switches, to a screen reader
        ada.locator(field(USE_LABEL.format(name="cy"))).click()
        ada.get_by_text("labels are left out of the reward model's training").wait_for(timeout=10_000)
        with Store.open(served.active.run_dir, create=False) as store:
            assert store.excluded(RUN) == {"cy"}
            labels = crowd.training_labels(store, RUN, "off")
        assert {lq.label.annotator for lq in labels.labelled} == {"ada", "bo"}
        panel.get_by_text("left out of training").wait_for(timeout=10_000)
        # The operator knows the answer to a pair, and makes it a gold pair.
        ada.locator(field(GOLD_PAIR)).fill(str(PAIRS))
        ada.locator(field(GOLD_PAIR)).blur()
        panel.locator(field(GOLD_TRUTH)).first.click()  # a Select: the shown input before its hidden value
        ada.get_by_role("option", name="Right is better").click()
        ada.wait_for_timeout(500)  # the values reach the server before the click does
        ada.get_by_role("button", name=GOLD_BUTTON, exact=True).click()
        ada.get_by_text(f"Pair #{PAIRS} is a gold pair").wait_for(timeout=10_000)
        with Store.open(served.active.run_dir, create=False) as store:
            assert store.query_checks(RUN)[PAIRS].truth == 1.0
    finally:
        for page in tabs.values():
            page.context.close()
