"""The continuous schedule end to end: a real trainer process, a real app, two real Chromium tabs.

The trainer learns on a tiny SAC while people label in two tabs; nobody waits for anybody.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_app import wait_until
from test_browser import answer, browser, open_tab, shown_query

from app.config import ServeConfig
from app.server import App
from rune import metrics
from rune.config import TeacherConfig, TrainConfig
from rune.sac import SACConfig
from rune.store import Store

pytest.importorskip("playwright.sync_api")

__all__ = ["browser"]  # the fixture, shared with test_browser

pytestmark = pytest.mark.browser


def tiny_continuous_run(run_dir: Path) -> TrainConfig:
    """A continuous run that outlasts the test (the app stops it) on a SAC small enough for CI."""
    return TrainConfig(
        task="door-close-v3",
        teacher=TeacherConfig("human"),
        run_dir=run_dir,
        schedule="continuous",
        steps=200_000,
        seed_steps=256,
        unsup_steps=300,
        feedback=40,
        queue_min=2,
        queue_max=4,
        retrain_every=3,
        spend_by=0.01,
        segment_length=10,
        max_episode_steps=100,
        eval_every=600,
        eval_episodes=1,
        epic_samples=0,
        checkpoint_every=100_000,
        reset_updates=5,
        sac=SACConfig(hidden=32, n_hidden_layers=1, batch_size=64),
        threads=1,
        progress=False,
        show_eval=True,
    )


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[App]:
    run_dir = tmp_path_factory.mktemp("continuous") / "runs" / "live"
    app = App(ServeConfig(port=0, train=tiny_continuous_run(run_dir), clip_width=64, clip_height=64))
    app.start()
    yield app
    app.stop()


def env_step(store: Store, run_id: str) -> int:
    points = store.metrics(run_id, metrics.TRAIN_RETURN)
    return points[-1].step if points else 0


def test_labels_keep_flowing_while_the_trainer_learns_and_two_tabs_never_share_a_pair(
    browser: Any, served: App
) -> None:
    app = served
    ada = open_tab(browser, app.operator_url, "ada")  # waits for the first pair: from the seed steps
    bob = open_tab(browser, app.url, "bob")
    seen: dict[str, list[int]] = {"ada": [], "bob": []}
    with Store.open(app.active.run_dir) as store:
        run_id = app.active.run_id
        steps_at = []
        for _ in range(6):
            for name, page in (("ada", ada), ("bob", bob)):
                seen[name].append(answer(page, button="Left is better"))
                steps_at.append(env_step(store, run_id))
        assert not set(seen["ada"]) & set(seen["bob"])
        assert len(set(seen["ada"] + seen["bob"])) == 12
        # The trainer went on meanwhile, learnt from the labels as they came, and never waited.
        assert steps_at[-1] > steps_at[0]
        wait_until(lambda: len(store.metrics(run_id, metrics.REWARD_LABELS)) >= 3, timeout=60)
        trained_on = [int(p.value) for p in store.metrics(run_id, metrics.REWARD_LABELS)]
        assert trained_on[:3] == sorted(trained_on[:3]) and trained_on[0] >= 3
        phases = {event.message for event in store.events(run_id, "phase")}
        assert "learning" in phases and "waiting for labels" not in phases
        # A tab closed while it holds a pair gives it back, and the other tab gets it.
        held = shown_query(bob)
        bob.context.close()
        wait_until(lambda: store.get_query(held).status != "leased", timeout=15)
        for _ in range(2 * 4):  # the queue holds at most 4; the returned pair is among the oldest
            if answer(ada, button="Right is better") == held:
                break
        assert store.get_query(held).status == "answered"
    ada.context.close()


def test_the_progress_tab_shows_what_the_robot_does_now(browser: Any, served: App) -> None:
    page = open_tab(browser, served.url, None)
    page.wait_for_function("document.querySelector('.rune-eval') !== null", timeout=60_000)
    assert page.get_by_text("What the robot does now").is_visible()
    assert page.get_by_text("evaluation at step").first.is_visible()
    page.context.close()
