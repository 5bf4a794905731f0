"""The labelling app without a browser: its maths, its checks, the clip worker, the trainer watch.

`make_run` (also used by the browser tests) builds a run directory whose store holds a run,
segments of a real short MetaWorld rollout and pending queries, as the trainer would leave them
when a feedback session opens.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from store_writer import make_segment

from app.clips import OpenQueries, clip_html, notice_html, wanted
from app.config import ServeConfig
from app.labelling import after_choice_text
from app.panels import outcome_text, summary_text
from app.runs import FormError, fresh_run_dir, instruction, new_run_config
from app.server import App, prepare, serve_main
from app.stats import (
    Agreement,
    Curve,
    SnapshotReader,
    next_pairs_text,
    oracle_agreement,
    steps_per_second,
)
from app.trainer_process import SpawnedTrainer, config_from_stored, describe_exit
from rune import metrics
from rune.config import TeacherConfig, TrainConfig
from rune.families import open_task
from rune.rundir import RunLock, RunLockedError
from rune.schedule import Schedule
from rune.store import LabelledQuery, Metric, NewQuery, Store, StoreError
from rune.types import Label, Query, Segment

TASK = "door-close-v3"


# A run as the trainer leaves it when a feedback session opens.


def rollout_segments(steps: int = 60, length: int = 10, seed: int = 0, task: str = TASK) -> list[Segment]:
    """Consecutive `length`-step segments of one random-action episode of `task` (of any family)."""
    rng = np.random.default_rng(seed)
    rows = []
    with open_task(task, seed=seed, max_episode_steps=max(steps, 500)) as env:
        obs = env.reset()
        for _ in range(steps):
            physics = env.physics_state()
            action = rng.uniform(-1, 1, env.act_dim).astype(np.float32)
            step = env.step(action)
            rows.append((obs, action, step.reward, physics))
            obs = step.obs
        assert env.task_state is not None
        task_state = env.task_state
    return [
        Segment(
            obs=np.stack([r[0] for r in rows[start : start + length]]),
            act=np.stack([r[1] for r in rows[start : start + length]]),
            true_reward=np.array([r[2] for r in rows[start : start + length]], np.float32),
            physics=np.stack([r[3] for r in rows[start : start + length]]),
            task_state=task_state,
            episode=0,
            start=start,
        )
        for start in range(0, steps - length + 1, length)
    ]


def make_run(
    run_dir: Path, segments: list[Segment], queries: int = 15, teacher: str = "human", **overrides: object
) -> TrainConfig:
    """A run directory whose store holds a running run and `queries` pending pairs of session 0."""
    fields: dict[str, object] = {"feedback": 100, "segment_length": segments[0].length, **overrides}
    config = TrainConfig(task=TASK, teacher=TeacherConfig(teacher), run_dir=run_dir, **fields)  # type: ignore[arg-type]
    run_id = run_dir.name
    with Store.open(run_dir) as store:
        store.create_run(run_id, json.loads(json.dumps(dataclasses.asdict(config), default=str)))
        store.set_run_status(run_id, "running")
        ids = [store.add_segment(run_id, segment) for segment in segments]
        pairs = list(itertools.islice(itertools.combinations(ids, 2), queries))
        store.add_queries(
            run_id, 0, [NewQuery(a, b, float(queries - i), 0.5, 0.01 * i) for i, (a, b) in enumerate(pairs)]
        )
        store.add_event(run_id, "phase", "waiting for labels")
    return config


class FakeTrainer:
    """A trainer handle whose death the test decides."""

    def __init__(self) -> None:
        self.exitcode: int | None = None
        self.error: str | None = None
        self.stopped = False

    def stop(self, timeout: float = 10.0) -> None:
        self.stopped = True
        if self.exitcode is None:
            self.exitcode = -15


class FakeLauncher:
    """Records every configuration it is asked to train and hands back `FakeTrainer`s."""

    def __init__(self) -> None:
        self.configs: list[TrainConfig] = []
        self.locks: list[RunLock | None] = []
        self.trainers: list[FakeTrainer] = []

    def __call__(self, config: TrainConfig, lock: RunLock | None = None) -> FakeTrainer:
        self.configs.append(config)
        self.locks.append(lock)
        self.trainers.append(FakeTrainer())
        return self.trainers[-1]


def wait_until(condition: Callable[[], object], timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("timed out waiting")
        time.sleep(0.02)


@pytest.fixture(scope="module")
def segments() -> list[Segment]:
    return rollout_segments()


# What people see of the learning.


def _labelled(qid: int, seg0: int, seg1: int, choice: str, annotator: str) -> LabelledQuery:
    query = Query(qid, "r", 0, seg0, seg1, 1.0, 0.5, 0.1, "answered")
    return LabelledQuery(query, Label(qid, choice, annotator, "human", "2026-01-01T00:00:00+00:00", 1.0))  # type: ignore[arg-type]


def test_agreement_counts_only_clear_choices_on_pairs_that_differ() -> None:
    returns = {1: 5.0, 2: 1.0, 3: 1.0}
    labelled = [
        _labelled(1, 1, 2, "left", "ada"),  # agrees: 5 > 1
        _labelled(2, 2, 1, "left", "ada"),  # disagrees
        _labelled(3, 1, 2, "equal", "ada"),  # not decisive
        _labelled(4, 2, 3, "right", "ada"),  # equal returns: nothing to agree with
        _labelled(5, 2, 1, "right", "bob"),
        _labelled(6, 1, 2, "skip", "bob"),
    ]
    agreement = oracle_agreement(labelled, returns.__getitem__)
    assert agreement == {"ada": Agreement(2, 1), "bob": Agreement(1, 1)}
    assert agreement["ada"].rate == 0.5 and Agreement(0, 0).rate is None


def test_next_pairs_text_counts_steps_to_the_next_session() -> None:
    schedule = Schedule(first_session=10_000, interval=10_000, steps=100_000, budget=500, session_size=50)
    assert schedule.next_session_step(None) == 10_000 and schedule.next_session_step(2) == 40_000
    text = next_pairs_text(schedule, env_step=33_000, last_session=2, labels_used=150, steps_per_second=50.0)
    assert text == "The next 50 pairs come after about 7,000 more environment steps (about 2 min)."
    assert "7,000" in next_pairs_text(schedule, 33_000, 2, 150, None)
    assert next_pairs_text(schedule, 33_000, 2, 499, None).startswith("The next pair comes after")
    assert "spent" in next_pairs_text(schedule, 33_000, 2, 500, 50.0)
    assert "no more pairs" in next_pairs_text(schedule, 95_000, 8, 450, 50.0)
    assert "being chosen now" in next_pairs_text(schedule, 40_000, 2, 150, 50.0)
    assert "with other labellers" in next_pairs_text(schedule, 33_000, 2, 150, 50.0, waiting=3)


def test_next_pairs_text_of_the_continuous_schedule_tells_the_pace() -> None:
    schedule = Schedule(
        first_session=5000, interval=2500, steps=30_000, budget=200, session_size=50, kind="continuous",
        first_query=1000, queue_min=4, queue_max=10, spend_by=0.5,
    )  # fmt: skip
    assert "seed steps" in next_pairs_text(schedule, 400, None, 0, None)
    assert "being chosen now" in next_pairs_text(schedule, 1000, None, 0, 30.0)
    held = next_pairs_text(schedule, env_step=8000, last_session=20, labels_used=105, steps_per_second=35.0)
    assert held == (
        "The labels are paced over the run (105 of 200 open now): the next pair comes after about "
        "74 more environment steps (about 1 s)."
    )
    assert schedule.allowance(8000 + 74) > 105 >= schedule.allowance(8000 + 73)
    assert "with other labellers" in next_pairs_text(schedule, 8000, 20, 100, 35.0, waiting=2)
    assert "spent" in next_pairs_text(schedule, 20_000, 40, 200, 35.0)


def test_steps_per_second_from_metric_timestamps() -> None:
    points = [
        Metric("r", step, "train/return", 0.0, f"2026-01-01T00:00:{s:02d}+00:00")
        for step, s in [(0, 0), (500, 10)]
    ]
    assert steps_per_second(points) == pytest.approx(50.0)
    assert steps_per_second(points[:1]) is None


def test_snapshot_reads_phase_steps_labels_curves_and_agreement(
    tmp_path: Path, segments: list[Segment]
) -> None:
    config = make_run(tmp_path / "run", segments, queries=3, seed_steps=1000, unsup_steps=9000)
    with Store.open(tmp_path / "run") as store:
        run_id = "run"
        store.add_metrics(run_id, 500, {"train/return": 1.0})
        store.add_metrics(run_id, 1000, {"train/return": 2.0, "eval/success_rate": 0.2, "eval/return": 30.0})
        store.add_metrics(run_id, 1000, {"reward/accuracy": 0.75})
        store.add_event(run_id, "phase", "learning")
        for choice in ("left", "skip"):
            query = store.claim_next(run_id, "tab")
            assert query is not None
            store.submit_label(query.id, "tab", choice, "ada", "human")
        snapshot = SnapshotReader(store, run_id).read()
    assert snapshot.exists and snapshot.status == "running" and snapshot.phase == "learning"
    assert (snapshot.env_step, snapshot.total_steps, snapshot.budget) == (1000, config.steps, 100)
    assert (snapshot.labels_used, snapshot.answered, snapshot.session_answered, snapshot.session_waiting) == (
        1,
        2,
        2,
        1,
    )
    assert (
        snapshot.success.last == 0.2
        and snapshot.returns.last == 30.0
        and snapshot.reward_accuracy.last == 0.75
    )
    assert snapshot.agreement["ada"].decided <= 1
    assert "with other labellers" in snapshot.next_pairs


def test_the_wait_is_estimated_from_the_current_phase_only(tmp_path: Path) -> None:
    config = TrainConfig(task=TASK, run_dir=tmp_path / "run", seed_steps=1000, unsup_steps=4000)
    with Store.open(tmp_path / "run") as store:
        store.create_run("run", json.loads(json.dumps(dataclasses.asdict(config), default=str)))
        reader = SnapshotReader(store, "run")

        def episode_ends(steps: tuple[int, ...], seconds_apart: float) -> None:
            for step in steps:
                store.add_metrics("run", step, {metrics.TRAIN_RETURN: 0.0})
                time.sleep(seconds_apart)

        store.add_event("run", "phase", "collecting")
        episode_ends((500, 1000), 0.01)  # random steps: fast, and no guide to what follows
        assert "(about" not in reader.read().next_pairs
        store.add_event("run", "phase", "pre-training")
        episode_ends((1500, 2000), 1.0)  # 500 steps a second
        assert "after about 3,000 more environment steps (about 10 s)" in reader.read().next_pairs


def test_the_progress_summary_says_when_training_holds_for_labels(tmp_path: Path) -> None:
    config = TrainConfig(task=TASK, run_dir=tmp_path / "run", schedule="continuous", hold_behind=10)
    with Store.open(tmp_path / "run") as store:
        store.create_run("run", json.loads(json.dumps(dataclasses.asdict(config), default=str)))
        store.set_run_status("run", "running")
        store.add_event("run", "phase", "learning")
        store.add_metrics("run", 9000, {metrics.TRAIN_RETURN: 0.0})
        learning = SnapshotReader(store, "run").read()
        store.add_event("run", "phase", "waiting for labels")
        holding = SnapshotReader(store, "run").read()
    assert learning.schedule is not None and learning.env_step == 9000
    assert "holds" not in summary_text(learning, None, labelled=0)
    behind = learning.schedule.allowance(9000)  # no labels yet
    assert f"**Training holds** for the labels to catch up with the pace ({behind} labels behind)" in (
        summary_text(holding, None, labelled=0)
    )


def test_agreement_and_disagreement_appear_only_after_a_choice(
    tmp_path: Path, segments: list[Segment]
) -> None:
    make_run(tmp_path / "run", segments, queries=2)
    with Store.open(tmp_path / "run") as store:
        snapshot = SnapshotReader(store, "run").read()
    snapshot = dataclasses.replace(snapshot, agreement={"ada": Agreement(4, 3)})
    assert "agrees" not in summary_text(snapshot, "ada", labelled=0)  # ada's other tab has labelled
    assert "agrees with the true reward on 75% of 4" in summary_text(snapshot, "ada", labelled=1)
    query = Query(1, "run", 0, 1, 2, 1.0, 0.62, 0.125, "answered")
    assert "0.125" in after_choice_text("left", query) and "left is better" in after_choice_text(
        "left", query
    )


def test_clip_html_is_a_looping_inline_video_at_the_chosen_speed() -> None:
    html = clip_html(7, b"\x00\x01mp4", speed=0.5, nonce=3, alt='Pair #7: "left" & right')
    assert 'data-query-id="7"' in html and "data:video/mp4;base64,AAFtcDQ=" in html
    assert 'aria-label="Pair #7: &quot;left&quot; &amp; right"' in html
    assert all(word in html for word in ("autoplay", "loop", "muted", "playsinline", "playbackRate=0.5"))
    assert clip_html(7, b"x", 1.0, 1, "a") != clip_html(7, b"x", 1.0, 2, "a")  # a new nonce restarts the clip
    assert "&lt;b&gt;" in notice_html("<b>")


def test_instruction_comes_from_the_task_list_with_a_default() -> None:
    assert instruction("no-such-task-v3") == "Which robot does the no such task task better?"
    assert instruction(TASK) == "Which robot closes the door better?"


# Checks of options and of the new-run form.


def test_new_run_form_refuses_bad_input_with_a_clear_message(tmp_path: Path) -> None:
    base = TrainConfig(run_dir=tmp_path / "runs" / "first", teacher=TeacherConfig("human"))
    with pytest.raises(
        FormError, match=r"unknown MetaWorld task 'door-clse-v3'\. Did you mean door-close-v3"
    ):
        new_run_config(base, "door-clse-v3", "rune", 500, 0.05, 1e-5)
    with pytest.raises(FormError, match="unknown method"):
        new_run_config(base, TASK, "magic", 500, 0.05, 1e-5)
    with pytest.raises(FormError, match="whole number"):
        new_run_config(base, TASK, "rune", 10.5, 0.05, 1e-5)
    with pytest.raises(FormError, match="--rho"):
        new_run_config(base, TASK, "rune", 500, 0.05, 1.5)
    for budget in (math.nan, math.inf):  # int() of these would raise inside the form's callback
        with pytest.raises(FormError, match="whole number"):
            new_run_config(base, TASK, "rune", budget, 0.05, 1e-5)
    for beta0 in (math.nan, math.inf):
        with pytest.raises(FormError, match="--beta0 must be a finite number"):
            new_run_config(base, TASK, "rune", 500, beta0, 1e-5)
    config = new_run_config(base, " door-open-v3 ", "pebble", 200, 0.1, 1e-4)
    assert (config.task, config.method, config.feedback, config.teacher.name) == (
        "door-open-v3",
        "pebble",
        200,
        "human",
    )
    assert config.run_dir == tmp_path / "runs" / "door-open-v3-pebble-s0" and not config.resume


def test_fresh_run_dir_never_reuses_a_directory(tmp_path: Path) -> None:
    assert fresh_run_dir(tmp_path, "a") == tmp_path / "a"
    (tmp_path / "a").mkdir()
    (tmp_path / "a-2").mkdir()
    assert fresh_run_dir(tmp_path, "a") == tmp_path / "a-3"


def test_serve_options_are_checked_before_anything_starts(tmp_path: Path, segments: list[Segment]) -> None:
    run_dir = tmp_path / "run"
    with pytest.raises(FormError, match="unknown MetaWorld task"):
        prepare(ServeConfig(train=TrainConfig(task="nope-v3", run_dir=run_dir)))
    with pytest.raises(FormError, match="nothing to resume"):
        prepare(ServeConfig(train=TrainConfig(run_dir=run_dir, resume=True)))
    with pytest.raises(FormError, match="--port"):
        prepare(ServeConfig(port=70000, train=TrainConfig(run_dir=run_dir)))
    past_the_end = ServeConfig(train=TrainConfig(run_dir=run_dir, entropy_dims=(4, 39)))
    with pytest.raises(FormError, match="door-close-v3's observations have 39 entries, numbered 0-38"):
        prepare(past_the_end)
    assert serve_main(past_the_end) == 2 and not run_dir.exists()
    make_run(run_dir, segments, queries=1, feedback=77)
    with pytest.raises(FormError, match="already holds a run: add --resume"):
        prepare(ServeConfig(train=TrainConfig(run_dir=run_dir)))
    with pytest.raises(FormError, match="before its first checkpoint"):
        prepare(ServeConfig(train=TrainConfig(run_dir=run_dir, resume=True)))
    (run_dir / "checkpoint.pt").touch()
    resumed = prepare(ServeConfig(train=TrainConfig(task="door-open-v3", run_dir=run_dir, resume=True))).train
    assert (resumed.task, resumed.feedback, resumed.resume, resumed.run_dir) == (TASK, 77, True, run_dir)


def test_serve_refuses_a_file_as_its_run_directory_and_leaves_it_alone(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty"
    empty.touch()
    with pytest.raises(FormError, match="is a file: pass a directory"):
        prepare(ServeConfig(train=TrainConfig(run_dir=empty)))
    assert serve_main(ServeConfig(train=TrainConfig(run_dir=empty))) == 2
    assert "is a file" in capsys.readouterr().err and empty.stat().st_size == 0
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "store.sqlite").touch()
    with pytest.raises(StoreError, match="is empty"):
        prepare(ServeConfig(train=TrainConfig(run_dir=tmp_path / "run")))
    assert (tmp_path / "run" / "store.sqlite").stat().st_size == 0


def test_a_stored_config_rebuilds_the_same_train_config(tmp_path: Path) -> None:
    config = TrainConfig(task="reach-v3", feedback=40, run_dir=tmp_path / "r", entropy_dims=(4, 5, 6))
    stored = json.loads(json.dumps(dataclasses.asdict(config), default=str))
    stored["from_a_newer_version"] = 1
    assert config_from_stored(stored, tmp_path / "r") == config


def test_a_config_stored_with_flat_teacher_options_still_reads(tmp_path: Path) -> None:
    stored = json.loads(json.dumps(dataclasses.asdict(TrainConfig(run_dir=tmp_path / "r")), default=str))
    del stored["teacher"]
    stored.update(teacher="noisy", teacher_beta=2.5, teacher_gamma=None, teacher_eps=0.1)
    teacher = config_from_stored(stored, tmp_path / "r").teacher
    assert teacher == TeacherConfig("noisy", beta=2.5, eps=0.1)
    assert teacher.overrides() == {"beta": 2.5, "eps": 0.1}


def test_teacher_flags_keep_their_names_beside_the_nested_ones() -> None:
    import tyro

    args = ["--teacher", "noisy", "--teacher-beta", "2", "--teacher.eps", "0.1"]
    assert tyro.cli(TrainConfig, args=args).teacher == TeacherConfig("noisy", beta=2.0, eps=0.1)
    serve = tyro.cli(ServeConfig, args=["--teacher", "oracle"])
    assert serve.train.teacher.name == "oracle" and serve.train.feedback == 200
    assert serve.train.schedule == "continuous" and tyro.cli(TrainConfig, args=[]).schedule == "sessions"


# The clip worker's queue.


def test_open_queries_follow_claim_order_and_drop_answered_and_stale_ones(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    with Store.open(tmp_path / "run") as store:
        store.create_run("run", {})
        seg = [store.add_segment("run", make_segment(rng)) for _ in range(3)]
        store.add_queries("run", 0, [NewQuery(seg[0], seg[1], 1.0), NewQuery(seg[1], seg[2], 3.0)])
        feed = OpenQueries(store, "run")
        assert [q.id for q in feed.refresh()] == [2, 1]
        claimed = store.claim_next("run", "tab")
        assert claimed is not None and claimed.id == 2
        assert [(q.id, q.status) for q in feed.refresh()] == [(2, "leased"), (1, "pending")]
        assert [q.id for q in wanted(feed.refresh(), lambda i: i == 2, prerender=1)] == [1]
        store.submit_label(2, "tab", "left", "ada", "human")
        assert store.claim_next("run", "tab") is not None  # query 1, held while its session closes
        store.close_session("run", 0)
        store.add_queries("run", 1, [NewQuery(seg[0], seg[2], 9.0)])
        assert [(q.id, q.status) for q in feed.refresh()] == [(1, "leased"), (3, "pending")]
        store.release("tab")  # a closed session's pending query is never handed out again
        assert [q.id for q in feed.refresh()] == [3]
        assert not store.session_closed("run", 1)
        store.close_session("run", 1)  # closed before its pairs were answered, and no session after it
        assert store.session_closed("run", 1) and feed.refresh() == []


def test_pairs_held_back_are_rendered_after_those_handed_out_and_dropped_with_their_session(
    tmp_path: Path,
) -> None:
    rng = np.random.default_rng(0)
    with Store.open(tmp_path / "run") as store:
        store.create_run("run", {})
        seg = [store.add_segment("run", make_segment(rng)) for _ in range(3)]
        store.add_queries("run", 0, [NewQuery(seg[0], seg[1], 1.0)])
        store.add_queries(
            "run", 0, [NewQuery(seg[1], seg[2], 9.0), NewQuery(seg[0], seg[2], 5.0)], ahead=True
        )
        feed = OpenQueries(store, "run")
        assert [(q.id, q.status) for q in feed.refresh()] == [(2, "ahead"), (3, "ahead"), (1, "pending")]
        # Ready when the pace opens them: after the pairs a tab may be handed now.
        assert [q.id for q in wanted(feed.refresh(), lambda i: False, prerender=2)] == [1, 2]
        assert [q.id for q in wanted(feed.refresh(), lambda i: i == 1, prerender=3)] == [2, 3]
        store.close_session("run", 0)
        assert feed.refresh() == []


def test_open_queries_keep_every_open_session_of_the_continuous_schedule(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    with Store.open(tmp_path / "run") as store:
        store.create_run("run", {})
        seg = [store.add_segment("run", make_segment(rng)) for _ in range(3)]
        store.add_queries("run", 0, [NewQuery(seg[0], seg[1], 1.0)])
        store.add_queries("run", 1, [NewQuery(seg[1], seg[2], 5.0)])  # a later batch of one queue
        feed = OpenQueries(store, "run")
        assert [q.id for q in feed.refresh()] == [1, 2]  # the older batch first, as claim_next hands out
        assert store.pending_count("run") == 2 and store.pending_count("run", 0) == 1
        store.close_open_sessions("run")  # the run ended
        assert feed.refresh() == [] and store.pending_count("run") == 0
        assert store.claim_next("run", "tab") is None


def test_clip_worker_keeps_the_next_pairs_rendered_ahead(tmp_path: Path, segments: list[Segment]) -> None:
    from app.clips import ClipWorker
    from app.runs import ActiveRun

    config = make_run(tmp_path / "run", segments, queries=5)
    ready: list[int] = []
    with Store.open(tmp_path / "run") as store:
        worker = ClipWorker(64, 64, prerender=2, on_ready=ready.append)
        worker.follow(ActiveRun(config, store))
        worker.start()
        try:
            wait_until(lambda: len(ready) >= 2, timeout=60)
            time.sleep(0.5)
            assert ready == [1, 2]  # the two best pending pairs, and no more
            clip = worker.clip(1)
            assert clip is not None and len(clip) > 100 and worker.clip(3) is None
            assert store.claim_next("run", "tab") is not None  # query 1 is taken: 3 is now within reach
            worker.wake()
            wait_until(lambda: 3 in ready, timeout=30)
        finally:
            worker.stop()


def test_clip_worker_renders_pairs_held_back_so_they_are_ready_when_released(
    tmp_path: Path, segments: list[Segment]
) -> None:
    from app.clips import ClipWorker
    from app.runs import ActiveRun

    config = make_run(tmp_path / "run", segments, queries=1)
    ready: list[int] = []
    with Store.open(tmp_path / "run") as store:
        store.add_queries("run", 0, [NewQuery(1, 3, 5.0), NewQuery(2, 3, 9.0)], ahead=True)
        worker = ClipWorker(64, 64, prerender=3, on_ready=ready.append)
        worker.follow(ActiveRun(config, store))
        worker.start()
        try:
            wait_until(lambda: len(ready) >= 3, timeout=60)
            assert ready == [1, 3, 2]  # the pending pair, then those held back in their claim order
            assert store.claim_next("run", "a") is not None and store.claim_next("run", "b") is None
            store.release_ahead("run", 1)
            released = store.claim_next("run", "b")
            assert released is not None and released.id == 3 and worker.clip(3) is not None
        finally:
            worker.stop()


# The trainer process and its watch.


def _exit_with_three(config: TrainConfig, lock: RunLock | None) -> None:
    raise SystemExit(3)


def _sleep(config: TrainConfig, lock: RunLock | None) -> None:
    time.sleep(60)


def _hold_for_a_second(config: TrainConfig, lock: RunLock | None) -> None:
    assert lock is not None and lock.held
    with lock:  # handed over held: not taken again
        time.sleep(1.0)


def test_a_spawned_trainer_reports_how_it_ended(tmp_path: Path) -> None:
    trainer = SpawnedTrainer(TrainConfig(run_dir=tmp_path), target=_exit_with_three)
    trainer.process.join(60)
    assert trainer.exitcode == 3 and describe_exit(3) == "exited with code 3"
    sleeper = SpawnedTrainer(TrainConfig(run_dir=tmp_path), target=_sleep)
    sleeper.stop()
    assert sleeper.exitcode == -15 and describe_exit(-15) == "was killed by SIGTERM"


def test_a_spawned_trainer_is_handed_the_run_lock_held(tmp_path: Path) -> None:
    lock = RunLock(tmp_path)
    lock.acquire()
    trainer = SpawnedTrainer(TrainConfig(run_dir=tmp_path), lock, target=_hold_for_a_second)
    lock.release()  # the child still holds it, through the same open file
    with pytest.raises(RunLockedError, match=f"process {os.getpid()}:"):  # the launcher, not the child
        RunLock(tmp_path).acquire()
    trainer.process.join(60)
    assert trainer.exitcode == 0
    with RunLock(tmp_path):  # both let go: free
        pass


@pytest.fixture
def oracle_app(tmp_path: Path, segments: list[Segment]) -> Iterator[tuple[App, FakeLauncher]]:
    config = make_run(tmp_path / "runs" / "demo", segments, queries=2, teacher="oracle")
    launcher = FakeLauncher()
    app = App(ServeConfig(port=0, train=config), launcher=launcher)
    app.start()
    yield app, launcher
    app.stop()


def test_a_restarted_app_gives_back_the_pairs_its_dead_tabs_held(
    tmp_path: Path, segments: list[Segment]
) -> None:
    config = make_run(tmp_path / "run", segments, queries=3, teacher="oracle")
    with Store.open(tmp_path / "run") as store:  # as a killed server's tab and a teacher left them
        tab = store.claim_next("run", "tab-3-0a1b2c3d", lease_seconds=300)
        teacher = store.claim_next("run", "teacher:oracle", lease_seconds=300)
    assert tab is not None and teacher is not None
    app = App(ServeConfig(port=0, train=config), launcher=FakeLauncher())
    app.start()
    try:
        assert app.active.store.get_query(tab.id).status == "pending"
        assert app.active.store.get_query(teacher.id).status == "leased"  # not a tab's: left alone
    finally:
        app.stop()


def test_a_saved_label_has_the_app_read_the_run_without_waiting_for_its_tick(
    tmp_path: Path, segments: list[Segment], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("app.server.TICK_SECONDS", 60.0)  # no tick of its own within the test
    config = make_run(tmp_path / "run", segments, queries=2)
    app = App(ServeConfig(port=0, train=config), launcher=FakeLauncher())
    app.start()
    try:
        app.read_now()
        wait_until(lambda: app.snapshot.exists and app.snapshot.session_waiting == 2, timeout=10)
        query = app.active.store.claim_next("run", "tab-1")
        assert query is not None
        app.active.store.submit_label(query.id, "tab-1", "left", "ada", "human", 3.0)
        time.sleep(0.5)
        assert app.snapshot.session_waiting == 2  # read before the label: nothing read it since
        app.read_now()  # as a tab does once it has saved a label
        wait_until(lambda: app.snapshot.session_waiting == 1, timeout=10)
    finally:
        app.stop()


def test_a_silent_trainer_death_is_recorded_and_can_be_resumed(oracle_app: tuple[App, FakeLauncher]) -> None:
    app, launcher = oracle_app
    assert app.url.startswith("http://127.0.0.1:") and launcher.configs[0].resume is False
    assert app.trainer_status().alive
    launcher.trainers[0].exitcode = -9
    app.tick()
    run = app.active.store.get_run(app.active.run_id)
    assert run is not None and run.status == "failed"
    assert run.last_error == "the trainer process was killed by SIGKILL without reporting an error"
    app.tick()
    status = app.trainer_status()
    assert status.can_resume and not status.alive and "SIGKILL" in status.text
    with pytest.raises(FormError, match="before its first checkpoint"):
        app.resume_training()
    (app.active.run_dir / "checkpoint.pt").touch()
    app.resume_training()
    wait_until(lambda: len(launcher.configs) == 2)
    assert launcher.configs[1].resume and launcher.configs[1].run_dir == app.active.run_dir


def test_a_new_run_stops_the_trainer_and_starts_in_a_fresh_directory(
    oracle_app: tuple[App, FakeLauncher],
) -> None:
    app, launcher = oracle_app
    old = app.active
    config = new_run_config(old.config, "reach-v3", "pebble", 20, 0.05, 1e-5)
    app.start_new_run(config)
    wait_until(lambda: app.active is not old and len(launcher.configs) == 2)
    assert launcher.trainers[0].stopped and launcher.configs[1] == config
    assert app.active.run_dir == old.run_dir.parent / "reach-v3-pebble-s0"
    old_run = old.store.get_run(old.run_id)
    assert old_run is not None and old_run.status == "paused"  # `--resume` continues it later


def test_a_new_run_that_cannot_start_says_why(oracle_app: tuple[App, FakeLauncher], tmp_path: Path) -> None:
    app, _ = oracle_app
    (tmp_path / "taken").write_text("a file where the run directory should go")
    config = dataclasses.replace(app.active.config, run_dir=tmp_path / "taken" / "run")
    old = app.active
    with pytest.raises(FormError, match="cannot make --run-dir"):  # before the current run is stopped
        app.start_new_run(config)
    assert app.active is old and app.trainer_status().alive


def test_a_new_run_trained_elsewhere_is_refused_before_the_current_one_stops(
    oracle_app: tuple[App, FakeLauncher], tmp_path: Path
) -> None:
    app, launcher = oracle_app
    assert launcher.locks[0] is not None and launcher.locks[0].held  # the app's, handed to its trainer
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    refused = pytest.raises(FormError, match=f"being trained by process {os.getpid()}")
    with RunLock(elsewhere), refused:  # held through another open file: as another process would
        app.start_new_run(dataclasses.replace(app.active.config, run_dir=elsewhere))
    assert not launcher.trainers[0].stopped and len(launcher.configs) == 1


def test_the_progress_tab_says_what_the_labels_did_once_the_run_ends(
    tmp_path: Path, segments: list[Segment]
) -> None:
    make_run(tmp_path / "run", segments, queries=2)
    with Store.open(tmp_path / "run") as store:
        snapshot = SnapshotReader(store, "run").read()
    assert outcome_text(snapshot, labelled=3) == ""  # still training: the curves speak
    success = Curve(np.array([2500.0, 5000, 7500, 10_000]), np.array([0.0, 0.8, 0.9, 1.0]))
    ended = dataclasses.replace(
        snapshot, status="finished", env_step=10_000, total_steps=10_000, labels_used=40, success=success
    )
    text = outcome_text(ended, labelled=3)
    assert "The run has finished at environment step 10,000 of 10,000, with 40 labels in all (3 from" in text
    assert "last 3 evaluations the robot succeeded in 80%, 90%, 100% of its episodes (mean 90%)" in text
    assert "at the first, 0%" in text
    paused = outcome_text(dataclasses.replace(ended, status="paused", success=Curve.of([])), labelled=0)
    assert "The operator has paused the run" in paused and "No evaluation has run yet" in paused
    spent = outcome_text(dataclasses.replace(snapshot, labels_used=40, budget=40), labelled=0)
    assert spent.startswith("### What your labels did\n\nThe run got the last label of its budget at")
    assert "with 40 labels in all." in spent
