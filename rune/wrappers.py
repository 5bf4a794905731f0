"""The learned reward inside any gymnasium environment, for any RL library.

    env = LearnedReward(gym.make("Meta-World/goal_hidden", env_name="door-close-v3", seed=0),
                        "reward.safetensors")

Each step's reward becomes the ensemble's mean reward for the observation the action was taken in
and the action (`r(s_t, a_t)`, as rune's own trainer relabels its buffer), plus `bonus` times the
members' standard deviation (RUNE's exploration bonus; 0 by default). The environment's own reward
stays in `info["true_reward"]`, beside `info["reward_mean"]` and `info["reward_std"]`.

Wrap the raw environment: the ensemble was trained on the observations rune's runs record, so
observation wrappers (normalisation, frame stacks) go outside this one. rune records actions in
[-1, 1] whatever the task's bounds, so an environment with other bounds (gymnasium's
InvertedPendulum, Humanoid, Pusher) goes inside `gymnasium.wrappers.RescaleAction(env, -1.0, 1.0)`
first. Under gymnasium's vector
environments each copy wraps its own environment, for example
`gym.make_vec(..., wrappers=[lambda env: LearnedReward(env, "reward.safetensors")])`, or
`SyncVectorEnv` / `AsyncVectorEnv` over functions that build wrapped environments; an episode that
a vector environment resets starts from its reset observation like any other.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch

from rune.offline import RewardFileInfo, read_reward


class SizeMismatchError(ValueError):
    """An environment whose observations or actions the reward file's ensemble cannot take."""


class LearnedReward(gym.Wrapper[Any, Any, Any, Any]):
    """Replaces the environment's reward with a reward file's learned reward.

    Args:
        env: A gymnasium environment with flat `Box` observations and actions of the sizes the
            reward file was trained on.
        reward_file: A file written by `rune fit-reward` or `rune export --reward` (or an older
            `.pt` of `rune fit-reward`).
        bonus: Weight of the ensemble's standard deviation added to its mean.
        device: Where the ensemble runs (the CPU by default).

    Raises:
        SizeMismatchError: The environment's observation or action size differs from the file's.
        rune.weights.WeightsFileError: The file cannot be read as a reward file.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        reward_file: str | Path,
        bonus: float = 0.0,
        device: torch.device | None = None,
    ) -> None:
        super().__init__(env)
        self.ensemble, self.reward_info = read_reward(Path(reward_file), device)
        _check_sizes(env, self.reward_info, Path(reward_file))
        self.bonus = float(bonus)
        self._obs: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the environment and remember the first observation (the next reward's state)."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = np.asarray(obs, np.float32)
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the environment; the reward is the learned one for the previous observation and `action`."""
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset before step")
        obs, true_reward, terminated, truncated, info = self.env.step(action)
        mean, std = self.ensemble.predict(
            self._obs.reshape(1, -1), np.asarray(action, np.float32).reshape(1, -1)
        )
        self._obs = np.asarray(obs, np.float32)
        learned = {"reward_mean": float(mean[0]), "reward_std": float(std[0])}
        info = {**info, "true_reward": true_reward, **learned}
        return obs, float(mean[0] + self.bonus * std[0]), terminated, truncated, info


def _check_sizes(env: gym.Env[Any, Any], info: RewardFileInfo, path: Path) -> None:
    """Refuse an environment whose flat observation or action size is not the file's."""
    spaces = {"observation": env.observation_space, "action": env.action_space}
    wanted = {"observation": info.obs_dim, "action": info.act_dim}
    got = {name: space.shape if isinstance(space, gym.spaces.Box) else None for name, space in spaces.items()}
    if all(got[name] == (wanted[name],) for name in spaces):
        return
    task = f" (the labels were given on {info.task})" if info.task else ""
    found = ", ".join(
        f"{name}s {got[name] if got[name] is not None else type(spaces[name]).__name__}" for name in spaces
    )
    raise SizeMismatchError(
        f"{path} takes observations of size {info.obs_dim} and actions of size {info.act_dim}, but this "
        f"environment has {found}: wrap the environment the labels were given on{task}"
    )
