"""The continuous schedule: the pace of the budget, and tiny runs of the loop that never waits."""

from __future__ import annotations

import copy
import dataclasses
import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from rune import metrics
from rune.config import ConfigError, TeacherConfig, TrainConfig, validate
from rune.feedback import FeedbackLoop
from rune.loop import RunLoop
from rune.sac import SACConfig
from rune.schedule import Schedule
from rune.store import Store
from rune.train import Trainer, run_training
from teachers import labeller_for

PACED = Schedule(
    first_session=5000, interval=2500, steps=30_000, budget=200, session_size=50, kind="continuous",
    first_query=1000, queue_min=4, queue_max=10, spend_by=0.5,
)  # fmt: skip


def test_the_budget_opens_evenly_from_the_seed_steps_to_spend_by() -> None:
    assert PACED.allowance(999) == 0
    assert PACED.allowance(1000) == 10  # a full queue from the start
    assert PACED.allowance(8000) == 10 + 190 // 2
    assert PACED.allowance(15_000) == 200 and PACED.allowance(29_999) == 200
    steps = np.arange(0, 30_000, 7)
    allowed = np.array([PACED.allowance(int(t)) for t in steps])
    assert (np.diff(allowed) >= 0).all()


def test_step_for_is_the_first_step_that_allows_one_more_pair() -> None:
    for asked in [0, 9, 10, 11, 57, 150, 199]:
        step = PACED.step_for(asked)
        assert step is not None and PACED.allowance(step) > asked
        assert step == PACED.first_query or PACED.allowance(step - 1) <= asked
    assert PACED.step_for(200) is None


def test_to_ask_fills_the_queue_between_its_marks_within_the_pace() -> None:
    assert PACED.to_ask(env_step=500, labels_used=0, waiting=0) == 0  # still random seed steps
    assert PACED.to_ask(env_step=1000, labels_used=0, waiting=0) == 10
    assert PACED.to_ask(env_step=1000, labels_used=6, waiting=4) == 0  # the queue is above its low mark
    assert PACED.to_ask(env_step=1000, labels_used=7, waiting=3) == 0  # the pace holds the 11th back
    assert PACED.to_ask(env_step=8000, labels_used=50, waiting=3) == 7  # refilled to the high mark
    assert PACED.to_ask(env_step=20_000, labels_used=198, waiting=0) == 2  # never past the budget


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"algo": "ppo", "method": "rune"}, "--algo sac"),
        ({"queue_min": 0}, "--queue-min"),
        ({"queue_min": 12, "queue_max": 10}, "--queue-min"),
        ({"spend_by": 0.0}, "--spend-by"),
        ({"spend_by": 0.01, "steps": 50_000}, "--spend-by"),
        ({"hold_behind": -1}, "--hold-behind"),
        ({"hold_limit": -1.0}, "--hold-limit"),
        ({"ask_ahead": -1}, "--ask-ahead counts pairs"),
        ({"ask_ahead": 2, "overlap": 0.2}, "--ask-ahead holds pairs back, and --overlap"),
    ],
)
def test_bad_continuous_options_name_the_flag(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        validate(TrainConfig(schedule="continuous", **overrides))  # type: ignore[arg-type]


def test_ask_ahead_is_refused_on_the_sessions_schedule() -> None:
    with pytest.raises(ConfigError, match=r"--ask-ahead .* --schedule continuous"):
        validate(TrainConfig(schedule="sessions", ask_ahead=2))


TINY = TrainConfig(
    task="reach-v3", teacher=TeacherConfig("oracle"), schedule="continuous", feedback=30, steps=1400,
    seed_steps=200, unsup_steps=300, queue_min=2, queue_max=5, retrain_every=6, spend_by=0.6,
    segment_length=10, max_episode_steps=100, eval_every=10_000, eval_episodes=1, checkpoint_every=700,
    reward_epochs=50, ensemble_size=2, epic_samples=0, progress=False, threads=1, reset_updates=5,
    sac=SACConfig(hidden=32, batch_size=64),
)  # fmt: skip
"""Pairs from step 200, all 30 open by step 840; pre-training ends at step 500 or the first training;
six epochs per retraining (50 * 6 / 50), as a session of the paper's schedule would run ten."""


def test_a_continuous_run_never_waits_keeps_its_queue_and_learns_as_labels_arrive(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, trainers: list[Trainer]
) -> None:
    asked: list[tuple[int, int, int]] = []  # (env step, pending before, pairs asked)
    ask = FeedbackLoop.ask

    def watched_ask(self: FeedbackLoop, buffer, session, first, n=None, ahead=0):  # type: ignore[no-untyped-def]
        assert ahead == 0  # nothing is held back without --ask-ahead
        ids = ask(self, buffer, session, first, n, ahead)
        asked.append(
            (trainers[0].progress.env_step, self.store.pending_count(self.run_id) - len(ids), len(ids))
        )
        return ids

    monkeypatch.setattr(FeedbackLoop, "ask", watched_ask)
    # Holding for labels behind the pace is on, but a scripted teacher keeps the pace: it never holds.
    run_training(dataclasses.replace(TINY, run_dir=tmp_path, hold_behind=TINY.queue_min), labeller_for)

    schedule = Schedule.of(TINY)
    assert asked[0][0] == TINY.seed_steps  # the first pairs come straight after the seed steps
    for _, pending, n in asked:
        assert pending < TINY.queue_min and pending + n <= TINY.queue_max
        assert n > 0
    with Store.open(tmp_path) as store:
        run_id = store.runs()[0].id
        answered = store.answered_pairs(run_id)
        phases = [e.message for e in store.events(run_id, "phase")]
        trained_on = [int(p.value) for p in store.metrics(run_id, "reward/labels")]
        trained_at = [p.step for p in store.metrics(run_id, "reward/labels")]
        prequential = [(p.step, p.value) for p in store.metrics(run_id, metrics.REWARD_PREQUENTIAL_ACCURACY)]
        measured_on = [int(p.value) for p in store.metrics(run_id, metrics.REWARD_PREQUENTIAL_LABELS)]
        held = [p.value for p in store.metrics(run_id, metrics.HELD_SECONDS)]
        assert store.pending_count(run_id) == 0
    assert len(answered) == TINY.feedback
    assert "waiting for labels" not in phases and phases[-1] == "done"
    assert held == [0.0]  # logged at the one evaluation, the last
    assert phases.index("learning") > phases.index("pre-training")
    # Retrained every `retrain_every` labels (the scripted teacher answers at once), the last
    # labels too; each training on more labels than the one before.
    assert trained_on == sorted(set(trained_on)) and trained_on[-1] == TINY.feedback
    assert all(b - a >= TINY.retrain_every or b == TINY.feedback for a, b in itertools.pairwise(trained_on))
    assert max(trained_at) <= schedule.step_for(TINY.feedback - 1) + 100  # type: ignore[operator]
    # Every training but the first scored the model on the labels new since the one before.
    assert [step for step, _ in prequential] == trained_at[1:]
    assert measured_on == [b - a for a, b in itertools.pairwise(trained_on)]
    assert all(0 <= value <= 1 for _, value in prequential)
    trainer = trainers[0]
    p = trainer.progress
    assert p.pretrained and p.relabel_next is None and p.labels_trained == TINY.feedback
    # The relabelling passes finished: every transition carries the final model's reward.
    b = trainer.buffer
    assert (b.reward_version[: b.size] == p.sessions_trained).all()
    mean, std = trainer.ensemble.predict(b.obs[: b.size], b.act[: b.size])
    np.testing.assert_allclose(b.ext_reward[: b.size], mean, atol=1e-5)
    np.testing.assert_allclose(b.int_reward[: b.size], std, atol=1e-5)
    # And that model learnt the labels: it ranks the oracle's decisive pairs as the oracle did, as
    # on 0.77-0.93 of them on seeds 0-7 (one that learnt nothing agrees on half).
    with Store.open(tmp_path) as store:
        trainer.feedback.store = store  # the run closed its own
        data = trainer.feedback.dataset()
    assert data is not None
    probs = trainer.ensemble.preference_probs(data.obs0, data.act0, data.obs1, data.act1).mean(0)
    decisive = data.label != 0.5
    agreement = ((probs[decisive] > 0.5) == (data.label[decisive] > 0.5)).mean()
    assert agreement >= 0.7, agreement
    assert trainer.ensemble.accuracy(data) == pytest.approx(agreement)
    # The prequential accuracy is the model's before it trains on the new labels, on those alone.
    before, n = copy.deepcopy(trainer.ensemble), len(data)
    with Store.open(tmp_path) as store:
        trainer.feedback.store = store
        stats = trainer.feedback.train_reward(trained=n - 7)
        assert stats is not None and stats.prequential_labels == 7
        assert stats.prequential_accuracy == before.accuracy(data.take(np.arange(n - 7, n)))
        assert trainer.feedback.train_reward(trained=0).prequential_accuracy is None  # type: ignore[union-attr]
        assert trainer.feedback.train_reward(trained=n).prequential_accuracy is None  # type: ignore[union-attr]


def test_once_the_budget_is_spent_the_reward_is_refit_cold_and_the_buffer_relabelled(
    tmp_path: Path, trainers: list[Trainer]
) -> None:
    # No early stop, so that every training runs the epochs it was given: six warm each time, then
    # the cold refit's forty.
    config = dataclasses.replace(TINY, run_dir=tmp_path, refit_epochs=40, reward_accuracy_stop=1.01)
    run_training(config, labeller_for)
    with Store.open(tmp_path) as store:
        run_id = store.runs()[0].id
        epochs = [int(p.value) for p in store.metrics(run_id, metrics.REWARD_EPOCHS)]
        trained_on = [int(p.value) for p in store.metrics(run_id, "reward/labels")]
        phases = [e.message for e in store.events(run_id, "phase")]
    assert epochs[:-1] == [6] * (len(epochs) - 1) and epochs[-1] == 40
    assert trained_on[-1] == config.feedback and trained_on.count(config.feedback) == 1  # refit once
    shown = phases.index("training the reward model")  # the app says what holds the run that minute
    assert phases[shown - 1 : shown + 2] == ["learning", "training the reward model", "learning"]
    trainer = trainers[0]
    p, b = trainer.progress, trainer.buffer
    assert p.relabel_next is None and (b.reward_version[: b.size] == p.sessions_trained).all()
    mean, _ = trainer.ensemble.predict(b.obs[: b.size], b.act[: b.size])
    np.testing.assert_allclose(b.ext_reward[: b.size], mean, atol=1e-5)
    # The refit learnt the labels from its fresh start: it ranks the oracle's decisive pairs as
    # the oracle did (a fresh, untrained ensemble agrees on about half).
    with Store.open(tmp_path) as store:
        trainer.feedback.store = store  # the run closed its own
        data = trainer.feedback.dataset()
    assert data is not None
    assert trainer.ensemble.accuracy(data) >= 0.9, trainer.ensemble.accuracy(data)

    # Cold: what the refit ends at depends on the labels and the generator, not on the weights it
    # found. Two ensembles as far apart as a trained and an untrained one refit to the same weights.
    feedback, state = trainer.feedback, trainer.feedback.rng.bit_generator.state
    with Store.open(tmp_path) as store:
        feedback.store = store  # the run closed its own
        refits = []
        for scale in (0.0, 3.0):
            with torch.no_grad():
                for w in trainer.ensemble.net.parameters():
                    w.mul_(scale)
            feedback.rng.bit_generator.state = state
            stats = feedback.train_reward(config.feedback, refit_epochs=5)
            assert stats is not None and stats.epochs == 5
            refits.append([w.detach().clone() for w in trainer.ensemble.net.parameters()])
    for first, second in zip(*refits, strict=True):
        torch.testing.assert_close(first, second)


def test_pairs_asked_ahead_wait_for_the_pace_and_the_labels_keep_its_steps(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, trainers: list[Trainer]
) -> None:
    # The oracle answers at once, so the pace is what keeps the queue short: with --ask-ahead the
    # run holds two pairs chosen ahead, and puts each to the oracle at the step it would have
    # asked it without them, so the labels come at the same steps.
    looks: list[tuple[int, int, int, int]] = []  # (env step, labels used, pairs waiting, held back)
    top_up = RunLoop.top_up

    def watched(self: RunLoop, used: int) -> None:  # type: ignore[type-arg]
        top_up(self, used)
        store = self.store
        looks.append(
            (self.progress.env_step, used, store.pending_count(self.run_id), store.ahead_count(self.run_id))
        )

    monkeypatch.setattr(RunLoop, "top_up", watched)
    paced = dataclasses.replace(TINY, steps=900, eval_every=100)  # every label in by step 850
    run_training(dataclasses.replace(paced, run_dir=tmp_path / "ahead", ask_ahead=2), labeller_for)
    ahead_looks, looks[:] = list(looks), []
    run_training(dataclasses.replace(paced, run_dir=tmp_path / "now"), labeller_for)

    schedule = Schedule.of(paced)
    for step, used, waiting, held in ahead_looks:
        assert used + waiting <= schedule.allowance(step) and held <= 2, (step, used, waiting, held)
    assert any(held == 2 for *_, held in ahead_looks)
    assert all(held == 0 for *_, held in looks)
    ahead, _, _ = labels_at_evaluations(tmp_path / "ahead")
    now, _, _ = labels_at_evaluations(tmp_path / "now")
    assert ahead == now and ahead[-1] == (paced.steps, paced.feedback)
    with Store.open(tmp_path / "ahead") as store:
        assert store.ahead_count(store.runs()[0].id) == 0


def test_a_continuous_run_killed_midway_resumes_without_waiting_or_asking_again(tmp_path: Path) -> None:
    class Killed(Exception):
        pass

    def dies_at_half(config: TrainConfig, store: Store, run_id: str):  # type: ignore[no-untyped-def]
        labeller = labeller_for(config, store, run_id)

        def answer() -> None:
            if store.count_labels(run_id) >= TINY.feedback // 2:
                raise Killed
            labeller()  # type: ignore[misc]

        return answer

    config = dataclasses.replace(TINY, run_dir=tmp_path)
    with pytest.raises(Killed):
        run_training(config, dies_at_half)
    with Store.open(tmp_path) as store:
        run_id = store.runs()[0].id
        first = [(lq.query.id, lq.label.choice) for lq in store.labelled_queries(run_id)]
        assert TINY.feedback // 2 <= len(first) < TINY.feedback
    run_training(dataclasses.replace(config, resume=True), labeller_for)
    with Store.open(tmp_path) as store:
        labelled = [(lq.query.id, lq.label.choice) for lq in store.labelled_queries(run_id)]
        assert store.get_run(run_id).status == "finished"  # type: ignore[union-attr]
        phases = [e.message for e in store.events(run_id, "phase")]
    assert labelled[: len(first)] == first and len(labelled) == TINY.feedback
    assert len({query for query, _ in labelled}) == len(labelled)
    assert "waiting for labels" not in phases


def slow_labeller(most: int | None = None):  # type: ignore[no-untyped-def]
    """A labeller for `run_training` that answers one pair each time the loop looks (every 50 steps,
    and every poll while training holds), so slower than TINY's pace; none after `most` labels."""

    def make(config: TrainConfig, store: Store, run_id: str):  # type: ignore[no-untyped-def]
        one = labeller_for(config, store, run_id, most=1)
        assert one is not None

        def answer() -> None:
            if most is None or store.count_labels(run_id) < most:
                one()

        return answer

    return make


def labels_at_evaluations(run_dir: Path) -> tuple[list[tuple[int, int]], list[float], list[str]]:
    with Store.open(run_dir) as store:
        run_id = store.runs()[0].id
        labels = [(m.step, int(m.value)) for m in store.metrics(run_id, metrics.LABELS)]
        held = [m.value for m in store.metrics(run_id, metrics.HELD_SECONDS)]
        phases = [e.message for e in store.events(run_id, "phase")]
    return labels, held, phases


def test_with_hold_behind_a_slow_labellers_labels_keep_the_pace(tmp_path: Path) -> None:
    paced = dataclasses.replace(TINY, eval_every=100, hold_behind=3)
    schedule = Schedule.of(paced)
    run_training(dataclasses.replace(paced, run_dir=tmp_path / "held"), slow_labeller())
    run_training(dataclasses.replace(paced, run_dir=tmp_path / "free", hold_behind=0), slow_labeller())
    held, held_seconds, phases = labels_at_evaluations(tmp_path / "held")
    free, free_seconds, _ = labels_at_evaluations(tmp_path / "free")
    # Held, the labels trail the pace by at most `hold_behind` where the loop last looked (it looks
    # every 50 steps).
    for step, labels in held:
        assert schedule.behind(step - 50, labels) <= paced.hold_behind, (step, labels)
    assert dict(held)[900] >= paced.feedback - paced.hold_behind  # the pace opened them all at 840
    # Not held, the same labeller trails it far: one label per 50 steps against the pace's 25.
    assert dict(free)[900] <= paced.feedback // 2 + 5
    assert 0 < held_seconds[-1] < paced.hold_limit and not free_seconds
    assert "waiting for labels" in phases and phases[-1] == "done"


def test_a_run_holds_for_labels_no_longer_than_hold_limit(tmp_path: Path) -> None:
    # The labeller walks away after 8 labels: the run holds for its limit, then trains on to the end.
    config = dataclasses.replace(TINY, eval_every=700, hold_behind=3, hold_limit=1.5, run_dir=tmp_path)
    run_training(config, slow_labeller(most=8))
    labels, held_seconds, phases = labels_at_evaluations(tmp_path)
    assert labels[-1] == (TINY.steps, 8)
    assert config.hold_limit <= held_seconds[-1] < config.hold_limit + 0.5
    assert phases[-1] == "done"


def test_pre_training_is_the_same_run_however_fast_the_labels_come(
    tmp_path: Path, trainers: list[Trainer]
) -> None:
    # Pairs are drawn from the feedback's own random stream, so a labeller that answers at once
    # and one that answers a pair a look make one pre-training, step for step, though they ask
    # and answer different pairs at different steps.
    short = dataclasses.replace(TINY, steps=700)
    run_training(dataclasses.replace(short, run_dir=tmp_path / "instant"), labeller_for)
    run_training(dataclasses.replace(short, run_dir=tmp_path / "slow"), slow_labeller())
    instant, slow = (t.buffer for t in trainers)
    ended = short.seed_steps + short.unsup_steps
    np.testing.assert_array_equal(instant.obs[:ended], slow.obs[:ended])
    np.testing.assert_array_equal(instant.act[:ended], slow.act[:ended])
    labels = [dict(labels_at_evaluations(tmp_path / name)[0]) for name in ("instant", "slow")]
    assert labels[0][short.steps] > labels[1][short.steps]  # the two labellers did differ
    assert not np.array_equal(instant.act[ended : short.steps], slow.act[ended : short.steps])
