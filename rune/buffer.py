"""A numpy ring buffer of transitions that keeps what is needed to replay and relabel every step."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from rune.sac import Batch
from rune.types import Segment, TaskState

RewardFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""Maps (obs, act) chunks to (extrinsic, intrinsic) reward arrays of the chunk's length."""


@dataclasses.dataclass(frozen=True)
class BufferSpec:
    """Shapes of what the buffer stores."""

    capacity: int
    """Transitions kept; the oldest are overwritten once full."""
    obs_dim: int
    """Observation size."""
    act_dim: int
    """Action size."""
    physics_dim: int
    """Size of the full physics state."""


class ReplayBuffer:
    """Transitions with true, learned and intrinsic rewards, physics states and episode bookkeeping.

    Storage index `i` in `[0, size)` is a slot, not an age: `relabel` and sampling work on slots,
    so they stay correct after the ring wraps. A million MetaWorld transitions take about 0.5 GB.
    """

    FIELDS = (
        "obs", "act", "next_obs", "terminated", "truncated", "true_reward",
        "ext_reward", "int_reward", "physics", "episode", "step",
    )  # fmt: skip

    def __init__(self, spec: BufferSpec) -> None:
        n = spec.capacity
        self.spec = spec
        self.obs = np.zeros((n, spec.obs_dim), np.float32)
        self.act = np.zeros((n, spec.act_dim), np.float32)
        self.next_obs = np.zeros((n, spec.obs_dim), np.float32)
        self.terminated = np.zeros(n, bool)
        self.truncated = np.zeros(n, bool)
        self.true_reward = np.zeros(n, np.float32)
        self.ext_reward = np.zeros(n, np.float32)
        self.int_reward = np.zeros(n, np.float32)
        self.physics = np.zeros((n, spec.physics_dim), np.float64)
        self.episode = np.full(n, -1, np.int64)
        self.step = np.zeros(n, np.int32)
        self.task_states: dict[int, TaskState] = {}
        self.cursor = 0
        self.size = 0
        self.total_added = 0

    def add(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        next_obs: np.ndarray,
        true_reward: float,
        terminated: bool,
        truncated: bool,
        physics: np.ndarray,
        episode: int,
        step: int,
        ext_reward: float = 0.0,
        int_reward: float = 0.0,
    ) -> int:
        """Store one transition; `physics` is the state before `act`. Returns its slot."""
        i = self.cursor
        self.obs[i], self.act[i], self.next_obs[i] = obs, act, next_obs
        self.true_reward[i], self.terminated[i], self.truncated[i] = true_reward, terminated, truncated
        self.ext_reward[i], self.int_reward[i] = ext_reward, int_reward
        self.physics[i], self.episode[i], self.step[i] = physics, episode, step
        self.cursor = (i + 1) % self.spec.capacity
        self.size = min(self.size + 1, self.spec.capacity)
        self.total_added += 1
        return i

    def add_task_state(self, episode: int, task_state: TaskState) -> None:
        """Record the task state of an episode (once, at its reset)."""
        self.task_states[episode] = task_state
        oldest = int(self.episode[self.cursor]) if self.size == self.spec.capacity else 0
        for stale in [e for e in self.task_states if e < oldest]:
            del self.task_states[stale]

    def sample(
        self, batch_size: int, rng: np.random.Generator, device: torch.device, task_reward: bool = False
    ) -> Batch:
        """A uniform minibatch of stored transitions; `task_reward` puts the true reward in `ext_reward`."""
        idx = rng.integers(0, self.size, size=batch_size)

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(a[idx]).to(device)

        return Batch(
            obs=t(self.obs),
            act=t(self.act),
            next_obs=t(self.next_obs),
            ext_reward=t(self.true_reward if task_reward else self.ext_reward),
            int_reward=t(self.int_reward),
            not_done=torch.from_numpy(1.0 - self.terminated[idx].astype(np.float32)).to(device),
        )

    def relabel(self, fn: RewardFn, chunk: int = 65536) -> None:
        """Recompute the extrinsic and intrinsic rewards of every filled slot with `fn`."""
        for start in range(0, self.size, chunk):
            stop = min(start + chunk, self.size)
            ext, intr = fn(self.obs[start:stop], self.act[start:stop])
            self.ext_reward[start:stop] = ext
            self.int_reward[start:stop] = intr

    def segment_starts(self, length: int, last_episodes: int) -> np.ndarray:
        """Slots that begin `length` consecutive steps of one episode among the most recent ones."""
        if self.size < length:
            return np.zeros(0, np.int64)
        # Slots in age order, oldest first, so consecutive steps are adjacent even after a wrap.
        oldest = self.cursor if self.size == self.spec.capacity else 0
        order = (oldest + np.arange(self.size)) % self.spec.capacity
        n = len(order) - length + 1
        episodes, steps = self.episode[order], self.step[order]
        same = episodes[:n] == episodes[length - 1 :]
        contiguous = steps[length - 1 :] - steps[:n] == length - 1
        recent = episodes[:n] > episodes[-1] - last_episodes
        return order[:n][same & contiguous & recent]

    def segment(self, start: int, length: int) -> Segment:
        """The segment of `length` steps that begins at slot `start`."""
        idx = (start + np.arange(length)) % self.spec.capacity
        episode = int(self.episode[start])
        return Segment(
            obs=self.obs[idx].copy(),
            act=self.act[idx].copy(),
            true_reward=self.true_reward[idx].copy(),
            physics=self.physics[idx].copy(),
            task_state=self.task_states[episode],
            episode=episode,
            start=int(self.step[start]),
        )

    def save(self, path: Path) -> None:
        """Write the filled part of the buffer atomically (for resuming a run)."""
        tmp = path.with_name(path.name + ".tmp.npz")
        arrays = {name: getattr(self, name)[: self.size] for name in self.FIELDS}
        tasks = {f"task_{e}_{k}": v for e, ts in self.task_states.items() for k, v in ts.to_arrays().items()}
        counters = np.array([self.cursor, self.size, self.total_added, self.spec.capacity])
        np.savez(tmp, counters=counters, **arrays, **tasks)  # type: ignore[arg-type]
        tmp.replace(path)

    def load(self, path: Path) -> None:
        """Read a buffer written by `save` into this one (same spec)."""
        with np.load(path) as data:
            cursor, size, total, capacity = (int(x) for x in data["counters"])
            if capacity != self.spec.capacity:
                raise ValueError(f"buffer file holds capacity {capacity}, expected {self.spec.capacity}")
            for name in self.FIELDS:
                getattr(self, name)[:size] = data[name]
            grouped: dict[int, dict[str, np.ndarray]] = {}
            for key in data.files:
                if key.startswith("task_"):
                    _, episode, field = key.split("_", 2)
                    grouped.setdefault(int(episode), {})[field] = data[key]
        self.task_states = {e: TaskState.from_arrays(a) for e, a in grouped.items()}
        self.cursor, self.size, self.total_added = cursor, size, total
