"""PPO's maths against naive references, learning on a tiny task, and PrefPPO through `rune train`."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import tyro

from rune.config import TrainConfig
from rune.ppo import (
    PPO,
    PPOConfig,
    clipped_surrogate_loss,
    explained_variance,
    gae,
    gaussian_entropy,
    gaussian_log_prob,
    linear_clip_range,
)
from rune.store import Store
from rune.train import run_training, train_main
from teachers import labeller_for

CPU = torch.device("cpu")
SMALL = PPOConfig(hidden=32, n_hidden_layers=2, minibatch_size=128, lr=3e-3, gamma=0.9, clip_decay=False)


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Networks this small only pay for a second thread's synchronisation (10x slower on a busy machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _naive_gae(
    rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray, terminated: np.ndarray,
    episode_end: np.ndarray, gamma: float, lam: float,
) -> np.ndarray:  # fmt: skip
    """A_t as its definition reads: sum over l of (gamma lam)^l delta_{t+l}, up to the episode's end."""
    n = len(rewards)
    advantages = np.zeros(n)
    for t in range(n):
        for k in range(t, n):
            bootstrap = 0.0 if terminated[k] else gamma * next_values[k]
            delta = rewards[k] + bootstrap - values[k]
            advantages[t] += (gamma * lam) ** (k - t) * delta
            if episode_end[k]:
                break
    return advantages


def test_gae_matches_its_definition_across_terminations_and_truncations() -> None:
    rng = np.random.default_rng(0)
    n = 40
    rewards, values, next_values = (rng.normal(size=n).astype(np.float32) for _ in range(3))
    terminated = np.zeros(n, bool)
    terminated[[7, 22]] = True
    episode_end = terminated.copy()
    episode_end[[15, 31]] = True  # time-limit truncations: bootstrapped, yet the episode ends
    advantages, targets = gae(rewards, values, next_values, terminated, episode_end, gamma=0.97, lam=0.9)
    expected = _naive_gae(rewards, values, next_values, terminated, episode_end, 0.97, 0.9)
    np.testing.assert_allclose(advantages, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(targets, expected + values, rtol=1e-5, atol=1e-5)


def test_gae_with_lambda_one_is_the_discounted_return_minus_the_value() -> None:
    rewards = np.array([1.0, 2.0, 3.0], np.float32)
    values = np.array([0.5, 0.25, 0.125], np.float32)
    next_values = np.array([0.25, 0.125, 4.0], np.float32)  # the rollout ends mid-episode: V(s_3) = 4
    flags = np.zeros(3, bool)
    advantages, targets = gae(rewards, values, next_values, flags, flags, gamma=0.5, lam=1.0)
    returns = np.array([1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 4, 2 + 0.5 * 3 + 0.25 * 4, 3 + 0.5 * 4])
    np.testing.assert_allclose(targets, returns, rtol=1e-6)
    np.testing.assert_allclose(advantages, returns - values, rtol=1e-6)


def test_clipped_surrogate_against_hand_computed_values() -> None:
    ratio = torch.tensor([0.5, 1.0, 1.5, 1.5])
    advantage = torch.tensor([1.0, -1.0, 2.0, -2.0])
    log_prob = ratio.log().requires_grad_()
    loss = clipped_surrogate_loss(log_prob, torch.zeros(4), advantage, clip_range=0.2)
    # min(r A, clip(r) A): min(0.5, 0.8) = 0.5; -1; min(3, 2.4) = 2.4; min(-3, -2.4) = -3.
    assert loss.item() == pytest.approx(-(0.5 - 1.0 + 2.4 - 3.0) / 4)
    loss.backward()
    assert log_prob.grad is not None
    # d/dlogp of -(r A)/4 = -r A / 4 where unclipped; zero where the clipped term is the minimum.
    np.testing.assert_allclose(log_prob.grad.numpy(), [-0.125, 0.25, 0.0, 0.75], atol=1e-6)


def test_gaussian_log_prob_and_entropy_match_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    mean, log_std, act = torch.randn(3, 5, 3, generator=g)
    reference = torch.distributions.Normal(mean, log_std.exp())
    torch.testing.assert_close(gaussian_log_prob(mean, log_std, act), reference.log_prob(act).sum(-1))
    torch.testing.assert_close(gaussian_entropy(log_std), reference.entropy().sum(-1))


def test_explained_variance_and_clip_schedule() -> None:
    target = torch.tensor([1.0, 2.0, 3.0])
    assert explained_variance(target, target) == 1.0
    assert explained_variance(torch.full((3,), 2.0), target) == pytest.approx(0.0)
    assert linear_clip_range(0.4, 250, 1000, decay=True) == pytest.approx(0.3)
    assert linear_clip_range(0.4, 250, 1000, decay=False) == 0.4


def _bandit_round(agent: PPO, rng: np.random.Generator, n: int = 512) -> float:
    """One rollout of a contextual bandit (reward -|a - s/2|, states i.i.d.) and one PPO update."""
    obs = torch.from_numpy(rng.uniform(-1, 1, (n + 1, 2)).astype(np.float32))
    act = agent.act(obs[:-1])
    reward = -(act.clamp(-1, 1) - 0.5 * obs[:-1]).abs().sum(-1).numpy()
    episode_end = np.arange(n) % 16 == 15
    batch = agent.rollout_batch(obs[:-1], act, obs[1:], reward, np.zeros(n, bool), episode_end)
    agent.update(batch, epochs=4, clip_range=0.2)
    agent.observe(obs[:-1])
    return float(reward.mean())


@pytest.mark.usefixtures("one_thread")
def test_ppo_learns_a_contextual_bandit() -> None:
    agent, rng = PPO(2, 2, SMALL, CPU, seed=0), np.random.default_rng(0)
    returns = [_bandit_round(agent, rng) for _ in range(30)]
    # A random policy scores about -1.3; the optimum is 0.
    assert np.mean(returns[-5:]) > np.mean(returns[:3]) + 0.5, returns


@pytest.mark.usefixtures("one_thread")
def test_same_seed_same_parameters_after_updates() -> None:
    def train(seed: int) -> list[torch.Tensor]:
        agent, rng = PPO(2, 2, SMALL, CPU, seed=seed), np.random.default_rng(0)
        for _ in range(2):
            _bandit_round(agent, rng, n=128)
        return [p.detach().clone() for p in agent.policy.parameters()]

    a, b, c = train(0), train(0), train(1)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a, c, strict=True))


def test_reset_critic_keeps_the_policy_and_checkpoints_round_trip() -> None:
    agent, rng = PPO(2, 2, SMALL, CPU, seed=0), np.random.default_rng(0)
    _bandit_round(agent, rng, n=128)
    obs = torch.rand(8, 2)
    restored = PPO(2, 2, SMALL, CPU, seed=5)
    restored.load_state_dict(agent.state_dict())
    torch.testing.assert_close(restored.act(obs), agent.act(obs))  # same weights, normaliser, noise
    value, action = agent.policy.value(obs), agent.act(obs, deterministic=True)
    agent.reset_critic()
    assert not torch.allclose(agent.policy.value(obs), value)
    torch.testing.assert_close(agent.act(obs, deterministic=True), action)


TINY_PPO = [
    "--algo", "ppo", "--method", "rune", "--task", "reach-v3", "--teacher", "oracle", "--feedback", "20",
    "--ppo.unsup-steps", "200", "--session-interval", "100", "--session-size", "5",
    "--segment-length", "10", "--max-episode-steps", "50", "--eval-every", "200", "--eval-episodes", "1",
    "--checkpoint-every", "200", "--ensemble-size", "2", "--sac.batch-size", "64", "--ppo.hidden", "32",
    "--ppo.n-hidden-layers", "2", "--ppo.rollout-steps", "100", "--ppo.minibatch-size", "50",
    "--ppo.epochs", "2", "--ppo.unsup-epochs", "2", "--no-progress", "--threads", "1",
    "--epic-samples", "100",
]  # fmt: skip
"""PrefPPO at toy scale: sessions at steps 200, 300, 400 and 500, five labels each."""


def test_prefppo_run_labels_through_the_store_and_resumes(
    rune_cli: Callable[..., Any], tmp_path: Path
) -> None:
    class Killed(Exception):
        pass

    def dies_in_session_2(config: TrainConfig, store: Store, run_id: str):  # type: ignore[no-untyped-def]
        labeller = labeller_for(config, store, run_id)

        def answer() -> None:
            if store.count_labels(run_id) >= 10:  # the first two sessions are in
                raise Killed
            labeller()  # type: ignore[misc]

        return answer

    run_dir = tmp_path / "ppo"
    config = tyro.cli(TrainConfig, args=[*TINY_PPO, "--steps", "600", "--run-dir", str(run_dir)])
    with pytest.raises(Killed):
        run_training(config, dies_in_session_2)
    torch.set_num_threads(2)  # conftest's, after the run's --threads 1
    resumed = rune_cli("train", *TINY_PPO, "--run-dir", str(run_dir), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    with Store.open(run_dir) as store:
        run = store.runs()[0]
        labelled = store.labelled_queries(run.id)
        assert run.status == "finished"
        assert [e.message for e in store.events(run.id, kind="phase")][-1] == "done"
    assert len(labelled) == 20 and len({lq.query.id for lq in labelled}) == 20
    assert sorted({lq.query.session for lq in labelled}) == [0, 1, 2, 3]
    metrics = (run_dir / "metrics.csv").read_text()
    for name in ("ppo/policy_loss", "reward/accuracy", "eval/success_rate", "reward/epic"):
        assert name in metrics
    assert "\n600,eval/success_rate," in metrics


def test_prefppo_rejects_the_sac_only_baselines_before_creating_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Tiny, so that a check that failed to reject would still end quickly.
    config = TrainConfig(
        algo="ppo", method="icm", task="reach-v3", steps=100, epic_samples=0, run_dir=tmp_path / "icm"
    )
    assert train_main(config, labeller_for) == 2
    assert "--method icm needs --algo sac" in capsys.readouterr().err
    assert not (tmp_path / "icm").exists()
