"""EPIC distance (Gleave et al. 2020, "Quantifying Differences in Reward Functions") on samples.

EPIC compares two rewards after removing what potential shaping can change. The canonical form of
a reward R(s, a, s') with respect to a state distribution D_S and an action distribution D_A is

    C(R)(s, a, s') = R(s, a, s') + E[gamma R(s', A, S') - R(s, A, S') - gamma R(S, A, S')],

S, S' ~ D_S and A ~ D_A independent. Writing M(x) = E_{A, S'}[R(x, A, S')] for the mean reward of
leaving x, the three expectations are gamma M(s'), M(s) and gamma E_S[M(S)], so

    C(R)(s, a, s') = R(s, a, s') - M(s) + gamma M(s') - gamma E_S[M(S)].

The distance is the Pearson distance sqrt((1 - rho) / 2) between C(R_A) and C(R_B) over transitions
(s, a, s') from a coverage distribution D; it is 0 for rewards that differ by potential shaping and
a positive scale, 1 for opposite ones.

**Rewards of (s, a).** This project's rewards, the learned ensemble mean and MetaWorld's reward,
read no s' (MetaWorld's reward is a function of the action and of the state it leads to, which
the deterministic simulator fixes given (s, a)). Then M(x) = E_A[R(x, A)] and

    C(R)(s, a) = R(s, a) - E_A[R(s, A)] + gamma E_A[R(s', A)] - gamma E_{S, A}[R(S, A)]:

the reward's advantage over a random action at s, plus the discounted random-action value of the
state reached. Nothing about R(s, A) at other actions can be read off a dataset, so for the true
reward M is measured in the simulator: `coverage_from_random_policy` rolls out a random policy and,
at every state it visits, steps MetaWorld with each of the `n_mean` draws A_j and puts the physics
back (`Task.rewards_of_actions`). The learned reward is evaluated at the very same (state, A_j)
pairs, so both estimates share their randomness.

**Sample estimate.** M(x) is the mean over n_mean draws (A_j, S'_j) shared by all states, A_j
uniform on the action box (the random policy's distribution) and S'_j drawn from the sample's
states; E_S[M(S)] is the mean of M over the sample's states. That last term is a constant, which
the Pearson distance ignores, so the estimate is exactly EPIC with respect to the empirical
distributions of the draws: a pseudometric whose invariances hold exactly (a positively scaled,
shifted or potential-shaped copy is at distance 0 for any n_mean). n_mean only sets how close
the empirical D_A is to uniform.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from rune.tasks import Task

StateActionReward = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""R(s, a) on a batch: obs (n, obs_dim) and act (n, act_dim) to rewards (n,)."""

TransitionReward = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""R(s, a, s') on a batch: obs, act and next_obs to rewards (n,)."""


def _check(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")


@dataclasses.dataclass(frozen=True)
class EpicSample:
    """Transitions from a coverage distribution, and the draws that canonicalisation averages over."""

    obs: np.ndarray
    """s of each transition, (N, obs_dim); their empirical distribution is D_S."""
    act: np.ndarray
    """a of each transition, (N, act_dim)."""
    next_obs: np.ndarray
    """s' of each transition, (N, obs_dim)."""
    mean_act: np.ndarray
    """Draws A_j from D_A, (n_mean, act_dim), shared by every state's mean M(x)."""
    mean_next_obs: np.ndarray
    """Draws S'_j from D_S, (n_mean, obs_dim), paired with `mean_act` (read by R(s, a, s') only)."""

    def __post_init__(self) -> None:
        if self.obs.ndim != 2 or self.act.ndim != 2:
            raise ValueError(f"obs and act must be 2-d, got shapes {self.obs.shape} and {self.act.shape}")
        n, obs_dim = self.obs.shape
        act_dim = self.act.shape[-1]
        n_mean = len(self.mean_act)
        _check("act", self.act, (n, act_dim))
        _check("next_obs", self.next_obs, (n, obs_dim))
        _check("mean_act", self.mean_act, (n_mean, act_dim))
        _check("mean_next_obs", self.mean_next_obs, (n_mean, obs_dim))
        if n < 2 or n_mean < 1:
            raise ValueError(f"need at least 2 transitions and 1 draw, got {n} and {n_mean}")


def sample_for_epic(
    obs: np.ndarray,
    act: np.ndarray,
    next_obs: np.ndarray,
    rng: np.random.Generator,
    n_mean: int = 64,
    act_bounds: tuple[float, float] = (-1.0, 1.0),
) -> EpicSample:
    """Coverage transitions with n_mean draws: A_j uniform on the action box, S'_j from `obs`."""
    mean_act = rng.uniform(*act_bounds, size=(n_mean, act.shape[-1])).astype(act.dtype)
    mean_next_obs = obs[rng.integers(len(obs), size=n_mean)]
    return EpicSample(obs, act, next_obs, mean_act, mean_next_obs)


@dataclasses.dataclass(frozen=True)
class RewardEvaluation:
    """What canonicalisation needs of one reward on one `EpicSample`, float64."""

    value: np.ndarray
    """R(s_i, a_i, s'_i) at each transition, (N,)."""
    mean_at_obs: np.ndarray
    """M(s_i), the mean reward over the draws from each transition's s, (N,)."""
    mean_at_next_obs: np.ndarray
    """M(s'_i), the same from each transition's s', (N,)."""

    def __post_init__(self) -> None:
        n = len(self.value)
        for field in dataclasses.fields(self):
            array = getattr(self, field.name)
            _check(field.name, array, (n,))
            if array.dtype != np.float64:
                raise ValueError(f"{field.name} must be float64, got {array.dtype}")


def _call(reward: TransitionReward, obs: np.ndarray, act: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    values = np.asarray(reward(obs, act, next_obs), np.float64).reshape(-1)
    if len(values) != len(obs):
        raise ValueError(f"a reward of {len(obs)} transitions returned {len(values)} values")
    return values


def _mean_over_draws(
    reward: TransitionReward, states: np.ndarray, sample: EpicSample, chunk_size: int
) -> np.ndarray:
    """M(x) = mean_j R(x, A_j, S'_j) for each row x of `states`, in chunks of about `chunk_size` calls."""
    n_mean = len(sample.mean_act)
    rows = max(1, chunk_size // n_mean)
    means = []
    for start in range(0, len(states), rows):
        chunk = states[start : start + rows]
        values = _call(
            reward,
            np.repeat(chunk, n_mean, axis=0),
            np.tile(sample.mean_act, (len(chunk), 1)),
            np.tile(sample.mean_next_obs, (len(chunk), 1)),
        )
        means.append(values.reshape(len(chunk), n_mean).mean(axis=1))
    return np.concatenate(means)


def evaluate_transition(
    reward: TransitionReward, sample: EpicSample, chunk_size: int = 65536
) -> RewardEvaluation:
    """Evaluate R(s, a, s') at the sample's transitions and its mean M at their s and s'.

    Costs N * (1 + 2 * n_mean) reward evaluations, made `chunk_size` at a time.
    """
    n = len(sample.obs)
    means = _mean_over_draws(reward, np.concatenate([sample.obs, sample.next_obs]), sample, chunk_size)
    value = _call(reward, sample.obs, sample.act, sample.next_obs)
    return RewardEvaluation(value, means[:n], means[n:])


def evaluate(reward: StateActionReward, sample: EpicSample, chunk_size: int = 65536) -> RewardEvaluation:
    """`evaluate_transition` for a reward R(s, a) that reads no s'."""
    return evaluate_transition(lambda obs, act, _next_obs: reward(obs, act), sample, chunk_size)


def canonicalise(evaluation: RewardEvaluation, gamma: float) -> np.ndarray:
    """C(R) = R(s, a, s') - M(s) + gamma M(s') - gamma E_S[M(S)] at each transition, (N,).

    E_S[M(S)] is the mean of M over the transitions' s: D_S is the sample's state distribution.
    """
    offset = evaluation.mean_at_obs.mean()
    return evaluation.value - evaluation.mean_at_obs + gamma * (evaluation.mean_at_next_obs - offset)


def pearson_distance(x: np.ndarray, y: np.ndarray) -> float:
    """sqrt((1 - rho) / 2) for the Pearson correlation rho of two samples, in [0, 1]."""
    x = np.asarray(x, np.float64) - np.mean(x)
    y = np.asarray(y, np.float64) - np.mean(y)
    scale = np.sqrt(np.dot(x, x) * np.dot(y, y))
    if scale == 0:
        raise ValueError("a canonicalised reward is constant on the sample: its correlation is undefined")
    rho = float(np.clip(np.dot(x, y) / scale, -1.0, 1.0))
    return float(np.sqrt((1.0 - rho) / 2.0))


def epic_from_evaluations(a: RewardEvaluation, b: RewardEvaluation, gamma: float = 0.99) -> float:
    """EPIC distance between two rewards evaluated on one `EpicSample`."""
    return pearson_distance(canonicalise(a, gamma), canonicalise(b, gamma))


def epic_distance(
    reward_a: StateActionReward,
    reward_b: StateActionReward,
    obs: np.ndarray,
    act: np.ndarray,
    next_obs: np.ndarray,
    rng: np.random.Generator,
    gamma: float = 0.99,
    n_mean: int = 64,
    act_bounds: tuple[float, float] = (-1.0, 1.0),
) -> float:
    """EPIC distance between two rewards R(s, a) over coverage transitions (obs, act, next_obs).

    Args:
        reward_a, reward_b: Batched rewards, `fn(obs, act) -> (n,)`.
        obs, act, next_obs: Transitions from the coverage distribution, (N, ...).
        rng: Draws the n_mean actions (uniform on `act_bounds`) and states of canonicalisation.
        gamma: Discount of the shaping that EPIC is invariant to.
        n_mean: Draws per state mean; each reward is called N * (1 + 2 * n_mean) times.
        act_bounds: Box of the uniform action distribution D_A.
    """
    sample = sample_for_epic(obs, act, next_obs, rng, n_mean, act_bounds)
    return epic_from_evaluations(evaluate(reward_a, sample), evaluate(reward_b, sample), gamma)


# --------------------------------------------------------------------------------------------------
# MetaWorld's true reward
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Coverage:
    """Random-policy transitions of one task with its true reward evaluated for EPIC."""

    sample: EpicSample
    """The transitions and the canonicalisation draws."""
    true_reward: RewardEvaluation
    """MetaWorld's reward: recorded at each transition, and its mean over `sample.mean_act`
    measured in the simulator at each s and s'."""

    def __post_init__(self) -> None:
        if len(self.true_reward.value) != len(self.sample.obs):
            raise ValueError("the true reward and the sample disagree on the number of transitions")


_Transition = tuple[np.ndarray, np.ndarray, np.ndarray, float, float, float]
"""(s, a, s', true reward, M(s), M(s')) of one random-policy step."""


def _random_episode(
    env: Task, probe_actions: np.ndarray, rng: np.random.Generator, limit: int
) -> list[_Transition]:
    """Up to `limit` transitions (s, a, s', r, M(s), M(s')) of one uniformly random episode.

    The episode's last transition is dropped: its s' is where the time limit ends the episode and
    MetaWorld takes no further step from there, so M(s') cannot be measured.
    """
    obs = env.reset()
    mean = float(env.rewards_of_actions(probe_actions).mean())
    transitions: list[_Transition] = []
    while len(transitions) < limit:
        act = rng.uniform(-1.0, 1.0, env.act_dim).astype(np.float32)
        step = env.step(act)
        if step.terminated or step.truncated:
            break
        next_mean = float(env.rewards_of_actions(probe_actions).mean())
        transitions.append((obs, act, step.obs, step.reward, mean, next_mean))
        obs, mean = step.obs, next_mean
    return transitions


def coverage_from_random_policy(
    env: Task, n_steps: int, rng: np.random.Generator, n_mean: int = 4
) -> Coverage:
    """`n_steps` transitions of uniformly random actions in `env`, with the true reward for EPIC.

    The paper takes EPIC's coverage distribution from random-policy rollouts. Every visited state
    is also tried with the n_mean shared draws A_j (`Task.rewards_of_actions`), so a rollout costs
    about n_steps * (1 + n_mean) MetaWorld steps, some 0.6 ms each: build it once per run and
    reuse it for every evaluation. One step moves MetaWorld's reward little, so few draws suffice:
    on drawer-open and door-close (2000 steps) the canonical true reward with n_mean 4 is within
    EPIC 3e-4 of the one with n_mean 32. Episodes restart at `env.max_episode_steps`; a shorter
    limit covers more goal variations.

    Args:
        env: The task; its seed fixes the goal variations.
        n_steps: Transitions to return.
        rng: Draws the policy's actions, and separately the A_j and the S'_j, so the transitions
            do not depend on n_mean.
        n_mean: Draws A_j per state mean.
    """
    if env.max_episode_steps < 2:
        raise ValueError("episodes of one step leave no transition whose next state can be probed")
    draw_rng, policy_rng = rng.spawn(2)
    mean_act = draw_rng.uniform(-1.0, 1.0, (n_mean, env.act_dim)).astype(np.float32)
    transitions: list[_Transition] = []
    while len(transitions) < n_steps:
        transitions += _random_episode(env, mean_act, policy_rng, n_steps - len(transitions))
    # Python floats become float64 arrays, the observations and actions stay float32.
    columns = map(np.array, zip(*transitions, strict=True))
    obs, act, next_obs, value, mean_at_obs, mean_at_next_obs = columns
    mean_next_obs = obs[draw_rng.integers(len(obs), size=n_mean)]
    sample = EpicSample(obs, act, next_obs, mean_act, mean_next_obs)
    true_reward = RewardEvaluation(value, mean_at_obs, mean_at_next_obs)
    return Coverage(sample, true_reward)


def epic_distance_to_true(reward: StateActionReward, coverage: Coverage, gamma: float = 0.99) -> float:
    """EPIC distance between a reward R(s, a), for example a learned one, and the task's true reward."""
    return epic_from_evaluations(evaluate(reward, coverage.sample), coverage.true_reward, gamma)
