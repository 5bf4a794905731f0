"""A person labels a task of every family in a real Chromium page: gymnasium, DeepMind Control and
one's own MJCF robot, as MetaWorld's are labelled in test_browser.py (real rollouts, real EGL clips,
a real viser server; the trainer is the fake launcher's)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_app import FakeLauncher
from test_browser import answer, browser, labels, open_tab  # noqa: F401 (the fixture)
from test_tasks import DMC_WALKER

from app.config import ServeConfig
from app.runs import instruction
from app.server import App
from rune.config import TeacherConfig, TrainConfig
from rune.families import open_task
from rune.rundir import new_run_record
from rune.store import NewQuery, Store
from rune.types import Segment

pytestmark = pytest.mark.browser

STEPS, LENGTH = 40, 10


def rollout(task: str) -> list[Segment]:
    """Consecutive `LENGTH`-step segments of one random-action episode of `task`."""
    rng = np.random.default_rng(0)
    rows = []
    with open_task(task, seed=0, max_episode_steps=STEPS) as env:
        obs = env.reset()
        for _ in range(STEPS):
            physics = env.physics_state()
            action = rng.uniform(-1, 1, env.act_dim).astype(np.float32)
            step = env.step(action)
            rows.append((obs, action, step.reward, physics))
            obs = step.obs
        assert env.task_state is not None
        task_state = env.task_state
    return [
        Segment(
            obs=np.stack([r[0] for r in rows[start : start + LENGTH]]),
            act=np.stack([r[1] for r in rows[start : start + LENGTH]]),
            true_reward=np.array([r[2] for r in rows[start : start + LENGTH]], np.float32),
            physics=np.stack([r[3] for r in rows[start : start + LENGTH]]),
            task_state=task_state,
            episode=0,
            start=start,
        )
        for start in range(0, STEPS - LENGTH + 1, LENGTH)
    ]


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
        ids = [store.add_segment("run", segment) for segment in rollout(task)]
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
