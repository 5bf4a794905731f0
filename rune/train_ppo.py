"""PrefPPO (B-Pref's on-policy preference learner) and PrefPPO + RUNE, one rollout at a time.

Phases, in order: PPO on the k-NN state-entropy reward until the first feedback session, after
`--ppo.unsup-steps` (B-Pref's `unsuper_step`; no separate seed steps, since a fresh Gaussian policy
already acts at random and off-policy random steps would be of no use to it);
then, every `session_interval` steps while the label budget lasts, a feedback session through the
same `FeedbackLoop` and store as PEBBLE's; PPO on the learned reward throughout.

Each rollout's reward is computed when the rollout is complete, from the reward model of that
moment: r = ensemble mean + beta_t * ensemble std for `rune`, the mean alone for `pebble`, with
beta_t = beta0 * (1 - rho)^t and PrefPPO's own defaults (`--ppo.beta0 0.01 --ppo.rho 0`: the
paper's constant 0.01) and reward epochs (`--ppo.reward-epochs 50`, B-Pref's scripts). A rollout
ends early at a feedback session, so sessions fall on the steps the schedule says.

PPO keeps no replay buffer. A `ReplayBuffer` of the most recent `candidate_episodes` episodes holds
the transitions that queries are drawn from and rendered, and that the state entropy is measured
against; each rollout is read back from it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from rune import metrics
from rune.config import PPO_METHODS, ConfigError, TrainConfig
from rune.loop import Labeller, RunLoop
from rune.ppo import PPO, PPOStats, linear_clip_range
from rune.store import Store


@dataclasses.dataclass(frozen=True)
class Rollout:
    """Where a rollout's transitions are in the buffer, and what PPO needs beyond them."""

    slots: np.ndarray
    """(T,) int64 buffer slots of the transitions, oldest first."""
    act: np.ndarray
    """(T, act_dim) float32 actions as sampled; the buffer holds them clipped, as executed."""
    steps: np.ndarray
    """(T,) int64 global env step of each transition, from 0."""

    def __post_init__(self) -> None:
        if not (self.slots.shape == self.steps.shape == self.act.shape[:1]):
            raise ValueError(f"slots {self.slots.shape}, act {self.act.shape}, steps {self.steps.shape}")


def ppo_metrics(stats: PPOStats) -> dict[str, float]:
    """An update's stats for the metrics log."""
    return {metrics.ppo_metric(k): float(v) for k, v in dataclasses.asdict(stats).items()}


class PPOTrainer(RunLoop[PPO]):
    """PrefPPO and PrefPPO + RUNE: one rollout and PPO's epochs on it per `advance`."""

    def __init__(self, config: TrainConfig, store: Store, run_id: str, labeller: Labeller | None) -> None:
        if config.method not in PPO_METHODS:  # `validate` says so first; this guards direct use
            raise ConfigError(f"PrefPPO runs --method {' or '.join(PPO_METHODS)}, not {config.method}")
        super().__init__(config, store, run_id, labeller)

    def buffer_capacity(self) -> int:
        """The candidate episodes queries are drawn from, and at least one rollout."""
        c = self.config
        return max(c.candidate_episodes * c.max_episode_steps, c.ppo.rollout_steps)

    def make_agent(self, obs_dim: int, act_dim: int) -> PPO:
        """PPO of `--ppo`."""
        return PPO(obs_dim, act_dim, self.config.ppo, self.device, seed=self.config.seed)

    def advance(self) -> None:
        """Collect one rollout, reward it, and run PPO's epochs on it."""
        pretraining = not self.progress.pretrained
        self.set_phase("pre-training" if pretraining else "learning")
        rollout = self.collect_rollout(self.rollout_length())
        reward = self.entropy_reward(rollout) if pretraining else self.learned_reward(rollout)
        self.update_policy(rollout, reward, epochs=self.config.ppo.unsup_epochs if pretraining else None)

    def rollout_length(self) -> int:
        """Steps of the next rollout: PPO's rollout size, cut short by the budget or the next session."""
        p, c = self.progress, self.config
        n = min(c.ppo.rollout_steps, c.steps - p.env_step)
        if p.next_session_step > p.env_step and self.feedback.budget_left() > 0:
            n = min(n, p.next_session_step - p.env_step)
        return n

    def collect_rollout(self, n: int) -> Rollout:
        """`n` environment steps with the current policy; the buffer gets every transition."""
        p, collector = self.progress, self.collector
        actions = np.empty((n, self.env.act_dim), np.float32)
        for t in range(n):
            actions[t] = self.agent.act(torch.from_numpy(collector.obs).to(self.device)).cpu().numpy()
            self.env_step(np.clip(actions[t], -1.0, 1.0))
        # The buffer's capacity is at least a rollout, so the last n slots are this rollout's.
        slots = (self.buffer.cursor - n + np.arange(n)) % self.buffer.spec.capacity
        return Rollout(slots=slots, act=actions, steps=np.arange(p.env_step - n, p.env_step))

    def entropy_reward(self, rollout: Rollout) -> np.ndarray:
        """The normalised k-NN state entropy of each state against every state in the buffer."""
        states = torch.from_numpy(self.buffer.obs[rollout.slots]).to(self.device)
        reference = torch.from_numpy(self.buffer.obs[: self.buffer.size]).to(self.device)
        return self.state_entropy(states, reference).cpu().numpy()

    def learned_reward(self, rollout: Rollout) -> np.ndarray:
        """Ensemble mean plus beta_t times the method's bonus (the ensemble std for `rune`, none for
        `pebble`, as in `Trainer`), on the actions as executed.

        The rollout's transitions are labelled in the buffer by the current ensemble first, so each
        slot records which reward model rewarded it, as in `Trainer`.
        """
        self.feedback.label_new(self.buffer, version=self.progress.sessions_trained)
        batch = self.buffer.batch(rollout.slots, self.device)
        bonus = self.intrinsic.bonus(batch).cpu().numpy()
        beta = np.array([self.beta(int(t)) for t in rollout.steps], np.float32)
        return self.buffer.ext_reward[rollout.slots] + beta * bonus

    def update_policy(self, rollout: Rollout, reward: np.ndarray, epochs: int | None = None) -> None:
        """GAE and PPO's epochs on a rewarded rollout, then the observation statistics."""
        b, s, c = self.buffer, rollout.slots, self.config

        def tensor(array: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(array).to(self.device)

        batch = self.agent.rollout_batch(
            tensor(b.obs[s]),
            tensor(rollout.act),
            tensor(b.next_obs[s]),
            reward,
            terminated=b.terminated[s],
            episode_end=b.terminated[s] | b.truncated[s],
        )
        clip = linear_clip_range(c.ppo.clip_range, self.progress.env_step, c.steps, c.ppo.clip_decay)
        stats = self.agent.update(batch, c.ppo.epochs if epochs is None else epochs, clip)
        self.agent.observe(batch.obs)
        self.metrics.log(
            self.progress.env_step, {**ppo_metrics(stats), metrics.ppo_metric("reward"): float(reward.mean())}
        )

    def learned_from_session(self, first: bool) -> None:
        """Nothing to relabel (every rollout is rewarded afresh); after pre-training, a fresh critic."""
        if first:
            self.agent.reset_critic()  # PrefPPO: the pre-trained value function valued the entropy reward
