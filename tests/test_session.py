"""The labelling session without a browser or a viser server: leases, undo, idle time, faults.

Every test runs sessions on a real SQLite store in tmp_path, with queries seeded as the trainer
writes them (`store_writer.seed_queries`), clips from a dictionary and a clock the test moves.
"""

from __future__ import annotations

import logging
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from store_writer import seed_queries

from app.messages import ProblemLog
from app.runs import ActiveRun
from app.session import REPEAT_GUARD_SECONDS, LabellingSession, Screen, Update
from app.stats import RunSnapshot, next_pairs_text
from rune.config import TeacherConfig, TrainConfig
from rune.schedule import Schedule
from rune.store import Store, store_path

LEASE = 300.0
LOOK = REPEAT_GUARD_SECONDS + 0.75
"""Seconds a person looks at a pair before choosing."""


class Clock:
    """A monotonic clock that moves only when the test says so."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


class Clips:
    """A clip source whose clips are there (or not) as the test decides."""

    def __init__(self, ready: bool = True) -> None:
        self.ready = ready
        self.broken: str | None = None
        self.stalled: str | None = None
        self.failed: dict[int, str] = {}
        self.wakes = 0

    def clip(self, query_id: int) -> bytes | None:
        return f"clip {query_id}".encode() if self.ready else None

    def failure(self, query_id: int) -> str | None:
        return self.failed.get(query_id) or self.broken

    def wake(self) -> None:
        self.wakes += 1


def open_run(run_dir: Path, queries: int, teacher: str = "human", busy_timeout: float = 10.0) -> ActiveRun:
    """A run whose store holds `queries` pending pairs of feedback session 0."""
    store = Store.open(run_dir, busy_timeout=busy_timeout)
    store.create_run(run_dir.name, {})
    if queries:
        seed_queries(store, run_dir.name, queries, np.random.default_rng(0))
    return ActiveRun(TrainConfig(run_dir=run_dir, teacher=TeacherConfig(teacher)), store)


def waiting(run: ActiveRun, count: int = 1) -> RunSnapshot:
    """The monitor's snapshot of `run` with `count` pairs of session 0 unanswered."""
    return RunSnapshot(
        run.run_id, exists=True, status="running", phase="waiting", session=0, session_waiting=count
    )


@pytest.fixture
def run(tmp_path: Path) -> Iterator[ActiveRun]:
    run = open_run(tmp_path / "run", queries=3)
    yield run
    run.store.close()


def session(
    run: ActiveRun, holder: str, clock: Clock, clips: Clips | None = None, lease: float = LEASE
) -> LabellingSession:
    return LabellingSession(lambda: run, holder, lease, clips or Clips(), clock=clock)


def shown(update: Update | None) -> Screen:
    assert update is not None and update.screen is not None
    return update.screen


def held(update: Update | None) -> int:
    query = shown(update).query
    assert query is not None
    return query.id


def test_two_sessions_never_hold_one_pair(run: ActiveRun) -> None:
    clock = Clock()
    tabs = [session(run, f"tab-{i}", clock) for i in range(4)]
    pairs = [held(tab.start(name)) for tab, name in zip(tabs[:3], "abc", strict=True)]
    assert sorted(pairs) == [1, 2, 3]
    assert [run.store.get_query(i).status for i in pairs] == ["leased"] * 3
    last = shown(tabs[3].start("d"))  # nothing left for the fourth
    assert last.query is None and not last.answerable
    assert last.notice == "Waiting for the trainer to start the run…"  # no snapshot yet
    clock.advance(LOOK)
    assert shown(tabs[0].choose("left")).query is None  # answered; the other two are still out
    assert shown(tabs[3].tick(waiting(run, 2))).query is None


def test_a_choice_is_stored_with_the_holders_name(run: ActiveRun) -> None:
    clock = Clock()
    tab = session(run, "tab-1", clock)
    assert tab.start(" \u202e ") == Update(note="**Type your name first:** it is recorded with every label.")
    update = tab.start("  Ada \n Lovelace ")
    assert update is not None and update.started and tab.annotator == "Ada Lovelace"
    first = shown(update)
    assert first.query is not None and first.clip == f"clip {first.query.id}".encode()
    assert first.notice is None and first.answerable and not first.away
    assert tab.start("Ada") is None  # already labelling
    clock.advance(REPEAT_GUARD_SECONDS / 2)
    assert tab.choose("right") is None  # a double click on a pair that has just appeared
    clock.advance(LOOK)
    update = tab.choose("left")
    assert update is not None and update.note is not None
    assert update.note.startswith("Saved: *left is better*. The reward models' disagreement")
    assert held(update) != first.query.id and tab.labelled == 1
    [answered] = run.store.labelled_queries(run.run_id)
    label = answered.label
    assert (answered.query.id, label.choice, label.annotator, label.source) == (
        first.query.id,
        "left",
        "Ada Lovelace",
        "human",
    )
    assert label.seconds == pytest.approx(REPEAT_GUARD_SECONDS / 2 + LOOK)
    assert run.store.undo_last("tab-2") is None  # the label is the holder's, and no one else's
    undone = run.store.undo_last("tab-1")
    assert undone is not None and undone.id == first.query.id


def test_an_answer_for_a_pair_the_tab_no_longer_holds_is_refused(tmp_path: Path) -> None:
    run = open_run(tmp_path / "run", queries=1)
    clock, lease = Clock(), 0.5
    ada, bob = session(run, "tab-ada", clock, lease=lease), session(run, "tab-bob", clock, lease=lease)
    pair = held(ada.start("ada"))
    time.sleep(lease + 0.1)  # the store's lease runs out (the tab's clock stands still)
    assert held(bob.start("bob")) == pair  # expired: the queue hands it to someone else
    clock.advance(lease / 2)
    update = ada.choose("left")
    assert update is not None and update.note is not None
    assert update.note.startswith("**That answer was not saved:**") and "tab\\-bob" in update.note
    assert run.store.labelled_queries(run.run_id) == [] and ada.labelled == 0
    assert shown(update).query is None  # and ada gets nothing else
    assert run.store.get_query(pair).status == "leased"
    assert bob.choose("right") is not None
    assert [lq.label.annotator for lq in run.store.labelled_queries(run.run_id)] == ["bob"]
    run.store.close()


def test_an_answer_after_the_lease_expired_is_refused_and_nothing_is_stored(tmp_path: Path) -> None:
    run = open_run(tmp_path / "run", queries=1)
    clock, lease = Clock(), 0.5
    tab = session(run, "tab-1", clock, lease=lease)
    pair = held(tab.start("ada"))
    time.sleep(lease + 0.1)
    clock.advance(lease / 2)
    update = tab.choose("equal")
    assert update is not None and update.note is not None
    assert update.note.startswith("**That answer was not saved:**") and "expired" in update.note
    assert run.store.labelled_queries(run.run_id) == [] and tab.labelled == 0
    assert held(update) == pair  # claimed afresh, a new lease from this click
    run.store.close()


def test_each_saved_label_and_only_a_saved_one_tells_the_app_to_read_the_run(tmp_path: Path) -> None:
    run = open_run(tmp_path / "run", queries=2)
    clock, lease, saved = Clock(), 0.5, []
    tab = LabellingSession(
        lambda: run, "tab-1", lease, Clips(), clock=clock, on_label=lambda: saved.append(1)
    )
    held(tab.start("ada"))
    clock.advance(LOOK)
    tab.choose("left")
    assert saved == [1]  # so the next tick need not wait: what the tab says counts this label
    time.sleep(lease + 0.1)  # the second pair's lease runs out in the store
    clock.advance(lease / 2)
    update = tab.choose("right")
    assert update is not None and update.note is not None and "not saved" in update.note
    assert saved == [1] and len(run.store.labelled_queries(run.run_id)) == 1
    run.store.close()


def test_undo_gives_the_pair_back_to_the_same_tab(run: ActiveRun) -> None:
    clock = Clock()
    ada, bob = session(run, "tab-ada", clock), session(run, "tab-bob", clock)
    assert ada.undo() is None  # not labelling yet
    first = held(ada.start("ada"))
    assert ada.undo() == Update(note="Nothing to undo: this tab has given no label in this session.")
    clock.advance(LOOK)
    second = held(ada.choose("right"))
    update = ada.undo()
    assert update is not None and update.note == "Label taken back: choose again."
    assert held(update) == first and ada.labelled == 0
    assert run.store.labelled_queries(run.run_id) == []
    assert run.store.get_query(first).status == "leased"
    third = held(bob.start("bob"))  # neither the undone pair nor ada's next one
    assert third not in (first, second)
    clock.advance(LOOK)
    assert held(ada.choose("equal")) == second  # the pair ada held before the undo
    [label] = run.store.labelled_queries(run.run_id)
    assert (label.query.id, label.label.choice) == (first, "equal")
    run.store.close_session(run.run_id, 0)
    update = ada.undo()
    assert update is not None and update.note is not None
    assert update.note.startswith("**Cannot undo:**") and "final" in update.note
    assert ada.labelled == 1


def test_closing_gives_the_pair_back_and_nothing_counts_after(run: ActiveRun) -> None:
    clock = Clock()
    tab = session(run, "tab-1", clock)
    pair = held(tab.start("ada"))
    tab.close()
    assert run.store.get_query(pair).status == "pending"
    clock.advance(LOOK)
    assert tab.choose("left") is None and tab.undo() is None and tab.replay() is None
    assert tab.tick(waiting(run)) is None and tab.clip_ready(pair) is None
    assert [run.store.get_query(i).status for i in (1, 2, 3)] == ["pending"] * 3


def test_an_idle_session_gives_its_pair_back_after_the_lease_time(run: ActiveRun) -> None:
    clock = Clock()
    tab = session(run, "tab-1", clock)
    pair = held(tab.start("ada"))
    clock.advance(LEASE / 2)
    assert held(tab.replay()) == pair  # a replay counts as a click: the lease time starts again
    clock.advance(LEASE - 1)
    assert tab.tick(waiting(run)) == Update()  # not yet
    clock.advance(1)
    away = shown(tab.tick(waiting(run)))
    assert away.away and away.query is None and not away.answerable
    assert away.notice == "Nothing was chosen for 5 minutes, so your pair went back to the others."
    assert run.store.get_query(pair).status == "pending" and tab.away
    clock.advance(LEASE * 3)
    assert tab.tick(waiting(run)) == Update() and tab.clip_ready(pair) is None  # it claims nothing
    assert tab.choose("left") is None and tab.undo() is None
    assert [run.store.get_query(i).status for i in (1, 2, 3)] == ["pending"] * 3
    update = tab.resume()
    assert update is not None and update.note == "Welcome back."
    assert held(update) == pair and not shown(update).away and not tab.away
    assert tab.resume() is None  # not away


def test_a_tab_with_nothing_to_label_is_not_sent_away_until_a_pair_comes(run: ActiveRun) -> None:
    clock = Clock()
    tab = session(run, "tab-1", clock)
    tab.start("ada")
    for _ in range(3):  # every pair of the run answered: nothing is left to show
        clock.advance(LOOK)
        tab.choose("left")
    clock.advance(LEASE * 2)  # the budget is spent and the person watches the learning curves
    tab.tick(waiting(run, count=0))
    assert not tab.away
    run.store.add_queries(run.run_id, 1, [(1, 2, 1.0, 0.5, 0.0)])  # a new pair after a long idle
    away = shown(tab.tick(waiting(run)))
    assert away.away and away.notice == "Nothing was chosen for 5 minutes; new pairs are waiting."
    assert held(tab.resume()) == 4


def test_a_pair_counts_from_when_its_clip_is_on_screen(run: ActiveRun) -> None:
    clock, clips = Clock(), Clips(ready=False)
    tab = session(run, "tab-1", clock, clips)
    rendering = shown(tab.start("ada"))
    assert rendering.notice == "Rendering this pair…" and not rendering.answerable and clips.wakes == 1
    assert rendering.query is not None
    clock.advance(LOOK)
    assert tab.choose("left") is None  # nobody has seen it
    assert tab.clip_ready(rendering.query.id + 1) is None  # another pair's clip
    clips.ready = True
    ready = shown(tab.clip_ready(rendering.query.id))
    assert ready.clip is not None and ready.answerable
    assert tab.choose("left") is None  # it has only just appeared
    clips.ready, clips.failed = False, dict.fromkeys((1, 2, 3), "ValueError: bad segment")
    clock.advance(LOOK)
    failed = shown(tab.choose("left"))
    assert failed.notice == "This pair cannot be shown (ValueError: bad segment). Answer “Can't tell”."
    assert failed.answerable  # so it can be skipped
    clips.broken = "clips cannot be rendered here: no GL"
    clock.advance(LOOK)
    broken = shown(tab.choose("skip"))
    assert broken.notice == clips.broken and not broken.answerable


def test_a_store_fault_is_a_message_not_an_exception(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    run = open_run(tmp_path / "run", queries=2, busy_timeout=0.05)
    clock, problems = Clock(), ProblemLog(logging.getLogger("test-session"))
    tab = LabellingSession(lambda: run, "tab-1", LEASE, Clips(), problems, clock=clock)
    pair = held(tab.start("ada"))
    other = sqlite3.connect(store_path(run.run_dir))
    other.execute("BEGIN IMMEDIATE")  # another process holds the write lock past the busy timeout
    try:
        clock.advance(LOOK)
        update = tab.choose("left")
        assert update is not None and update.note is not None
        assert update.note.startswith("**Cannot fetch a pair:**") and "locked" in update.note
        assert shown(update).query is None
        assert tab.tick(waiting(run, 2)) is not None  # every tick's claim meets it too
        assert tab.undo() is not None
        tab_2 = LabellingSession(lambda: run, "tab-2", LEASE, Clips(), problems, clock=clock)
        assert tab_2.start("bob") is not None
        tab_2.close()
    finally:
        other.rollback()
        other.close()
    locked = [r for r in caplog.records if r.name == "test-session" and "locked" in r.getMessage()]
    assert len(locked) == 1  # printed once, however often it was met
    assert run.store.labelled_queries(run.run_id) == []
    assert held(tab.tick(waiting(run, 2))) == pair  # the lock is gone: the tab takes its pair again
    clock.advance(LOOK)
    assert tab.choose("left") is not None and len(run.store.labelled_queries(run.run_id)) == 1
    run.store.close()


def test_a_session_follows_the_active_run(tmp_path: Path) -> None:
    runs = [open_run(tmp_path / "a", 2), open_run(tmp_path / "b", 2), open_run(tmp_path / "c", 2, "oracle")]
    active, clock = [runs[0]], Clock()
    tab = LabellingSession(lambda: active[0], "tab-1", LEASE, Clips(), clock=clock)
    idle = LabellingSession(lambda: active[0], "tab-2", LEASE, Clips(), clock=clock)
    held(tab.start("ada"))
    clock.advance(LOOK)
    old = held(tab.choose("left"))
    assert tab.labelled == 1
    active[0] = runs[1]
    update = tab.tick(waiting(runs[1]))
    assert tab.run is runs[1] and tab.labelled == 0 and update is not None
    assert runs[0].store.get_query(old).status == "pending"  # its pair in the old run went back
    new = held(update)
    assert runs[1].store.get_query(new).status == "leased"
    assert idle.tick(waiting(runs[1])) == Update() and idle.run is runs[1]  # no name yet: no pair
    assert idle.current is None
    active[0] = runs[2]  # labelled by a scripted teacher: the tab holds nothing
    assert tab.tick(waiting(runs[2])) == Update() and tab.current is None
    assert runs[1].store.get_query(new).status == "pending"
    assert [runs[2].store.get_query(i).status for i in (1, 2)] == ["pending", "pending"]
    for run in runs:
        run.store.close()


def test_the_idle_text_follows_the_trainer(run: ActiveRun) -> None:
    run.store.close_session(run.run_id, 0)
    tab = session(run, "tab-1", Clock())
    tab.tick(RunSnapshot(run.run_id, exists=True, status="running", phase="learning", next_pairs="Soon."))
    assert shown(tab.start("ada")).notice == "Nothing to label right now: the trainer is learning. Soon."
    done = shown(tab.tick(RunSnapshot(run.run_id, exists=True, status="finished")))
    assert done.ended and not done.away and done.query is None and not done.answerable
    assert done.notice == "The run is finished: thank you for labelling! Here is what the labels did."


def test_each_state_without_a_pair_says_what_is_true(tmp_path: Path) -> None:
    run = open_run(tmp_path / "run", queries=0)
    schedule = Schedule(
        first_session=5000, interval=2500, steps=30_000, budget=200, session_size=50, kind="continuous",
        first_query=1000, queue_min=4, queue_max=10, spend_by=0.5,
    )  # fmt: skip
    clock = Clock()
    tab = session(run, "tab-1", clock)

    def screen(env_step: int, labels_used: int, status: str = "running", rate: float | None = 35.0) -> Screen:
        later = next_pairs_text(schedule, env_step, None, labels_used, rate)
        snapshot = RunSnapshot(
            run.run_id, exists=True, status=status, phase="learning", env_step=env_step,
            labels_used=labels_used, budget=200, schedule=schedule, next_pairs=later,
        )  # fmt: skip
        return shown(tab.tick(snapshot))

    assert shown(tab.start("ada")).notice == "Waiting for the trainer to start the run…"
    first = screen(400, 0, rate=None)
    assert first.notice == (
        "Nothing to label right now: the trainer is learning. The first pairs come once the random seed"
        " steps are done, in about 600 more environment steps."
    )
    paced = screen(8000, 105)
    assert paced.notice is not None and paced.notice.endswith(
        "the next pair comes after about 74 more environment steps (about 1 s)."
    )
    clock.advance(LEASE * 2)  # waiting for the pace is not being away
    paused = screen(8000, 105, status="paused")
    assert paused.notice == (
        "The operator has paused the training: new pairs come once it goes on. Every label you gave is saved."
    )
    failed = screen(8000, 105, status="failed")
    assert failed.notice == (
        "The trainer has stopped, so no new pairs come until the operator resumes it. Every label you"
        " gave is saved."
    )
    for each in (first, paced, paused, failed):
        assert each.query is None and not (each.answerable or each.away or each.ended)
    run.store.close()


def spent(run: ActiveRun, budget: int = 2) -> RunSnapshot:
    """The monitor's snapshot of `run` once its label budget is spent, the trainer going on."""
    return RunSnapshot(
        run.run_id, exists=True, status="running", phase="learning", labels_used=budget, budget=budget
    )


def test_a_spent_budget_is_the_end_of_labelling_never_an_idle_lease(run: ActiveRun) -> None:
    clock = Clock()
    tab = session(run, "tab-1", clock)
    pair = held(tab.start("ada"))
    clock.advance(LOOK)
    tab.choose("left")  # the next pair is on screen when the budget is spent elsewhere
    clock.advance(LEASE * 2)  # and the person, who did nothing wrong, has gone to watch the curves
    end = shown(tab.tick(spent(run)))
    assert end.ended and not end.away and not tab.away and end.query is None and not end.answerable
    assert end.notice is not None and end.notice.startswith("The run has all its 2 labels: thank you")
    assert "Nothing was chosen" not in end.notice
    assert [run.store.get_query(i).status for i in (1, 2, 3)].count("leased") == 0  # its pair went back
    assert tab.ended and tab.current is None and tab.labelled == 1
    assert tab.clip_ready(pair) is None and tab.undo() is None and tab.resume() is None
    assert tab.choose("right") is None
    assert shown(tab.tick(spent(run))).ended  # and stays so, tick after tick
    assert [run.store.get_query(i).status for i in (1, 2, 3)].count("leased") == 0


def test_a_tab_sent_away_shows_the_end_once_the_budget_is_spent(run: ActiveRun) -> None:
    clock = Clock()
    tab = session(run, "tab-1", clock)
    tab.start("ada")
    clock.advance(LEASE)
    assert shown(tab.tick(waiting(run))).away
    end = shown(tab.tick(spent(run)))
    assert end.ended and not end.away and not tab.away
    assert run.store.get_query(1).status == "pending"


def test_a_screen_shows_a_clip_or_a_notice() -> None:
    with pytest.raises(ValueError, match="either a clip or a notice"):
        Screen(None, None, None, answerable=False, away=False)
    with pytest.raises(ValueError, match="belongs to a pair"):
        Screen(None, b"clip", None, answerable=False, away=False)
    with pytest.raises(ValueError, match="no pair to show"):
        Screen(None, None, "Done.", answerable=False, away=True, ended=True)


def test_the_session_imports_no_viser() -> None:
    code = "import sys, app.session; sys.exit('viser' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
