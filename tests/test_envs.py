import signal

import numpy as np
import pytest
import torch

from rune.collect import EVAL_EPISODE, evaluate
from rune.envs import GOALS, Goals, MetaWorldEnv, UnknownTaskError, check_task, task_names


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


@pytest.mark.parametrize("goals", GOALS)
def test_same_seed_same_episodes(goals: Goals) -> None:
    def rollout(seed: int) -> np.ndarray:
        with MetaWorldEnv("door-close-v3", seed=seed, goals=goals) as env:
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


@pytest.mark.parametrize("goals", GOALS)
def test_stored_steps_restore_in_a_fresh_env_with_identical_observation(goals: Goals) -> None:
    rng = np.random.default_rng(1)
    with MetaWorldEnv("door-close-v3", seed=0, goals=goals) as env:
        env.reset()
        obs = env.reset()  # a second episode: the task state must carry its new goal variation
        observations, states = [], []
        task_state = env.task_state
        for _ in range(60):
            states.append(env.physics_state())
            observations.append(obs)
            obs = env.step(rng.uniform(-1, 1, 4)).obs
    assert task_state is not None
    with MetaWorldEnv("door-close-v3", seed=123, goals=goals) as fresh:
        fresh.reset()
        for t in (0, 1, 30, 59):
            previous = states[t - 1] if t else None
            restored = fresh.observation_at(task_state, states[t], previous)
            np.testing.assert_array_equal(restored, observations[t])


def test_paper_goals_hide_the_goal_and_draw_a_fresh_placement_every_reset() -> None:
    with MetaWorldEnv("door-close-v3", seed=0, goals="paper") as env:
        targets = []
        for _ in range(5):
            obs = env.reset()
            np.testing.assert_array_equal(obs[-3:], 0.0)
            assert env.task_state is not None and env.task_state.task_index == -1
            targets.append(env.task_state.target_pos)
            np.testing.assert_array_equal(env.step(np.zeros(4)).obs[-3:], 0.0)
    assert len({tuple(t) for t in targets}) == 5


def test_mt1_goals_show_the_goal_and_draw_among_fifty_variations() -> None:
    with MetaWorldEnv("door-close-v3", seed=0, goals="mt1") as env:
        obs = env.reset()
        assert env.task_state is not None and 0 <= env.task_state.task_index < 50
        np.testing.assert_allclose(obs[-3:], env.task_state.target_pos, rtol=1e-6)
        assert np.abs(obs[-3:]).sum() > 0


def test_unknown_goals_protocol_is_refused() -> None:
    with pytest.raises(ValueError, match="paper"):
        MetaWorldEnv("door-close-v3", seed=0, goals="random")  # type: ignore[arg-type]


class _SwayingPolicy:
    """A deterministic stand-in policy: its action follows the observation."""

    device = torch.device("cpu")

    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        return torch.tanh(obs[:4] * 3.0)


def test_evaluate_can_record_its_first_episode_exactly_without_changing_the_results() -> None:
    with (
        MetaWorldEnv("reach-v3", seed=3, max_episode_steps=40) as a,
        MetaWorldEnv("reach-v3", seed=3, max_episode_steps=40) as b,
    ):
        plain = evaluate(_SwayingPolicy(), a, episodes=2)
        recorded = evaluate(_SwayingPolicy(), b, episodes=2, record_first=True)
        assert plain.first_episode is None
        assert (plain.success_rate, plain.mean_return) == (recorded.success_rate, recorded.mean_return)
        episode = recorded.first_episode
        assert episode is not None and episode.length == 40 and episode.episode == EVAL_EPISODE
        # Its physics states replay the episode: each step's stored observation comes back.
        for t in (0, 17, 39):
            previous = episode.physics[t - 1] if t else None
            observed = b.observation_at(episode.task_state, episode.physics[t], previous)
            np.testing.assert_allclose(observed, episode.obs[t], atol=1e-5)


class _ResetTookTooLong(Exception):
    pass


def _too_long(*_: object) -> None:
    raise _ResetTookTooLong


RESET_CPU_SECONDS = 2.0
"""CPU time one reset may take here (about 5 ms is usual): beyond it, the reset is taken to hang."""


STALE_FIRST_OBSERVATION = [
    "dial-turn-v3", "door-lock-v3", "drawer-open-v3", "faucet-open-v3", "lever-pull-v3",
    "window-close-v3", "window-open-v3",
]  # fmt: skip
"""Tasks that move a body after the hand's reset steps, so MetaWorld's own first observation is stale."""

MT1_TASKS = [*STALE_FIRST_OBSERVATION, "door-close-v3", "reach-v3", "box-close-v3"]
"""Under `mt1` a reset only sets one of 50 placements drawn by MetaWorld's own loop when the
environment is made (1-2 s a task), the same code for every task: these cover the stale first
observations, the default task, and the task whose `paper` redraws hung most often."""


@pytest.mark.parametrize(
    ("task", "goals"),
    [*((task, "paper") for task in task_names()), *((task, "mt1") for task in MT1_TASKS)],
)
def test_every_task_resets_in_bounded_time_and_replays(task: str, goals: Goals) -> None:
    # A reset that hangs is a CPU-bound loop (a task redrawing a placement that never changes), so
    # a CPU-time alarm ends it; SIGALRM is left to pytest-timeout.
    # Under `paper` every reset draws a new placement: 24 of them; under `mt1` a reset sets one of
    # the 50 placements MT1 drew when the environment was made.
    previous = signal.signal(signal.SIGPROF, _too_long)
    resets = 24 if goals == "paper" else 3
    try:
        with MetaWorldEnv(task, seed=0, goals=goals) as env:
            for i in range(resets):
                signal.setitimer(signal.ITIMER_PROF, RESET_CPU_SECONDS)
                try:
                    obs = env.reset()
                except _ResetTookTooLong:
                    pytest.fail(f"{task} ({goals}): reset {i + 1} did not return")
                finally:
                    signal.setitimer(signal.ITIMER_PROF, 0)
            _check_replay(env, obs, np.random.default_rng(0))
    finally:
        signal.signal(signal.SIGPROF, previous)


def _check_replay(env: MetaWorldEnv, obs: np.ndarray, rng: np.random.Generator) -> None:
    """Steps restore to their observations after the environment has moved on to another episode."""
    task_state = env.task_state
    assert task_state is not None
    states, observations = [], []
    for _ in range(5):
        states.append(env.physics_state())
        observations.append(obs)
        obs = env.step(rng.uniform(-1, 1, env.act_dim)).obs
    env.reset()
    for t in (0, 1, 4):
        restored = env.observation_at(task_state, states[t], states[t - 1] if t else None)
        np.testing.assert_array_equal(restored, observations[t])
