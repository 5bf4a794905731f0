"""Proximal policy optimisation (Schulman et al. 2017), the on-policy learner of PrefPPO.

The maths is one small function per piece: `gae` (advantages and value targets of a rollout),
`gaussian_log_prob` and `gaussian_entropy` (the diagonal Gaussian policy), `clipped_surrogate_loss`,
`value_loss`. `PPO` is the agent that puts them together: `act` in the environment, `rollout_batch`
to turn a finished rollout into a `RolloutBatch`, `update` for the epochs of clipped-surrogate
minibatch steps, returning a `PPOStats`.

Defaults follow B-Pref's PrefPPO scripts for MetaWorld (Stable-Baselines3 PPO): 3 x 256 separate
policy and value networks, lr 3e-4, minibatch 128, 20 epochs (50 in unsupervised pre-training),
GAE lambda 0.92, clip range 0.4 decayed linearly to 0, no entropy bonus, observations normalised by
running statistics. Where they differ it is on purpose: a time-limit truncation bootstraps from the
value of the last state instead of counting as a terminal state, and the policy is a plain diagonal
Gaussian instead of gSDE.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import torch
from torch import nn

from rune.intrinsic import RunningMeanStd
from rune.nets import StackedMLP

LOG_2PI = math.log(2 * math.pi)


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters; defaults are B-Pref's PrefPPO MetaWorld scripts."""

    hidden: int = 256
    """Units per hidden layer of the policy and value networks."""
    n_hidden_layers: int = 3
    """Hidden layers of the policy and value networks (separate networks)."""
    rollout_steps: int = 4000
    """Environment steps per rollout, one update after each (B-Pref: 16 envs x 250 steps)."""
    minibatch_size: int = 128
    """Transitions per gradient step."""
    epochs: int = 20
    """Passes over each rollout."""
    unsup_epochs: int = 50
    """Passes over each rollout during unsupervised pre-training."""
    lr: float = 3e-4
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount."""
    gae_lambda: float = 0.92
    """GAE's bias-variance trade-off (1: Monte Carlo returns, 0: one-step TD)."""
    clip_range: float = 0.4
    """Initial clip range of the probability ratio."""
    clip_decay: bool = True
    """Decay the clip range linearly to 0 over the run, as B-Pref does."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip of each step."""
    log_std_init: float = 0.0
    """Initial log standard deviation of the (state-independent) policy noise."""
    normalize_obs: bool = True
    """Normalise observations by running mean and std (B-Pref's VecNormalize)."""
    obs_clip: float = 10.0
    """Bound of the normalised observations."""
    normalize_advantages: bool = True
    """Standardise advantages within each minibatch."""
    unsup_steps: int = 32_000
    """Steps of unsupervised pre-training, the seed steps included (B-Pref's `unsuper_step`); with
    `--algo ppo` this replaces `--seed-steps` + `--unsup-steps`."""
    reward_epochs: int = 50
    """Most epochs of reward-model training per session (the `re_update` of B-Pref's PrefPPO
    MetaWorld scripts); with `--algo ppo` this replaces `--reward-epochs`."""
    beta0: float = 0.01
    """Initial weight of RUNE's bonus (the paper's PrefPPO + RUNE: 0.01); replaces `--beta0`."""
    rho: float = 0.0
    """Decay of RUNE's weight, beta_t = beta0 * (1 - rho)^t (the paper's PrefPPO + RUNE: 0, a
    constant beta); replaces `--rho`."""


@dataclasses.dataclass(frozen=True)
class RolloutBatch:
    """A finished rollout ready for `PPO.update`; tensors on the agent's device."""

    obs: torch.Tensor
    """(T, obs_dim) float32 raw observations."""
    act: torch.Tensor
    """(T, act_dim) float32 actions as sampled, before the environment clips them."""
    log_prob: torch.Tensor
    """(T,) log-probability of each action under the policy that acted."""
    value: torch.Tensor
    """(T,) value estimate of each observation when it was collected."""
    advantage: torch.Tensor
    """(T,) GAE advantage."""
    value_target: torch.Tensor
    """(T,) regression target of the value function: advantage + value."""

    def __post_init__(self) -> None:
        t = self.obs.shape[0]
        if self.obs.dim() != 2 or self.act.dim() != 2 or self.act.shape[0] != t:
            raise ValueError(f"obs and act must be (T, dim) with one T: {self.obs.shape}, {self.act.shape}")
        for name in ("log_prob", "value", "advantage", "value_target"):
            if getattr(self, name).shape != (t,):
                raise ValueError(f"{name} must have shape ({t},), got {tuple(getattr(self, name).shape)}")

    def __len__(self) -> int:
        return self.obs.shape[0]


@dataclasses.dataclass(frozen=True)
class PPOStats:
    """What one `PPO.update` measured, averaged over its minibatch steps."""

    policy_loss: float
    """Clipped surrogate loss."""
    value_loss: float
    """Mean squared error of the value function."""
    entropy: float
    """Policy entropy per action."""
    approx_kl: float
    """Estimate of KL(old || new) (Schulman's k3 estimator)."""
    clip_fraction: float
    """Fraction of ratios outside the clip range."""
    explained_variance: float
    """1 - Var[target - value] / Var[target] of the value estimates before the update."""
    steps: int
    """Gradient steps taken."""


# --------------------------------------------------------------------------------------------------
# The maths
# --------------------------------------------------------------------------------------------------


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    episode_end: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimates and value targets of one rollout (Schulman et al. 2016).

    A_t = delta_t + gamma * lam * A_{t+1} within an episode, with
    delta_t = r_t + gamma * V(s'_t) - V(s_t), and V(s'_t) = 0 when s'_t is terminal.

    Args:
        rewards: r_t, (T,).
        values: V(s_t), (T,).
        next_values: V(s'_t) of each step's own next state, (T,). After a time-limit truncation
            this is the value of the episode's last state, not of the next episode's first, so
            a truncated episode is bootstrapped rather than treated as terminal.
        terminated: (T,) bool, s'_t is terminal: nothing is bootstrapped from it.
        episode_end: (T,) bool, the episode ends after step t (terminal or truncated): no
            advantage flows back across it. The rollout's last step needs no flag.
        gamma: Discount.
        lam: GAE's lambda.

    Returns:
        `(advantages, value_targets)`, each (T,) float32; value_targets = advantages + values.
    """
    delta = rewards + gamma * np.where(terminated, 0.0, next_values) - values
    carry = (gamma * lam) * ~np.asarray(episode_end, bool)
    advantages = np.empty(len(delta), np.float64)
    running = 0.0
    # A reverse scan; plain floats keep the loop at well under a microsecond per step.
    for t, (d, c) in reversed(list(enumerate(zip(delta.tolist(), carry.tolist(), strict=True)))):
        running = d + c * running
        advantages[t] = running
    return advantages.astype(np.float32), (advantages + values).astype(np.float32)


def gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """log N(act; mean, diag(exp(log_std)^2)), summed over action dimensions: (..., A) -> (...)."""
    z = (act - mean) * torch.exp(-log_std)
    return (-0.5 * z.square() - log_std - 0.5 * LOG_2PI).sum(-1)


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of a diagonal Gaussian, summed over action dimensions: (..., A) -> (...)."""
    return (log_std + 0.5 * (1.0 + LOG_2PI)).sum(-1)


def clipped_surrogate_loss(
    log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantage: torch.Tensor, clip_range: float
) -> torch.Tensor:
    """PPO's loss -E[min(ratio * A, clip(ratio, 1 - eps, 1 + eps) * A)], ratio = pi / pi_old."""
    ratio = torch.exp(log_prob - old_log_prob)
    clipped = ratio.clamp(1.0 - clip_range, 1.0 + clip_range)
    return -torch.minimum(ratio * advantage, clipped * advantage).mean()


def value_loss(value: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the value estimates (Stable-Baselines3's, without value clipping)."""
    return (value - target).square().mean()


def explained_variance(value: torch.Tensor, target: torch.Tensor) -> float:
    """1 - Var[target - value] / Var[target]; 1 is perfect, 0 no better than a constant; NaN if flat."""
    var = target.var(correction=0).item()
    return float("nan") if var == 0 else 1.0 - (target - value).var(correction=0).item() / var


def linear_clip_range(initial: float, step: int, total: int, decay: bool) -> float:
    """The clip range at env step `step` of `total`: constant, or falling linearly to 0."""
    return initial * max(0.0, 1.0 - step / total) if decay else initial


# --------------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------------


class ActorCritic(nn.Module):
    """Diagonal Gaussian policy with a state-independent std, and a separate value network."""

    def __init__(self, obs_dim: int, act_dim: int, config: PPOConfig, generator: torch.Generator) -> None:
        super().__init__()
        self.obs_dim, self.config = obs_dim, config
        self.mean_net = StackedMLP(1, obs_dim, config.hidden, act_dim, config.n_hidden_layers, generator)
        self.log_std = nn.Parameter(torch.full((act_dim,), config.log_std_init))
        self.value_net = self._value_net(generator)
        # A near-zero initial mean makes the first policy the same broad Gaussian in every state
        # (Stable-Baselines3 and CleanRL get this from an orthogonal init with gain 0.01).
        with torch.no_grad():
            self.mean_net.weights[-1].mul_(0.01)
            self.mean_net.biases[-1].zero_()

    def _value_net(self, generator: torch.Generator) -> StackedMLP:
        c = self.config
        return StackedMLP(1, self.obs_dim, c.hidden, 1, c.n_hidden_layers, generator)

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log std of the action distribution, each (B, act_dim), for (B, obs_dim) inputs."""
        mean = self.mean_net(obs)[0]
        return mean, self.log_std.expand_as(mean)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """V(obs), (B,)."""
        return self.value_net(obs)[0, :, 0]

    def reset_value(self, generator: torch.Generator) -> None:
        """A freshly initialised value network; the policy stays."""
        device = self.log_std.device
        self.value_net = self._value_net(generator).to(device)


class ObservationNormalizer:
    """(obs - running mean) / running std, clipped: what the networks see instead of raw states."""

    def __init__(self, obs_dim: int, clip: float, device: torch.device, eps: float = 1e-8) -> None:
        self.stats = RunningMeanStd((obs_dim,), device=device)
        self.clip, self.eps = clip, eps

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        """Normalised `obs`, same shape, float32."""
        scale = (self.stats.var + self.eps).rsqrt()
        return ((obs - self.stats.mean) * scale).clamp(-self.clip, self.clip).to(torch.float32)

    def update(self, obs: torch.Tensor) -> None:
        """Fold a batch of raw observations (N, obs_dim) into the statistics."""
        self.stats.update(obs)


# --------------------------------------------------------------------------------------------------
# The agent
# --------------------------------------------------------------------------------------------------


class PPO:
    """The agent: actor-critic, observation normaliser, optimiser and the sampling generator.

    Args:
        obs_dim: Observation size.
        act_dim: Action size.
        config: Hyperparameters.
        device: Where the networks live.
        seed: Seeds the initial weights (drawn on the CPU) and the generator that samples actions
            and shuffles minibatches.
    """

    def __init__(
        self, obs_dim: int, act_dim: int, config: PPOConfig, device: torch.device, seed: int
    ) -> None:
        self.config, self.device = config, device
        self.obs_dim, self.act_dim = obs_dim, act_dim
        init = torch.Generator().manual_seed(seed)
        self.generator = torch.Generator(device=device).manual_seed(seed + 1)
        self.policy = ActorCritic(obs_dim, act_dim, config, init).to(device)
        self.optimizer = self._adam()
        self.normalizer = (
            ObservationNormalizer(obs_dim, config.obs_clip, device) if config.normalize_obs else None
        )

    def _adam(self) -> torch.optim.Adam:
        # eps 1e-5 as in Stable-Baselines3's and CleanRL's PPO.
        return torch.optim.Adam(self.policy.parameters(), lr=self.config.lr, eps=1e-5)

    def _inputs(self, obs: torch.Tensor) -> torch.Tensor:
        return self.normalizer(obs) if self.normalizer is not None else obs

    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """Actions for raw observations (B, obs_dim) or (obs_dim,): samples, or the mean if deterministic.

        The actions are unbounded; the environment clips them to its box.
        """
        single = obs.dim() == 1
        with torch.no_grad():
            mean, log_std = self.policy.distribution(self._inputs(obs.view(-1, self.obs_dim)))
            if deterministic:
                action = mean
            else:
                noise = torch.randn(mean.shape, generator=self.generator, device=mean.device)
                action = mean + log_std.exp() * noise
        return action[0] if single else action

    def rollout_batch(
        self,
        obs: torch.Tensor,
        act: torch.Tensor,
        next_obs: torch.Tensor,
        reward: np.ndarray,
        terminated: np.ndarray,
        episode_end: np.ndarray,
    ) -> RolloutBatch:
        """Behaviour log-probabilities, values and GAE of a rollout the current policy just collected.

        The policy and normaliser are unchanged since they acted, so one batched pass here gives
        exactly the log-probabilities and values of the moment of acting.

        Args:
            obs: (T, obs_dim) raw observations.
            act: (T, act_dim) actions as sampled.
            next_obs: (T, obs_dim) each step's own next observation (the last state of an episode
                at its time limit, not the next episode's first).
            reward: (T,) rewards to maximise.
            terminated: (T,) bool, the next state is terminal.
            episode_end: (T,) bool, the episode ends after the step.
        """
        with torch.no_grad():
            inputs = self._inputs(obs)
            mean, log_std = self.policy.distribution(inputs)
            log_prob = gaussian_log_prob(mean, log_std, act)
            value = self.policy.value(inputs)
            next_value = self.policy.value(self._inputs(next_obs))
        c = self.config
        values, next_values = value.cpu().numpy(), next_value.cpu().numpy()
        advantage, target = gae(reward, values, next_values, terminated, episode_end, c.gamma, c.gae_lambda)
        return RolloutBatch(
            obs=obs,
            act=act,
            log_prob=log_prob,
            value=value,
            advantage=torch.from_numpy(advantage).to(self.device),
            value_target=torch.from_numpy(target).to(self.device),
        )

    def minibatches(self, n: int) -> list[torch.Tensor]:
        """A random partition of `range(n)` into index tensors of at most `minibatch_size`."""
        order = torch.randperm(n, generator=self.generator, device=self.device)
        return list(order.split(self.config.minibatch_size))

    def update(self, batch: RolloutBatch, epochs: int, clip_range: float) -> PPOStats:
        """`epochs` passes over `batch` in shuffled minibatches, one clipped-surrogate step each."""
        totals = np.zeros(5)
        steps = 0
        for _ in range(epochs):
            for index in self.minibatches(len(batch)):
                totals += self._step(batch, index, clip_range)
                steps += 1
        policy, value, entropy, kl, clipped = (float(x) for x in totals / max(steps, 1))
        return PPOStats(
            policy_loss=policy,
            value_loss=value,
            entropy=entropy,
            approx_kl=kl,
            clip_fraction=clipped,
            explained_variance=explained_variance(batch.value, batch.value_target),
            steps=steps,
        )

    def _step(self, batch: RolloutBatch, index: torch.Tensor, clip_range: float) -> np.ndarray:
        """One gradient step on a minibatch; returns policy loss, value loss, entropy, KL, clip fraction."""
        c = self.config
        inputs = self._inputs(batch.obs[index])
        mean, log_std = self.policy.distribution(inputs)
        log_prob = gaussian_log_prob(mean, log_std, batch.act[index])
        advantage = batch.advantage[index]
        if c.normalize_advantages and len(index) > 1:
            advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
        old_log_prob = batch.log_prob[index]
        policy = clipped_surrogate_loss(log_prob, old_log_prob, advantage, clip_range)
        value = value_loss(self.policy.value(inputs), batch.value_target[index])
        entropy = gaussian_entropy(log_std).mean()
        loss = policy + c.vf_coef * value - c.ent_coef * entropy
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.policy.parameters(), c.max_grad_norm)
        self.optimizer.step()
        with torch.no_grad():
            log_ratio = log_prob - old_log_prob
            kl = (log_ratio.exp() - 1 - log_ratio).mean()
            clipped = ((log_ratio.exp() - 1).abs() > clip_range).float().mean()
        return np.array([policy.item(), value.item(), entropy.item(), kl.item(), clipped.item()])

    def observe(self, obs: torch.Tensor) -> None:
        """Fold raw observations into the normaliser; call after `update`, never between acting and it."""
        if self.normalizer is not None:
            self.normalizer.update(obs)

    def reset_critic(self) -> None:
        """Fresh value network and optimiser (PrefPPO does this after pre-training); the policy stays."""
        seed = int(torch.randint(2**31, (1,), generator=self.generator, device=self.device))
        init = torch.Generator().manual_seed(seed)
        self.policy.reset_value(init)
        self.optimizer = self._adam()

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training exactly, optimiser and generator included."""
        return {
            "config": dataclasses.asdict(self.config),
            "policy": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "normalizer": self.normalizer.stats.state_dict() if self.normalizer is not None else None,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of `state_dict`."""
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.normalizer is not None:
            self.normalizer.stats.load_state_dict(state["normalizer"])
        self.generator.set_state(state["generator"])
