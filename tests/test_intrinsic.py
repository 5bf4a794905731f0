import dataclasses

import numpy as np
import pytest
import torch

from rune.intrinsic import (
    INTRINSIC_REWARDS,
    DisagreementBonus,
    ExponentialDecay,
    ForwardCuriosityBonus,
    ForwardDynamics,
    IntrinsicReward,
    RunningMeanStd,
    StateEntropyReward,
    knn_distance,
    make_intrinsic,
    with_bonus,
)
from rune.sac import Batch

CPU = torch.device("cpu")
OBS_DIM, ACT_DIM = 6, 2
SMALL = {"hidden": 32, "n_hidden_layers": 2}
"""Options that make the dynamics models fast to train in a test."""


def _batch(seed: int, size: int = 64) -> Batch:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(size, OBS_DIM, generator=g)
    act = torch.rand(size, ACT_DIM, generator=g) * 2 - 1
    # Smooth dynamics a small network learns quickly.
    next_obs = obs + 0.1 * torch.tanh(obs[:, :ACT_DIM].repeat(1, OBS_DIM // ACT_DIM) + act.repeat(1, 3))
    return Batch(
        obs=obs,
        act=act,
        next_obs=next_obs,
        ext_reward=torch.randn(size, generator=g),
        int_reward=torch.rand(size, generator=g),
        not_done=torch.ones(size),
    )


def _make(name: str, seed: int = 0, **options: object) -> IntrinsicReward:
    if name == "statent":
        options.setdefault("reference", lambda: _batch(99, size=512).obs)
    return make_intrinsic(name, OBS_DIM, ACT_DIM, CPU, torch.Generator().manual_seed(seed), **options)


def _naive_knn(x: np.ndarray, reference: np.ndarray, k: int, exclude_self: bool) -> np.ndarray:
    out = np.empty(len(x))
    for i, point in enumerate(x):
        dist = sorted(float(np.sqrt(((point - other) ** 2).sum())) for other in reference)
        out[i] = dist[k] if exclude_self else dist[k - 1]
    return out


def _naive_members(dynamics: ForwardDynamics, obs: torch.Tensor, act: torch.Tensor) -> list[np.ndarray]:
    """Each member's prediction by a plain numpy loop over its layers."""
    net = dynamics.net
    x0 = torch.cat([obs, act], -1).numpy().astype(np.float64)
    predictions = []
    for member in range(net.n):
        x = x0
        for layer, (weight, bias) in enumerate(zip(net.weights, net.biases, strict=True)):
            x = x @ weight[member].detach().numpy() + bias[member, 0].detach().numpy()
            if layer < len(net.weights) - 1:
                x = np.where(x > 0, x, 0.01 * x)
        predictions.append(obs.numpy() + x)
    return predictions


def test_registry_builds_every_bonus_and_rejects_unknown_names() -> None:
    batch = _batch(0)
    for name in INTRINSIC_REWARDS:
        bonus = _make(name).bonus(batch)
        assert bonus.shape == (64,) and not bonus.requires_grad
    with pytest.raises(ValueError, match="disagreement"):
        _make("disagreemnt")
    with pytest.raises(TypeError):
        _make("statent", beta=3)


def test_rune_passes_the_buffer_bonus_through_and_none_is_zero() -> None:
    batch = _batch(0)
    torch.testing.assert_close(with_bonus(batch, _make("rune")).int_reward, batch.int_reward)
    assert torch.count_nonzero(with_bonus(batch, _make("none")).int_reward) == 0
    assert _make("rune").observe(batch) == {}


@pytest.mark.parametrize("exclude_self", [True, False])
def test_knn_distance_matches_a_loop_over_points(exclude_self: bool) -> None:
    g = torch.Generator().manual_seed(0)
    reference = torch.randn(40, 3, generator=g, dtype=torch.float64)
    x = reference[:15] if exclude_self else torch.randn(15, 3, generator=g, dtype=torch.float64)
    expected = _naive_knn(x.numpy(), reference.numpy(), 5, exclude_self)
    for chunk_size in (7, 4096):  # a chunked reference must give the same answer
        got = knn_distance(x, reference, k=5, exclude_self=exclude_self, chunk_size=chunk_size)
        np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)


def test_knn_distance_in_float32_matches_exact_float64_with_duplicate_states() -> None:
    g = torch.Generator().manual_seed(1)
    reference = torch.randn(600, 39, generator=g) * 2
    reference[300:310] = reference[:10]  # repeated states, as a reset's first observation is
    x = reference[:64]
    exact = torch.cdist(x.double(), reference.double(), compute_mode="donot_use_mm_for_euclid_dist")
    expected = exact.topk(6, dim=1, largest=False).values[:, 5]
    got = knn_distance(x, reference, k=5, exclude_self=True, chunk_size=256)
    np.testing.assert_allclose(got.double().numpy(), expected.numpy(), rtol=1e-4, atol=5e-3)


def test_knn_distance_needs_enough_neighbours() -> None:
    with pytest.raises(ValueError, match="k=5"):
        knn_distance(torch.zeros(5, 2), torch.zeros(5, 2), k=5, exclude_self=True)


@pytest.mark.parametrize(("k", "state"), [(5, "obs"), (10, "next_obs")])
def test_statent_is_the_knn_distance_to_a_fresh_buffer_sample_over_its_running_std(
    k: int, state: str
) -> None:
    draws = iter(range(100, 103))
    samples: list[torch.Tensor] = []

    def reference() -> torch.Tensor:  # a new random sample of "the buffer" at every call
        samples.append(_batch(next(draws), size=512).obs)
        return samples[-1]

    statent = _make("statent", k=k, state=state, reference=reference)
    seen: list[np.ndarray] = []
    for seed in (1, 2):
        batch = _batch(seed, size=32)
        states = getattr(batch, state).numpy()
        bonus = statent.bonus(batch).numpy()
        distance = _naive_knn(states, samples[-1].numpy(), k, exclude_self=False)
        seen.append(distance)
        np.testing.assert_allclose(bonus, distance / np.concatenate(seen).std(), rtol=1e-4)
    assert len(samples) == 2  # one reference sample per minibatch
    fixed = _batch(7, size=512).obs
    restored = _make("statent", k=k, state=state, reference=lambda: fixed)
    restored.load_state_dict(statent.state_dict())
    statent.reference = lambda: fixed  # type: ignore[attr-defined]
    batch = _batch(3, size=32)
    torch.testing.assert_close(restored.bonus(batch), statent.bonus(batch))


def test_running_mean_std_matches_numpy_over_concatenated_batches() -> None:
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 2)) for n in (1, 7, 50, 3)]
    stats = RunningMeanStd(shape=(2,))
    for i, batch in enumerate(batches):
        stats.update(torch.from_numpy(batch))
        seen = np.concatenate(batches[: i + 1])
        np.testing.assert_allclose(stats.mean.numpy(), seen.mean(0), rtol=1e-12)
        np.testing.assert_allclose(stats.var.numpy(), seen.var(0), rtol=1e-12)
    assert stats.count == 61


def test_state_entropy_reward_divides_by_the_std_of_all_distances_so_far() -> None:
    g = torch.Generator().manual_seed(0)
    reference = torch.randn(300, 4, generator=g, dtype=torch.float64)
    reward = StateEntropyReward(k=5, chunk_size=64)
    seen = []
    for batch in (reference[:20], reference[100:150]):
        distance = _naive_knn(batch.numpy(), reference.numpy(), 5, exclude_self=True)
        seen.append(distance)
        expected = distance / np.concatenate(seen).std()
        np.testing.assert_allclose(reward(batch, reference).numpy(), expected, rtol=1e-10)
    resumed = StateEntropyReward(k=5)
    resumed.load_state_dict(reward.state_dict())
    torch.testing.assert_close(resumed(reference[:9], reference), reward(reference[:9], reference))


def test_state_entropy_over_some_entries_ignores_the_others() -> None:
    g = torch.Generator().manual_seed(1)
    reference = torch.randn(200, 6, generator=g, dtype=torch.float64)
    noisy = reference.clone()
    noisy[:, [0, 2, 5]] += 10 * torch.randn(200, 3, generator=g, dtype=torch.float64)
    some = StateEntropyReward(k=5, dims=(1, 3, 4))(noisy[:30], noisy)
    alone = StateEntropyReward(k=5)(reference[:30, [1, 3, 4]], reference[:, [1, 3, 4]])
    torch.testing.assert_close(some, alone)
    everything = StateEntropyReward(k=5)(noisy[:30], noisy)
    assert not torch.allclose(some, everything)


def test_disagreement_is_the_variance_across_members() -> None:
    batch = _batch(2, size=16)
    bonus = DisagreementBonus(OBS_DIM, ACT_DIM, CPU, torch.Generator().manual_seed(0), n_models=3, **SMALL)
    members = np.stack(_naive_members(bonus.dynamics, batch.obs, batch.act))
    expected = members.var(axis=0).mean(axis=-1)
    np.testing.assert_allclose(bonus.bonus(batch).numpy(), expected, rtol=1e-4, atol=1e-9)


def test_icm_is_the_forward_model_error() -> None:
    batch = _batch(3, size=16)
    bonus = ForwardCuriosityBonus(OBS_DIM, ACT_DIM, CPU, torch.Generator().manual_seed(0), **SMALL)
    (prediction,) = _naive_members(bonus.dynamics, batch.obs, batch.act)
    expected = np.linalg.norm(prediction - batch.next_obs.numpy(), axis=-1)
    np.testing.assert_allclose(bonus.bonus(batch).numpy(), expected, rtol=1e-4)


@pytest.mark.parametrize("name", ["disagreement", "icm"])
def test_observe_lowers_the_dynamics_loss_on_a_fixed_batch(name: str) -> None:
    bonus, batch = _make(name, **SMALL), _batch(4)
    first = bonus.observe(batch)["dynamics_loss"]
    for _ in range(40):
        last = bonus.observe(batch)["dynamics_loss"]
    assert last < 0.5 * first


@pytest.mark.parametrize("name", ["disagreement", "icm"])
def test_dynamics_bonuses_are_deterministic_and_resume_from_a_state_dict(name: str) -> None:
    def run(bonus: IntrinsicReward, steps: range) -> torch.Tensor:
        for step in steps:
            bonus.observe(_batch(step))
        return bonus.bonus(_batch(99))

    reference = run(_make(name, **SMALL), range(3))
    torch.testing.assert_close(run(_make(name, **SMALL), range(3)), reference)
    assert not torch.equal(run(_make(name, 1, **SMALL), range(3)), reference)
    original, resumed = _make(name, **SMALL), _make(name, 5, **SMALL)
    run(original, range(1))
    resumed.load_state_dict(original.state_dict())
    torch.testing.assert_close(run(resumed, range(1, 3)), reference)


def test_exponential_decay_counts_steps_from_zero() -> None:
    schedule = ExponentialDecay(beta0=0.05, rho=1e-3)
    assert schedule(0) == 0.05
    for t in (1, 10, 12345):
        assert schedule(t) == pytest.approx(0.05 * (1 - 1e-3) ** t, rel=1e-12)
    assert ExponentialDecay(0.01, rho=0.0)(10**6) == 0.01
    with pytest.raises(ValueError, match="rho"):
        ExponentialDecay(0.05, rho=1.0)
    assert dataclasses.is_dataclass(schedule)
