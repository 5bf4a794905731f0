"""The reward ensemble: Bradley-Terry maths, the batched forward against per-member layers, learning."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from rune.reward_model import (
    RewardEnsemble,
    TrainingPairs,
    bradley_terry_loss,
    member_permutations,
    preference_probability,
)

OBS_DIM, ACT_DIM = 6, 2


def make_ensemble(seed: int = 0, n_members: int = 3, hidden: int = 256) -> RewardEnsemble:
    generator = torch.Generator().manual_seed(seed)
    return RewardEnsemble(OBS_DIM, ACT_DIM, n_members=n_members, hidden=hidden, generator=generator)


def random_walks(n: int, horizon: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n segments of `horizon` steps: observations drift from a random start, as along a trajectory."""
    start = rng.standard_normal((n, 1, OBS_DIM))
    obs = start + 0.1 * rng.standard_normal((n, horizon, OBS_DIM)).cumsum(axis=1)
    return obs.astype(np.float32), rng.uniform(-1, 1, (n, horizon, ACT_DIM)).astype(np.float32)


def linear_reward_pairs(
    n: int, horizon: int, rng: np.random.Generator, weights: np.ndarray
) -> tuple[TrainingPairs, np.ndarray, np.ndarray]:
    """Segment pairs labelled by an oracle on reward = weights . obs; also their true returns."""
    (obs0, act0), (obs1, act1) = random_walks(n, horizon, rng), random_walks(n, horizon, rng)
    return0, return1 = (obs0 @ weights).sum(-1), (obs1 @ weights).sum(-1)
    label = (return1 > return0).astype(np.float32)
    return TrainingPairs(obs0, act0, obs1, act1, label), return0, return1


def naive_member(ensemble: RewardEnsemble, member: int) -> nn.Sequential:
    """Member `member` rebuilt from plain nn.Linear layers with its weights copied."""
    layers: list[nn.Module] = []
    for i, (w, b) in enumerate(zip(ensemble.net.weights, ensemble.net.biases, strict=True)):
        linear = nn.Linear(w.shape[1], w.shape[2])
        with torch.no_grad():
            linear.weight.copy_(w[member].T)
            linear.bias.copy_(b[member, 0])
        layers += [linear, nn.LeakyReLU()] if i < len(ensemble.net.weights) - 1 else [linear, nn.Tanh()]
    return nn.Sequential(*layers)


def test_bradley_terry_loss_matches_a_hand_computed_value() -> None:
    returns0 = torch.tensor([1.0, 0.0, 3.0])
    returns1 = torch.tensor([0.0, 2.0, 3.0])
    labels = torch.tensor([0.0, 1.0, 0.5])
    # -log(1 - sigmoid(-1)), -log(sigmoid(2)), and a tie against a soft 0.5 label: log 2.
    expected = (math.log(1 + math.exp(-1)) + math.log(1 + math.exp(-2)) + math.log(2)) / 3
    assert bradley_terry_loss(returns0, returns1, labels).item() == pytest.approx(expected, rel=1e-6)
    probs = preference_probability(returns0, returns1)
    assert probs.tolist() == pytest.approx([1 / (1 + math.e), 1 / (1 + math.exp(-2)), 0.5])


def test_bradley_terry_loss_is_per_member_for_stacked_returns() -> None:
    returns0, returns1 = torch.randn(3, 8), torch.randn(3, 8)
    labels = torch.rand(8)
    loss = bradley_terry_loss(returns0, returns1, labels)
    assert loss.shape == (3,)
    assert loss[1].item() == pytest.approx(bradley_terry_loss(returns0[1], returns1[1], labels).item())


@pytest.mark.parametrize("rows", [12, 13])  # even rows are split across CPU threads, odd are not
def test_batched_forward_matches_per_member_nn_linear_layers(rows: int) -> None:
    ensemble = make_ensemble(n_members=3, hidden=32)
    obs, act = torch.randn(rows, OBS_DIM), torch.randn(rows, ACT_DIM)
    shared = ensemble.forward(obs, act)
    x = torch.cat([obs, act], -1)
    with torch.no_grad():
        reference = torch.stack([naive_member(ensemble, m)(x).squeeze(-1) for m in range(3)])
    torch.testing.assert_close(shared, reference)
    # One batch per member, as in training.
    per_member = torch.randn(3, rows, OBS_DIM + ACT_DIM)
    with torch.no_grad():
        reference = torch.stack([naive_member(ensemble, m)(per_member[m]).squeeze(-1) for m in range(3)])
    torch.testing.assert_close(ensemble.net(per_member), reference)


def test_forward_keeps_leading_shapes() -> None:
    ensemble = make_ensemble(n_members=2, hidden=16)
    rewards = ensemble.forward(torch.randn(4, 5, OBS_DIM), torch.randn(4, 5, ACT_DIM))
    assert rewards.shape == (2, 4, 5)
    assert rewards.abs().max() < 1


def test_predict_gives_the_ensemble_mean_and_population_std_in_chunks() -> None:
    ensemble = make_ensemble(n_members=3, hidden=32)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((50, OBS_DIM), dtype=np.float32)
    act = rng.standard_normal((50, ACT_DIM), dtype=np.float32)
    mean, std = ensemble.predict(obs, act, chunk_size=7)
    with torch.no_grad():
        rewards = ensemble.forward(torch.from_numpy(obs), torch.from_numpy(act)).numpy()
    assert mean.dtype == std.dtype == np.float32
    np.testing.assert_allclose(mean, rewards.mean(0), atol=1e-6)
    np.testing.assert_allclose(std, rewards.std(0, ddof=0), atol=1e-6)


def test_preference_probs_is_bradley_terry_on_segment_sums() -> None:
    ensemble = make_ensemble(n_members=2, hidden=16)
    rng = np.random.default_rng(1)
    data, _, _ = linear_reward_pairs(9, 4, rng, np.ones(OBS_DIM, np.float32))
    probs = ensemble.preference_probs(data.obs0, data.act0, data.obs1, data.act1, chunk_size=8)
    with torch.no_grad():
        r0 = ensemble.forward(torch.from_numpy(data.obs0), torch.from_numpy(data.act0)).sum(-1)
        r1 = ensemble.forward(torch.from_numpy(data.obs1), torch.from_numpy(data.act1)).sum(-1)
    assert probs.shape == (2, 9)
    np.testing.assert_allclose(probs, torch.sigmoid(r1 - r0).numpy(), atol=1e-6)


def test_each_member_gets_its_own_permutation() -> None:
    order = member_permutations(3, 100, np.random.default_rng(0))
    assert order.shape == (3, 100)
    for row in order:
        assert sorted(row.tolist()) == list(range(100))
    assert not np.array_equal(order[0], order[1])


def test_ensemble_learns_an_oracle_ordering_of_synthetic_segments() -> None:
    rng = np.random.default_rng(0)
    weights = rng.standard_normal(OBS_DIM).astype(np.float32)
    train, _, _ = linear_reward_pairs(300, 10, rng, weights)
    held_out, return0, return1 = linear_reward_pairs(500, 10, rng, weights)
    ensemble = make_ensemble(n_members=3)
    stats = ensemble.train(train, epochs=50, rng=rng)
    probs = ensemble.preference_probs(held_out.obs0, held_out.act0, held_out.obs1, held_out.act1)
    accuracy = np.mean((probs.mean(0) > 0.5) == (return1 > return0))
    assert accuracy >= 0.9
    assert stats.n_labels == 300 and stats.epochs < 50  # stopped at 97% training accuracy
    assert np.mean(stats.accuracy) >= 0.97


def test_an_observation_only_reward_reads_no_action_and_learns_from_the_observations() -> None:
    rng = np.random.default_rng(0)
    weights = rng.standard_normal(OBS_DIM).astype(np.float32)
    train, _, _ = linear_reward_pairs(300, 10, rng, weights)
    held_out, return0, return1 = linear_reward_pairs(500, 10, rng, weights)
    ensemble = RewardEnsemble(OBS_DIM, ACT_DIM, generator=torch.Generator().manual_seed(0), actions=False)
    assert ensemble.net.weights[0].shape == (3, OBS_DIM, 256)
    ensemble.train(train, epochs=50, rng=rng)
    obs, act = held_out.obs0.reshape(-1, OBS_DIM), held_out.act0.reshape(-1, ACT_DIM)
    np.testing.assert_array_equal(ensemble.predict(obs, act)[0], ensemble.predict(obs, -act)[0])
    probs = ensemble.preference_probs(held_out.obs0, held_out.act0, held_out.obs1, held_out.act1)
    assert np.mean((probs.mean(0) > 0.5) == (return1 > return0)) >= 0.9


def test_training_stops_early_at_the_accuracy_threshold() -> None:
    rng = np.random.default_rng(0)
    data, _, _ = linear_reward_pairs(64, 5, rng, np.ones(OBS_DIM, np.float32))
    stats = make_ensemble(hidden=32).train(data, epochs=50, accuracy_stop=0.0, rng=rng)
    assert stats.epochs == 1
    assert len(stats.loss) == len(stats.accuracy) == 3


def test_equal_labels_train_towards_indifference_and_have_no_accuracy() -> None:
    rng = np.random.default_rng(0)
    data, _, _ = linear_reward_pairs(32, 5, rng, np.ones(OBS_DIM, np.float32))
    ties = TrainingPairs(data.obs0, data.act0, data.obs1, data.act1, np.full(32, 0.5, np.float32))
    ensemble = make_ensemble(hidden=32)
    stats = ensemble.train(ties, epochs=30, rng=rng)
    assert stats.epochs == 30  # NaN accuracy never triggers the early stop
    assert all(math.isnan(a) for a in stats.accuracy)
    probs = ensemble.preference_probs(ties.obs0, ties.act0, ties.obs1, ties.act1)
    assert np.abs(probs - 0.5).mean() < 0.05


def test_one_seed_gives_one_result() -> None:
    def run(seed: int) -> tuple[object, np.ndarray]:
        rng = np.random.default_rng(3)
        data, _, _ = linear_reward_pairs(40, 5, rng, np.ones(OBS_DIM, np.float32))
        ensemble = make_ensemble(seed=seed, hidden=32)
        stats = ensemble.train(data, epochs=3, batch_size=16, rng=rng)
        return stats, ensemble.predict(data.obs0[:, 0], data.act0[:, 0])[0]

    (stats_a, pred_a), (stats_b, pred_b), (_, pred_c) = run(7), run(7), run(8)
    assert stats_a == stats_b
    np.testing.assert_array_equal(pred_a, pred_b)
    assert not np.allclose(pred_a, pred_c)


def test_state_dict_round_trip_restores_weights_and_optimiser() -> None:
    rng = np.random.default_rng(0)
    data, _, _ = linear_reward_pairs(40, 5, rng, np.ones(OBS_DIM, np.float32))
    trained = make_ensemble(seed=0, hidden=32)
    trained.train(data, epochs=2, batch_size=16, rng=rng)
    state = trained.state_dict()
    restored, twin = make_ensemble(seed=1, hidden=32), make_ensemble(seed=2, hidden=32)
    restored.load_state_dict(state)
    twin.load_state_dict(state)
    probe = data.obs0[:, 0], data.act0[:, 0]
    np.testing.assert_array_equal(restored.predict(*probe)[0], trained.predict(*probe)[0])
    # Adam's moments came along: one more identical epoch keeps them identical.
    for ensemble in (trained, restored, twin):
        ensemble.train(data, epochs=1, batch_size=16, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(restored.predict(*probe)[1], trained.predict(*probe)[1])
    np.testing.assert_array_equal(twin.predict(*probe)[1], trained.predict(*probe)[1])


def test_dataset_rejects_mismatched_arrays() -> None:
    obs, act = np.zeros((4, 5, OBS_DIM), np.float32), np.zeros((4, 5, ACT_DIM), np.float32)
    with pytest.raises(ValueError, match="act1"):
        TrainingPairs(obs, act, obs, act[:, :3], np.zeros(4, np.float32))
    with pytest.raises(ValueError, match="obs0"):
        TrainingPairs(obs.astype(np.float64), act, obs, act, np.zeros(4, np.float32))
    with pytest.raises(ValueError, match="lie in"):
        TrainingPairs(obs, act, obs, act, np.full(4, 2.0, np.float32))
    empty = TrainingPairs(obs[:0], act[:0], obs[:0], act[:0], np.zeros(0, np.float32))
    with pytest.raises(ValueError, match="empty"):
        make_ensemble(hidden=8).train(empty, 1, rng=np.random.default_rng())
