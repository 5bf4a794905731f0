import numpy as np
import pytest

from rune.envs import MetaWorldEnv
from rune.epic import (
    Coverage,
    StateActionReward,
    canonicalise,
    coverage_from_random_policy,
    epic_distance,
    epic_distance_to_true,
    epic_from_evaluations,
    evaluate,
    evaluate_transition,
    pearson_distance,
    sample_for_epic,
)

GAMMA = 0.9
TASK = "door-close-v3"


def _transitions(seed: int, n: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 4)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    next_obs = obs + 0.1 * np.tanh(obs[:, :2] @ np.ones((2, 4)) + act @ np.ones((2, 4)))
    return obs, act, next_obs.astype(np.float32)


def reward(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    return np.sin(obs[:, 0]) + obs[:, 1] * act[:, 0] + act[:, 1] ** 2


def potential(obs: np.ndarray) -> np.ndarray:
    return 10.0 * np.cos(obs[:, 2]) + 3.0 * obs[:, 3] ** 2


def unrelated(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    weights = np.random.default_rng(42).normal(size=(6, 16))
    return np.tanh(np.concatenate([obs, act], axis=1) @ weights).sum(axis=1)


def test_canonicalisation_matches_the_definition_term_by_term() -> None:
    obs, act, next_obs = _transitions(0, n=12)
    sample = sample_for_epic(obs, act, next_obs, np.random.default_rng(0), n_mean=5)

    def shaped(s: np.ndarray, a: np.ndarray, s_next: np.ndarray) -> np.ndarray:
        return reward(s, a) + GAMMA * potential(s_next) - potential(s)

    def r(s: np.ndarray, a: np.ndarray, s_next: np.ndarray) -> float:
        return float(shaped(s[None], a[None], s_next[None])[0])

    draws = list(zip(sample.mean_act, sample.mean_next_obs, strict=True))
    offset = np.mean([r(s, a_j, s_j) for s in obs for a_j, s_j in draws])
    expected = [
        r(s, a, s_next)
        + np.mean([GAMMA * r(s_next, a_j, s_j) - r(s, a_j, s_j) for a_j, s_j in draws])
        - GAMMA * offset
        for s, a, s_next in zip(obs, act, next_obs, strict=True)
    ]
    got = canonicalise(evaluate_transition(shaped, sample, chunk_size=7), GAMMA)
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-9)


def test_epic_is_zero_for_equivalent_rewards_and_large_for_unrelated_ones() -> None:
    obs, act, next_obs = _transitions(1)

    def distance(other: StateActionReward) -> float:
        return epic_distance(reward, other, obs, act, next_obs, np.random.default_rng(0), GAMMA)

    assert distance(reward) < 1e-6
    assert distance(lambda s, a: 2.5 * reward(s, a) - 7.0) < 1e-6
    assert distance(lambda s, a: -reward(s, a)) == pytest.approx(1.0, abs=1e-6)
    assert distance(unrelated) > 0.3


def test_epic_is_zero_for_a_potential_shaped_copy_that_plain_pearson_tells_apart() -> None:
    obs, act, next_obs = _transitions(2)
    sample = sample_for_epic(obs, act, next_obs, np.random.default_rng(0), n_mean=16)

    def shaped(s: np.ndarray, a: np.ndarray, s_next: np.ndarray) -> np.ndarray:
        return reward(s, a) + GAMMA * potential(s_next) - potential(s)

    base, other = evaluate(reward, sample), evaluate_transition(shaped, sample)
    assert pearson_distance(base.value, other.value) > 0.2
    assert epic_from_evaluations(base, other, GAMMA) < 1e-6


def test_epic_is_deterministic_given_the_generator() -> None:
    obs, act, next_obs = _transitions(3)

    def run(seed: int) -> float:
        return epic_distance(reward, unrelated, obs, act, next_obs, np.random.default_rng(seed), n_mean=8)

    assert run(0) == run(0)
    assert run(0) != run(1)


def test_pearson_distance_of_a_constant_is_refused() -> None:
    with pytest.raises(ValueError, match="constant"):
        pearson_distance(np.ones(5), np.arange(5.0))


def test_trial_steps_leave_the_environment_as_it_was() -> None:
    rng = np.random.default_rng(0)
    with MetaWorldEnv(TASK, seed=0) as probed, MetaWorldEnv(TASK, seed=0) as plain:
        probed.reset()
        plain.reset()
        for _ in range(25):
            act = rng.uniform(-1, 1, 4).astype(np.float32)
            trials = np.vstack([rng.uniform(-1, 1, (2, 4)), act])
            trial_rewards = probed.rewards_of_actions(trials)
            a, b = probed.step(act), plain.step(act)
            assert trial_rewards[-1] == a.reward  # a trial step is the real step
            assert a.reward == b.reward and np.array_equal(a.obs, b.obs)
            np.testing.assert_array_equal(probed.physics_state(), plain.physics_state())


def test_random_policy_coverage_links_consecutive_states_and_is_deterministic() -> None:
    def collect() -> Coverage:
        with MetaWorldEnv(TASK, seed=0, max_episode_steps=15) as env:
            return coverage_from_random_policy(env, 30, np.random.default_rng(0), n_mean=2)

    coverage = collect()
    true, obs, next_obs = coverage.true_reward, coverage.sample.obs, coverage.sample.next_obs
    assert obs.shape == (30, 39) and true.value.shape == (30,)
    # Episodes give 14 transitions each (the last, unprobed one is dropped): 14 + 14 + 2.
    linked = np.all(next_obs[:-1] == obs[1:], axis=1)
    assert linked.sum() == 27 and not linked[13] and not linked[27]
    np.testing.assert_array_equal(true.mean_at_next_obs[:-1][linked], true.mean_at_obs[1:][linked])
    again = collect().true_reward
    np.testing.assert_array_equal(again.value, true.value)
    np.testing.assert_array_equal(again.mean_at_obs, true.mean_at_obs)

    assert epic_from_evaluations(true, true) < 1e-6
    weights = np.random.default_rng(7).normal(size=39 + 4)
    linear = epic_distance_to_true(lambda s, a: np.concatenate([s, a], axis=1) @ weights, coverage)
    assert 0.0 < linear <= 1.0
