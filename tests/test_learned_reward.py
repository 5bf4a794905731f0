"""Every transition the agent learns from carries the current reward model's reward and bonus.

The trainers run in this process through `run_training`, with their buffer's `batch` (SAC) or
`update_policy` (PPO) wrapped to look at exactly what the learner is given.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from rune.buffer import ReplayBuffer
from rune.config import TeacherConfig, TrainConfig
from rune.ppo import PPOConfig
from rune.sac import SACConfig
from rune.store import Store
from rune.train import TRAINERS, Trainer, run_training
from rune.train_ppo import PPOTrainer, Rollout
from teachers import labeller_for

TINY = TrainConfig(
    task="reach-v3", teacher=TeacherConfig("oracle"), feedback=20, steps=900, seed_steps=200, unsup_steps=200,
    session_interval=250, session_size=10, segment_length=10, max_episode_steps=100, eval_every=10_000,
    eval_episodes=1, checkpoint_every=10_000, ensemble_size=2, epic_samples=0, progress=False, threads=1,
    reset_updates=5, sac=SACConfig(hidden=32, batch_size=64),
)  # fmt: skip
"""Sessions at steps 400 and 650, ten labels each; 500 SAC steps on the learned reward."""


def _predict(trainer: Trainer | PPOTrainer, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return trainer.ensemble.predict(trainer.buffer.obs[slots], trainer.buffer.act[slots])


def test_every_sac_batch_after_the_first_session_holds_the_current_reward(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[tuple[int, np.ndarray, float]] = []
    trainers: list[Trainer] = []

    def trainer_with_a_watched_buffer(*args: object) -> Trainer:
        trainer = Trainer(*args)  # type: ignore[arg-type]
        trainers.append(trainer)
        batch = trainer.buffer.batch

        def watched(idx: np.ndarray, device: torch.device, task_reward: bool = False):  # type: ignore[no-untyped-def]
            version = trainer.progress.sessions_trained
            if version > 0:
                b = trainer.buffer
                mean, std = _predict(trainer, idx)
                error = max(np.abs(mean - b.ext_reward[idx]).max(), np.abs(std - b.int_reward[idx]).max())
                seen.append((version, b.reward_version[idx].copy(), float(error)))
            return batch(idx, device, task_reward)

        trainer.buffer.batch = watched  # type: ignore[method-assign]
        return trainer

    monkeypatch.setitem(TRAINERS, "sac", trainer_with_a_watched_buffer)
    run_training(dataclasses.replace(TINY, run_dir=tmp_path / "sac"), labeller_for)

    assert len(seen) == TINY.steps - 400 + TINY.reset_updates
    assert {version for version, _, _ in seen} == {1, 2}
    for version, versions, error in seen:
        assert (versions == version).all(), (
            f"sampled slots labelled by {set(versions.tolist())}, not {version}"
        )
        assert error < 1e-5
    # The transitions collected after the last session, the newest of all, carry it too.
    trainer = trainers[0]
    newest = trainer.buffer.newest_slots(TINY.steps - 650)
    mean, std = _predict(trainer, newest)
    np.testing.assert_allclose(trainer.buffer.ext_reward[newest], mean, atol=1e-6)
    np.testing.assert_allclose(trainer.buffer.int_reward[newest], std, atol=1e-6)
    assert (trainer.buffer.reward_version[newest] == 2).all()
    assert np.abs(std).max() > 0  # a real bonus, not zeros that would match an unlabelled slot


def test_every_ppo_rollout_is_rewarded_by_the_current_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = dataclasses.replace(
        TINY, algo="ppo", steps=600, session_interval=100, feedback=15,
        session_size=5, max_episode_steps=50,
        ppo=PPOConfig(hidden=32, n_hidden_layers=2, rollout_steps=100, minibatch_size=50, epochs=1,
                      unsup_epochs=1, unsup_steps=200),
    )  # fmt: skip
    seen: list[tuple[int, np.ndarray, float]] = []

    def trainer_with_watched_updates(*args: object) -> PPOTrainer:
        trainer = PPOTrainer(*args)  # type: ignore[arg-type]
        update = trainer.update_policy

        def watched(rollout: Rollout, reward: np.ndarray, epochs: int | None = None) -> None:
            version = trainer.progress.sessions_trained
            if version > 0:
                mean, std = _predict(trainer, rollout.slots)
                beta = np.array([trainer.beta(int(t)) for t in rollout.steps], np.float32)
                error = float(np.abs(mean + beta * std - reward).max())
                seen.append((version, trainer.buffer.reward_version[rollout.slots].copy(), error))
            update(rollout, reward, epochs)

        trainer.update_policy = watched  # type: ignore[method-assign]
        return trainer

    monkeypatch.setitem(TRAINERS, "ppo", trainer_with_watched_updates)
    run_training(dataclasses.replace(config, run_dir=tmp_path / "ppo"), labeller_for)

    assert {version for version, _, _ in seen} == {1, 2, 3}
    for version, versions, error in seen:
        assert (versions == version).all() and error < 1e-5


def test_a_resumed_run_keeps_which_model_labelled_each_transition(tmp_path: Path) -> None:
    run_dir = tmp_path / "resumed"
    run_training(dataclasses.replace(TINY, run_dir=run_dir, steps=500), labeller_for)
    with Store.open(run_dir) as store:
        run_id = store.runs()[0].id
    config = dataclasses.replace(TINY, run_dir=run_dir, steps=500, resume=True)
    with Store.open(run_dir) as store:
        trainer = Trainer(config, store, run_id, None)
        trainer.load_checkpoint()
    buffer = trainer.buffer
    assert buffer.size == 500 and buffer.labelled_until == 500
    assert (buffer.reward_version[: buffer.size] == 1).all()
    assert ReplayBuffer.UNLABELLED not in buffer.reward_version[: buffer.size]
