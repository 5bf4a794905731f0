"""QPA's and SURF's techniques: crops, pseudo-labels, policy-aligned queries and hybrid replay."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from rune.buffer import BufferSpec, ReplayBuffer
from rune.config import ConfigError, TeacherConfig, TrainConfig, validate
from rune.dataset import export_dataset
from rune.feedback import FeedbackLoop
from rune.reward_model import PseudoLabels, RewardEnsemble, TemporalCrop, TrainingPairs, pseudo_label_loss
from rune.sac import SACConfig
from rune.schedule import Schedule, advice
from rune.store import Store
from rune.train import Trainer, run_training
from teachers import labeller_for


def test_crops_keep_one_window_per_segment_of_a_shared_length_inside_it() -> None:
    masks = TemporalCrop(max_cut=10).masks((3, 500), length=50, rng=np.random.default_rng(0))
    assert masks.shape == (3, 500, 2, 50) and set(np.unique(masks)) == {0.0, 1.0}
    kept = masks.sum(-1)
    assert (kept >= 40).all() and (kept <= 50).all()
    assert (kept[..., 0] == kept[..., 1]).all()  # the pair shares its length
    assert len(np.unique(kept)) == 11  # every length from 40 to 50 occurs
    # One contiguous window: its steps are consecutive.
    steps = np.arange(50)
    first = np.where(masks > 0, steps, 50).min(-1)
    last = np.where(masks > 0, steps, -1).max(-1)
    assert (last - first + 1 == kept).all()
    assert (first[..., 0] != first[..., 1]).any()  # the two segments' windows start independently
    with pytest.raises(ValueError, match="crop"):
        TemporalCrop(max_cut=50).masks((1,), length=50, rng=np.random.default_rng(0))


def test_pseudo_labels_count_only_above_the_threshold_with_the_members_own_hard_label() -> None:
    # Two members, four pairs: P[right] = sigmoid(r1 - r0).
    r0 = torch.zeros(2, 4)
    r1 = torch.tensor([[6.0, -6.0, 0.5, 2.0], [-6.0, 0.1, 6.0, 1.0]])
    trained = (torch.zeros(2, 4), torch.zeros(2, 4, requires_grad=True))
    loss, share = pseudo_label_loss((r0, r1), trained, threshold=0.99)
    # sigmoid(6) = 0.9975 and sigmoid(-6) = 0.0025 pass 0.99; 0.5, 2.0, 0.1 and 1.0 do not.
    np.testing.assert_allclose(share.numpy(), [0.5, 0.5])
    # Every masked-in pair is trained at logit 0: cross-entropy ln 2 whichever its hard label,
    # averaged over all four pairs (FixMatch's normalisation).
    np.testing.assert_allclose(loss.detach().numpy(), [np.log(2) / 2] * 2, rtol=1e-6)
    loss.sum().backward()
    grad = trained[1].grad
    assert grad is not None
    # The gradient pushes towards each member's own label, and ignores the pairs under the threshold.
    assert grad[0, 0] < 0 and grad[0, 1] > 0 and grad[1, 0] > 0 and grad[1, 2] < 0
    assert grad[0, 2] == 0 and grad[0, 3] == 0 and grad[1, 1] == 0 and grad[1, 3] == 0


def _pairs(rng: np.random.Generator, n: int, length: int = 10) -> TrainingPairs:
    obs0, obs1 = (rng.normal(size=(n, length, 3)).astype(np.float32) for _ in range(2))
    act0, act1 = (rng.normal(size=(n, length, 2)).astype(np.float32) for _ in range(2))
    # The true reward is the first observation coordinate: the label follows its sum.
    label = (obs1[..., 0].sum(-1) > obs0[..., 0].sum(-1)).astype(np.float32)
    return TrainingPairs(obs0, act0, obs1, act1, label)


def test_crops_and_pseudo_labels_train_a_reward_that_ranks_held_out_pairs() -> None:
    rng = np.random.default_rng(0)
    train, held_out, pool = _pairs(rng, 60), _pairs(rng, 300), _pairs(rng, 600)
    unlabelled = PseudoLabels(pool.obs0, pool.act0, pool.obs1, pool.act1, threshold=0.9)

    def accuracy(ensemble: RewardEnsemble) -> float:
        probs = ensemble.preference_probs(held_out.obs0, held_out.act0, held_out.obs1, held_out.act1).mean(0)
        return float(((probs > 0.5) == (held_out.label > 0.5)).mean())

    trained = {}
    for name, options in {
        "plain": {},
        "crop": {"crop": TemporalCrop(3)},
        "crop+pseudo": {"crop": TemporalCrop(3), "unlabelled": unlabelled},
    }.items():
        ensemble = RewardEnsemble(
            3, 2, n_members=2, hidden=32, n_layers=2, generator=torch.Generator().manual_seed(1)
        )
        stats = ensemble.train(
            train, epochs=60, batch_size=32, accuracy_stop=1.1, rng=np.random.default_rng(2), **options
        )
        trained[name] = accuracy(ensemble)
        assert (stats.pseudo_confident is not None) == ("pseudo" in name)
    # Each learns the reward from 60 labels (chance is 0.5); none of the additions breaks it.
    assert min(trained.values()) > 0.8, trained


def test_policy_aligned_queries_come_only_from_the_most_recent_episodes(tmp_path: Path) -> None:
    config = TrainConfig(
        task="reach-v3",
        selector="policy-aligned",
        aligned_episodes=3,
        candidate_episodes=100,
        segment_length=5,
    )
    assert config.query_episodes() == 3
    buffer = ReplayBuffer(BufferSpec(capacity=200, obs_dim=2, act_dim=1, physics_dim=1))
    rng = np.random.default_rng(0)
    for episode in range(10):  # ten episodes of 20 steps
        for step in range(20):
            buffer.add(
                rng.normal(size=2),
                rng.normal(size=1),
                rng.normal(size=2),
                0.0,
                False,
                False,
                np.zeros(1),
                episode,
                step,
            )
    starts = buffer.segment_starts(config.segment_length, config.query_episodes())
    assert set(buffer.episode[starts].tolist()) == {7, 8, 9}


def test_hybrid_replay_draws_its_share_of_each_batch_from_the_recent_transitions() -> None:
    buffer = ReplayBuffer(BufferSpec(capacity=10_000, obs_dim=1, act_dim=1, physics_dim=1))
    for t in range(10_000):
        buffer.add(np.array([t]), np.zeros(1), np.zeros(1), 0.0, False, False, np.zeros(1), t // 100, t % 100)
    rng = np.random.default_rng(0)
    recent = []
    for _ in range(50):
        batch = buffer.sample_hybrid(512, rng, torch.device("cpu"), recent=1000, share=0.5)
        recent.append(float((batch.obs[:, 0] >= 9000).float().mean()))
    # Half the batch from the last 1000 of 10000, the other half uniform (10% of it recent too).
    assert np.mean(recent) == pytest.approx(0.5 + 0.5 * 0.1, abs=0.01)
    assert min(recent) >= 0.5


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"hybrid_replay": 1.5}, "--hybrid-replay"),
        ({"hybrid_replay": 0.5, "algo": "ppo"}, "--algo sac"),
        ({"augment": "crop", "crop_steps": 50}, "--crop-steps"),
        ({"pseudo_threshold": 0.4}, "--pseudo-threshold"),
        ({"pseudo_ratio": 0}, "--pseudo-ratio"),
    ],
)
def test_bad_fewer_label_options_name_the_flag(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        validate(TrainConfig(**overrides))  # type: ignore[arg-type]


def test_an_aligned_window_longer_than_the_labelling_is_pointed_out() -> None:
    # rune serve's run: 200 labels asked from step 1000 to 35% of 30k; 30 episodes of 500 steps
    # are 15k transitions, more than the buffer holds by then.
    serve = TrainConfig(schedule="continuous", feedback=200, steps=30_000, unsup_steps=4000)
    assert Schedule.of(serve).last_ask_step() == 10_500
    (note,) = advice(dataclasses.replace(serve, selector="policy-aligned"))
    assert "hold 15000 transitions" in note and "about step 10500" in note and "whole buffer" in note
    assert advice(dataclasses.replace(serve, hybrid_replay=0.5, aligned_episodes=5)) == []
    assert advice(serve) == []  # no technique that reads the window
    # The paper's schedule: 1000 labels in sessions of 50 every 5000 steps from step 10k.
    paper = TrainConfig(selector="policy-aligned")
    assert Schedule.of(paper).last_ask_step() == paper.first_session_step() + 19 * paper.session_interval
    assert advice(paper) == []


TINY = TrainConfig(
    task="reach-v3", teacher=TeacherConfig("oracle"), feedback=20, steps=900, seed_steps=200, unsup_steps=200,
    session_interval=250, session_size=10, segment_length=10, max_episode_steps=100, eval_every=10_000,
    eval_episodes=1, checkpoint_every=10_000, ensemble_size=2, epic_samples=0, progress=False, threads=1,
    reset_updates=5, sac=SACConfig(hidden=32, batch_size=64), selector="policy-aligned", aligned_episodes=3,
    hybrid_replay=0.5, augment="crop", crop_steps=3, pseudo_labels=True, pseudo_threshold=0.9,
)  # fmt: skip
"""Every technique at once, on the paper's schedule: sessions at steps 400 and 650."""


def test_a_run_with_every_technique_keeps_pseudo_labels_out_of_the_store_and_the_export(
    tmp_path: Path, trainers: list[Trainer]
) -> None:
    run_training(dataclasses.replace(TINY, run_dir=tmp_path / "run"), labeller_for)
    feedback: FeedbackLoop = trainers[0].feedback
    pool = feedback.unlabelled()
    assert pool is not None and len(pool) == TINY.pseudo_pool * TINY.feedback  # ten per pair asked
    with Store.open(tmp_path / "run") as store:
        run_id = store.runs()[0].id
        assert store.count_labels(run_id) == TINY.feedback  # the teacher's, and only those
        assert {lq.label.source for lq in store.labelled_queries(run_id)} == {"scripted"}
        confident = store.metrics(run_id, "reward/pseudo_confident")
        assert len(confident) == 2 and all(0 <= p.value <= 1 for p in confident)
    export_dataset(tmp_path / "run", tmp_path / "labels.npz")
    with np.load(tmp_path / "labels.npz") as data:
        assert len(data["label"]) == TINY.feedback
