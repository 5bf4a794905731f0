import numpy as np
import pytest

from rune.envs import MetaWorldEnv, UnknownTaskError, check_task


@pytest.mark.parametrize("task", ["door-close-v3", "window-close-v3", "reach-v3", "drawer-open-v3"])
def test_env_steps_with_float32_observations_and_true_reward(task: str) -> None:
    with MetaWorldEnv(task, seed=0) as env:
        obs = env.reset()
        assert obs.dtype == np.float32 and obs.shape == (env.obs_dim,) == (39,)
        step = env.step(np.zeros(env.act_dim, np.float32))
        assert step.obs.dtype == np.float32
        assert isinstance(step.reward, float) and isinstance(step.success, bool)
        assert env.physics_state().shape == (env.physics_dim,)


def test_unknown_task_names_the_closest_valid_ones() -> None:
    with pytest.raises(UnknownTaskError, match="door-close-v3"):
        check_task("door-clsoe-v3")


def test_same_seed_same_episodes() -> None:
    def rollout(seed: int) -> np.ndarray:
        with MetaWorldEnv("door-close-v3", seed=seed) as env:
            rng = np.random.default_rng(0)
            obs = [env.reset()]
            obs += [env.step(rng.uniform(-1, 1, 4)).obs for _ in range(20)]
            return np.stack(obs)

    np.testing.assert_array_equal(rollout(3), rollout(3))
    assert not np.array_equal(rollout(3), rollout(4))


def test_episode_truncates_at_the_time_limit() -> None:
    with MetaWorldEnv("reach-v3", seed=0, max_episode_steps=30) as env:
        env.reset()
        flags = [env.step(np.zeros(4)).truncated for _ in range(30)]
        assert flags == [False] * 29 + [True]


def test_stored_steps_restore_in_a_fresh_env_with_identical_observation() -> None:
    rng = np.random.default_rng(1)
    with MetaWorldEnv("door-close-v3", seed=0) as env:
        env.reset()
        obs = env.reset()  # a second episode: the task state must carry its new goal variation
        observations, states = [], []
        task_state = env.task_state
        for _ in range(60):
            states.append(env.physics_state())
            observations.append(obs)
            obs = env.step(rng.uniform(-1, 1, 4)).obs
    assert task_state is not None
    with MetaWorldEnv("door-close-v3", seed=123) as fresh:
        fresh.reset()
        for t in (0, 1, 30, 59):
            previous = states[t - 1] if t else None
            restored = fresh.observation_at(task_state, states[t], previous)
            np.testing.assert_array_equal(restored, observations[t])
