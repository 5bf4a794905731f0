"""A numpy ring buffer of transitions that keeps what is needed to replay and relabel every step."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from rune.files import atomic_write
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

    Every slot records which reward model labelled it (`reward_version`, `UNLABELLED` until one
    has): `relabel` writes the whole buffer, `label_new` the transitions added since, so a loop
    that calls `label_new` before sampling never learns from a reward nobody computed.
    """

    FIELDS = (
        "obs", "act", "next_obs", "terminated", "truncated", "true_reward",
        "ext_reward", "int_reward", "reward_version", "physics", "episode", "step",
    )  # fmt: skip
    UNLABELLED = -1
    """`reward_version` of a slot no reward model has labelled."""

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
        self.reward_version = np.full(n, self.UNLABELLED, np.int32)
        self.physics = np.zeros((n, spec.physics_dim), np.float64)
        self.episode = np.full(n, -1, np.int64)
        self.step = np.zeros(n, np.int32)
        self.task_states: dict[int, TaskState] = {}
        self.cursor = 0
        self.size = 0
        self.total_added = 0
        self.labelled_until = 0
        """`total_added` when `relabel` or `label_new` last ran: later transitions are unlabelled."""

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
    ) -> int:
        """Store one transition, unlabelled; `physics` is the state before `act`. Returns its slot."""
        i = self.cursor
        self.obs[i], self.act[i], self.next_obs[i] = obs, act, next_obs
        self.true_reward[i], self.terminated[i], self.truncated[i] = true_reward, terminated, truncated
        self.ext_reward[i], self.int_reward[i], self.reward_version[i] = 0.0, 0.0, self.UNLABELLED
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
        return self.batch(rng.integers(0, self.size, size=batch_size), device, task_reward)

    def sample_hybrid(
        self, batch_size: int, rng: np.random.Generator, device: torch.device, recent: int, share: float
    ) -> Batch:
        """QPA's hybrid replay: `share` of the batch uniform over the `recent` newest transitions,
        the rest uniform over the whole buffer (which holds the recent ones too)."""
        n_recent = round(batch_size * share)
        newest = self.newest_slots(min(recent, self.size))
        idx = np.concatenate(
            [
                newest[rng.integers(0, len(newest), size=n_recent)],
                rng.integers(0, self.size, size=batch_size - n_recent),
            ]
        )
        return self.batch(idx, device)

    def batch(self, idx: np.ndarray, device: torch.device, task_reward: bool = False) -> Batch:
        """The transitions in slots `idx` as a minibatch on `device`."""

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

    def relabel(self, fn: RewardFn, version: int, chunk: int = 65536) -> None:
        """Recompute the extrinsic and intrinsic rewards of every filled slot with `fn` (model `version`)."""
        for start in range(0, self.size, chunk):
            self._label(np.arange(start, min(start + chunk, self.size)), fn, version)
        self.labelled_until = self.total_added

    def relabel_slots(self, fn: RewardFn, version: int, slots: np.ndarray) -> None:
        """Recompute the rewards of `slots` only (a relabelling spread over many steps)."""
        if len(slots):
            self._label(slots, fn, version)

    def label_new(self, fn: RewardFn, version: int) -> int:
        """Label the transitions added since the last `relabel` or `label_new`; return how many."""
        n = min(self.total_added - self.labelled_until, self.size)
        if n > 0:
            self._label(self.newest_slots(n), fn, version)
        self.labelled_until = self.total_added
        return n

    def newest_slots(self, n: int) -> np.ndarray:
        """The slots of the `n` most recent transitions, oldest first, (n,) int64."""
        return (self.cursor - n + np.arange(n)) % self.spec.capacity

    def _label(self, slots: np.ndarray, fn: RewardFn, version: int) -> None:
        ext, intr = fn(self.obs[slots], self.act[slots])
        self.ext_reward[slots], self.int_reward[slots], self.reward_version[slots] = ext, intr, version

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
        arrays = {name: getattr(self, name)[: self.size] for name in self.FIELDS}
        tasks = {f"task_{e}_{k}": v for e, ts in self.task_states.items() for k, v in ts.to_arrays().items()}
        counters = np.array(
            [self.cursor, self.size, self.total_added, self.spec.capacity, self.labelled_until]
        )
        atomic_write(path, lambda tmp: np.savez(tmp, counters=counters, **arrays, **tasks), suffix=".tmp.npz")  # type: ignore[arg-type]

    def load(self, path: Path) -> None:
        """Read a buffer written by `save` into this one: of the same spec, or of a smaller capacity
        that never overwrote a transition (a run resumed to train longer)."""
        with np.load(path) as data:
            counters = [int(x) for x in data["counters"]]
            cursor, size, total, capacity = counters[:4]
            if capacity > self.spec.capacity or (capacity < self.spec.capacity and total > size):
                raise ValueError(
                    f"buffer file holds capacity {capacity} ({total} transitions added), which does "
                    f"not fit a buffer of {self.spec.capacity}"
                )
            if capacity < self.spec.capacity:
                cursor = size  # it never wrapped: the next transition goes after the last
            for name in self.FIELDS:
                if name in data:  # files written before `reward_version` existed lack it
                    getattr(self, name)[:size] = data[name]
            # Older files did not record what was labelled: take everything stored as labelled.
            labelled_until = counters[4] if len(counters) > 4 else total
            grouped: dict[int, dict[str, np.ndarray]] = {}
            for key in data.files:
                if key.startswith("task_"):
                    _, episode, field = key.split("_", 2)
                    grouped.setdefault(int(episode), {})[field] = data[key]
        self.task_states = {e: TaskState.from_arrays(a) for e, a in grouped.items()}
        self.cursor, self.size, self.total_added, self.labelled_until = cursor, size, total, labelled_until
