"""A person labels a task of every family in a real Chromium page: gymnasium, DeepMind Control and
one's own MJCF robot, as MetaWorld's are labelled in test_browser.py (real rollouts, real EGL clips,
a real viser server; the trainer is the fake launcher's)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_app import FakeLauncher, rollout_segments
from test_browser import answer, browser, labels, open_tab  # noqa: F401 (the fixture)
from test_tasks import DMC_WALKER

from app.config import ServeConfig
from app.runs import instruction
from app.server import App
from rune.config import TeacherConfig, TrainConfig
from rune.rundir import new_run_record
from rune.store import NewQuery, Store

pytestmark = pytest.mark.browser

STEPS, LENGTH = 40, 10


@pytest.fixture
def served(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[App]:
    """The app serving a run of `request.param` whose store holds pairs of a real rollout of it."""
    task = request.param
    run_dir = tmp_path / "run"
    config = TrainConfig(
        task=task, teacher=TeacherConfig("human"), run_dir=run_dir, feedback=10, segment_length=LENGTH
    )
    with Store.open(run_dir) as store:
        store.create_run("run", new_run_record(config))
        store.set_run_status("run", "running")
        ids = [store.add_segment("run", segment) for segment in rollout_segments(STEPS, LENGTH, task=task)]
        pairs = list(itertools.combinations(ids, 2))[:4]
        store.add_queries("run", 0, [NewQuery(a, b, 1.0, 0.5, 0.0) for a, b in pairs])
        store.add_event("run", "phase", "waiting for labels")
    app = App(ServeConfig(port=0, train=config, clip_width=64, clip_height=64), launcher=FakeLauncher())
    app.start()
    yield app
    app.stop()


@pytest.mark.parametrize(
    "served",
    ["gym:HalfCheetah-v5", DMC_WALKER, "module:examples.two_link_arm:TwoLinkArm"],
    indirect=True,
)
def test_a_person_labels_a_task_of_every_family_in_the_browser(served: App, browser: Any) -> None:  # noqa: F811
    page = open_tab(browser, served.url, "Grace")
    try:
        question = instruction(served.active.config.task)
        assert page.get_by_text(question, exact=True).first.is_visible()
        query = answer(page, button="Left is better")
        assert labels(served)[query][:2] == ("left", "Grace")
    finally:
        page.context.close()
