"""Acting in the environment: collection into the replay buffer, and deterministic evaluation."""

from __future__ import annotations

import collections
import dataclasses
from typing import Protocol

import numpy as np
import torch

from rune.buffer import ReplayBuffer
from rune.tasks import Task
from rune.types import Segment, TaskState


class Policy(Protocol):
    """What acting needs of an agent (SAC's and PPO's both are one)."""

    device: torch.device

    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """Actions for observations (B, obs_dim) or (obs_dim,)."""
        ...


@dataclasses.dataclass(frozen=True)
class EpisodeStats:
    """How a finished episode went, by the ground truth."""

    episode: int
    """Global episode id."""
    true_return: float
    """Sum of the environment's rewards."""
    success: bool
    """Whether the task's success flag was ever set (always False for a task without one)."""
    length: int
    """Steps taken."""


class Collector:
    """Steps one environment with the agent (or at random) and stores every transition."""

    def __init__(self, env: Task, buffer: ReplayBuffer, episode: int) -> None:
        self.env = env
        self.buffer = buffer
        self.episode = episode
        self.recent_returns: collections.deque[float] = collections.deque(maxlen=10)
        self._start_episode()

    def _start_episode(self) -> None:
        self.obs = self.env.reset()
        assert self.env.task_state is not None
        self.buffer.add_task_state(self.episode, self.env.task_state)
        self.step_in_episode = 0
        self.episode_return = 0.0
        self.episode_success = False

    def act(self, agent: Policy | None, rng: np.random.Generator) -> np.ndarray:
        """The next action: uniform when `agent` is None, else a sample from the policy."""
        if agent is None:
            return rng.uniform(-1.0, 1.0, self.env.act_dim).astype(np.float32)
        obs = torch.from_numpy(self.obs).to(agent.device)
        return agent.act(obs).cpu().numpy()

    def step(self, action: np.ndarray) -> EpisodeStats | None:
        """Take `action`, store the transition, and return the episode's stats if it ended."""
        physics = self.env.physics_state()
        result = self.env.step(action)
        self.buffer.add(
            self.obs,
            action,
            result.obs,
            result.reward,
            result.terminated,
            result.truncated,
            physics,
            self.episode,
            self.step_in_episode,
        )
        self.episode_return += result.reward
        self.episode_success |= result.success
        self.step_in_episode += 1
        self.obs = result.obs
        if not (result.terminated or result.truncated):
            return None
        stats = EpisodeStats(self.episode, self.episode_return, self.episode_success, self.step_in_episode)
        self.recent_returns.append(self.episode_return)
        self.episode += 1
        self._start_episode()
        return stats


@dataclasses.dataclass(frozen=True)
class EvalStats:
    """Deterministic-policy performance by the ground truth."""

    success_rate: float
    """Fraction of episodes in which the task was ever solved."""
    mean_return: float
    """Mean true return per episode."""
    first_episode: Segment | None = None
    """The first episode whole, with its physics states to re-render it (when asked for)."""
    first_success: bool = False
    """Whether the first episode solved the task."""
    first_return: float = 0.0
    """The first episode's true return."""


EVAL_EPISODE = -1
"""The `episode` of a recorded evaluation episode (training episodes count from 0)."""


def evaluate(agent: Policy, env: Task, episodes: int, record_first: bool = False) -> EvalStats:
    """Run `episodes` deterministic episodes and report success rate and mean true return.

    `record_first` keeps the first episode as a `Segment`, so that people can watch what the
    policy does now.
    """
    successes, returns = [], []
    first: Segment | None = None
    for i in range(episodes):
        obs, total, success, done = env.reset(), 0.0, False, False
        task_state, steps = env.task_state, []
        while not done:
            action = agent.act(torch.from_numpy(obs).to(agent.device), deterministic=True).cpu().numpy()
            physics = env.physics_state() if record_first and i == 0 else None
            result = env.step(action)
            if physics is not None:
                steps.append((obs, action, result.reward, physics))
            obs, total, success = result.obs, total + result.reward, success or result.success
            done = result.terminated or result.truncated
        if steps and task_state is not None:
            first = _episode_segment(steps, task_state)
        successes.append(success)
        returns.append(total)
    first_success = bool(successes[0]) if successes else False
    first_return = float(returns[0]) if returns else 0.0
    return EvalStats(float(np.mean(successes)), float(np.mean(returns)), first, first_success, first_return)


def _episode_segment(
    steps: list[tuple[np.ndarray, np.ndarray, float, np.ndarray]], task_state: TaskState
) -> Segment:
    obs, act, reward, physics = zip(*steps, strict=True)
    return Segment(
        obs=np.asarray(obs, np.float32),
        act=np.asarray(act, np.float32),
        true_reward=np.asarray(reward, np.float32),
        physics=np.asarray(physics, np.float64),
        task_state=task_state,
        episode=EVAL_EPISODE,
        start=0,
    )
