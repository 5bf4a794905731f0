"""Intrinsic rewards for exploration: RUNE's reward-uncertainty bonus and the paper's baselines.

Every bonus is one small class behind `IntrinsicReward`, built by name through `make_intrinsic`:

- `rune`: the reward ensemble's std, written into the buffer's `int_reward` at relabel time.
- `none`: PEBBLE without a bonus.
- `statent`: k-NN state entropy against a random sample of the buffer (as the RUNE paper runs it).
- `disagreement`: variance of an ensemble of forward dynamics models (Pathak et al. 2019).
- `icm`: prediction error of one forward dynamics model (the paper's "ICM").

The trainer uses `bonus(batch)` for the critic target `r_ext + beta_t * r_int` (see `with_bonus`)
and calls `observe(batch)` on the same minibatch to train whatever the bonus learns. The beta
schedule is `ExponentialDecay`. PEBBLE's unsupervised pre-training reward, a k-NN distance over
stored states divided by a running std, is `StateEntropyReward`, built from `knn_distance` and
`RunningMeanStd`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, Literal, Protocol

import torch

from rune.nets import StackedMLP
from rune.sac import Batch

# --------------------------------------------------------------------------------------------------
# The interface and its registry
# --------------------------------------------------------------------------------------------------


class IntrinsicReward(Protocol):
    """An exploration bonus for SAC minibatches."""

    def bonus(self, batch: Batch) -> torch.Tensor:
        """r_int of each transition of `batch`, (B,), computed without gradients."""
        ...

    def observe(self, batch: Batch) -> dict[str, float]:
        """Learn from a minibatch (a no-op for stateless bonuses); return what was measured."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly after a restart (empty for stateless bonuses)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of `state_dict`."""
        ...


def with_bonus(batch: Batch, reward: IntrinsicReward) -> Batch:
    """`batch` with its `int_reward` replaced by `reward`'s bonus, ready for `SAC.update`."""
    return dataclasses.replace(batch, int_reward=reward.bonus(batch))


class _Stateless:
    """Bonuses that learn nothing: `observe`, `state_dict` and `load_state_dict` do nothing."""

    def observe(self, batch: Batch) -> dict[str, float]:
        """Nothing to learn."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        """Nothing to save."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Nothing to restore."""


class NoBonus(_Stateless):
    """`none`: zero intrinsic reward (plain PEBBLE)."""

    def __init__(self, obs_dim: int, act_dim: int, device: torch.device, generator: torch.Generator) -> None:
        del obs_dim, act_dim, device, generator

    def bonus(self, batch: Batch) -> torch.Tensor:
        """Zeros, (B,)."""
        return torch.zeros_like(batch.ext_reward)


class RuneBonus(_Stateless):
    """`rune`: the reward ensemble's std, already in the buffer.

    RUNE's bonus depends only on the reward models, which are frozen between feedback sessions, so
    the trainer writes it into every transition's `int_reward` when it relabels the buffer and this
    class passes it through.
    """

    def __init__(self, obs_dim: int, act_dim: int, device: torch.device, generator: torch.Generator) -> None:
        del obs_dim, act_dim, device, generator

    def bonus(self, batch: Batch) -> torch.Tensor:
        """`batch.int_reward`, (B,)."""
        return batch.int_reward


# --------------------------------------------------------------------------------------------------
# k-NN state entropy
# --------------------------------------------------------------------------------------------------


def knn_distance(
    x: torch.Tensor, reference: torch.Tensor, k: int, exclude_self: bool, chunk_size: int = 4096
) -> torch.Tensor:
    """L2 distance from each row of `x` to its k-th nearest row of `reference`, (N,).

    Args:
        x: Query points, (N, D).
        reference: Candidate neighbours, (M, D).
        k: Which neighbour, from 1.
        exclude_self: The rows of `x` are also rows of `reference`: skip each point's own zero
            distance, that is return the (k+1)-th smallest distance (as B-Pref does). A duplicate
            of a point elsewhere in `reference` still counts as a neighbour.
        chunk_size: Reference rows compared at once, so memory stays O(N * chunk_size) for a
            reference of any size.
    """
    rank = k + 1 if exclude_self else k
    if k < 1 or rank > len(reference):
        raise ValueError(f"k={k} needs at least {rank} reference points, got {len(reference)}")
    nearest = x.new_empty(len(x), 0)  # the `rank` smallest squared distances so far, ascending
    with torch.no_grad():
        x_sq = x.square().sum(1, keepdim=True)
        for start in range(0, len(reference), chunk_size):
            chunk = reference[start : start + chunk_size]
            # |x - y|^2 = |x|^2 + |y|^2 - 2 x.y: one matrix product instead of a pass per
            # coordinate (6x faster for 512 states against 5000). The squares cancel to a
            # rounding error near 0 (a point's distance to itself: a few 1e-3 after the root in
            # float32), far below the k-th neighbour's distance that is returned.
            squared = torch.addmm(chunk.square().sum(1), x, chunk.T, alpha=-2).add_(x_sq)
            candidates = torch.cat([nearest, squared], dim=1)
            nearest = candidates.topk(min(rank, candidates.shape[1]), dim=1, largest=False).values
    return nearest[:, rank - 1].clamp_min(0).sqrt()


class RunningMeanStd:
    """Running mean and population variance of a stream of batches (Chan et al.'s parallel update).

    Kept in float64. Before the first update the mean is 0 and the std 1.
    """

    def __init__(self, shape: tuple[int, ...] = (), device: torch.device | None = None) -> None:
        self.mean = torch.zeros(shape, dtype=torch.float64, device=device)
        self.var = torch.ones(shape, dtype=torch.float64, device=device)
        self.count = 0

    def update(self, x: torch.Tensor) -> None:
        """Fold in a batch `x` of shape (n, *shape)."""
        n = x.shape[0]
        if n == 0:
            return
        x = x.to(self.mean)
        batch_mean = x.mean(0)
        batch_var = x.var(0, correction=0)
        total = self.count + n
        delta = batch_mean - self.mean
        # B-Pref adds n / total to the mean; the correct step moves by delta * n / total.
        self.mean = self.mean + delta * (n / total)
        m2 = self.var * self.count + batch_var * n + delta.square() * (self.count * n / total)
        self.var = m2 / total
        self.count = total

    @property
    def std(self) -> torch.Tensor:
        """Square root of the running variance."""
        return self.var.sqrt()

    def state_dict(self) -> dict[str, Any]:
        """The running statistics."""
        return {"mean": self.mean.clone(), "var": self.var.clone(), "count": self.count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of `state_dict`."""
        self.mean = state["mean"].to(self.mean)
        self.var = state["var"].to(self.var)
        self.count = int(state["count"])


class StateEntropyReward:
    """PEBBLE's pre-training reward: k-NN distance to a reference sample, over its running std.

    Each call updates the running statistics with the new distances first, then divides by the
    std, as PEBBLE does. Not an `IntrinsicReward`: during pre-training it is the whole reward.
    """

    def __init__(
        self,
        k: int = 5,
        exclude_self: bool = True,
        chunk_size: int = 4096,
        eps: float = 1e-8,
        device: torch.device | None = None,
        dims: Sequence[int] = (),
    ) -> None:
        """
        Args:
            k: Which neighbour (PEBBLE: 5).
            exclude_self: The states are also in the reference (PEBBLE samples both from the
                buffer), so each state's zero distance to itself is skipped.
            chunk_size: Reference rows compared at once (see `knn_distance`).
            eps: Floor of the std in the division.
            device: Where the states are, and so the running statistics.
            dims: The state entries the distance is measured over; empty: all of them.
        """
        self.dims = torch.tensor(dims, dtype=torch.long, device=device) if dims else None
        self.k = k
        self.exclude_self = exclude_self
        self.chunk_size = chunk_size
        self.eps = eps
        self.stats = RunningMeanStd(device=device)

    def __call__(self, states: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """Normalised reward of each state, (N,), for `states` (N, D) and `reference` (M, D)."""
        if self.dims is not None:
            states, reference = states[:, self.dims], reference[:, self.dims]
        distance = knn_distance(states, reference, self.k, self.exclude_self, self.chunk_size)
        self.stats.update(distance)
        return distance / self.stats.std.clamp_min(self.eps).to(distance)

    def state_dict(self) -> dict[str, Any]:
        """The running statistics of the distances."""
        return self.stats.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of `state_dict`."""
        self.stats.load_state_dict(state)


class StateEntropyBonus:
    """`statent`: k-NN state entropy against a random sample of the buffer, over its running std.

    As the RUNE paper's appendix runs the baseline: r_int(s) = ||s - s_kNN|| in the raw state
    space, the neighbour searched among a random minibatch of 512 states drawn afresh from the
    replay buffer for every SAC batch (the whole buffer grows too large), and the distance divided
    by the running std of all distances so far, as PEBBLE's pre-training reward is.

    `state="next_obs"` scores the state each transition reaches instead of the one it starts from:
    that credits the action with its own novelty rather than only through bootstrapping.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        device: torch.device,
        generator: torch.Generator,
        *,
        reference: Callable[[], torch.Tensor],
        k: int = 5,
        state: Literal["obs", "next_obs"] = "obs",
    ) -> None:
        """
        Args:
            reference: Draws the states the neighbours are searched among, (M, obs_dim) on
                `device` (the trainer's: 512 uniform states of the replay buffer).
            k: Which neighbour (the paper tries 5 and 10).
            state: Which state of each transition is scored.
        """
        del obs_dim, act_dim, generator
        if state not in ("next_obs", "obs"):
            raise ValueError(f"state must be 'next_obs' or 'obs', got {state!r}")
        self.reference = reference
        self.state = state
        self.entropy = StateEntropyReward(k=k, exclude_self=False, device=device)

    def bonus(self, batch: Batch) -> torch.Tensor:
        """Normalised k-th nearest neighbour distance of each transition's state, (B,)."""
        states = batch.next_obs if self.state == "next_obs" else batch.obs
        return self.entropy(states, self.reference())

    def observe(self, batch: Batch) -> dict[str, float]:
        """Nothing to learn: the running std moves in `bonus`."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        """The running statistics of the distances."""
        return self.entropy.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of `state_dict`."""
        self.entropy.load_state_dict(state)


# --------------------------------------------------------------------------------------------------
# Forward dynamics models
# --------------------------------------------------------------------------------------------------


class ForwardDynamics:
    """`n` forward models g_i(s, a) = s + f_i(s, a), f_i MLPs trained together by MSE on s'.

    The architecture and optimiser are the reward models' (3 x 256 LeakyReLU, Adam 3e-4), as the
    paper prescribes. Each model predicts the change of state; that is a reparameterisation of
    predicting s' that leaves the ensemble variance and the prediction error unchanged and only
    makes learning easier. With `n > 1` every member trains on its own bootstrap resample of each
    minibatch, so the members disagree where data is scarce and not only through their inits.
    """

    def __init__(
        self,
        n: int,
        obs_dim: int,
        act_dim: int,
        device: torch.device,
        generator: torch.Generator,
        hidden: int = 256,
        n_hidden_layers: int = 3,
        lr: float = 3e-4,
    ) -> None:
        """`generator` (a CPU generator) draws the initial weights and seeds the bootstraps."""
        net = StackedMLP(n, obs_dim + act_dim, hidden, obs_dim, n_hidden_layers, generator, "leaky_relu")
        self.net = net.to(device)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.n = n
        seed = int(torch.randint(2**62, (1,), generator=generator))
        self.generator = torch.Generator(device=device).manual_seed(seed)

    def predict(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Every member's predicted next state, (n, B, obs_dim)."""
        return obs + self.net(torch.cat([obs, act], dim=-1))

    def train_step(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> float:
        """One Adam step on every member; returns the members' mean MSE before the step."""
        inputs = torch.cat([obs, act], dim=-1)
        if self.n > 1:
            index = torch.randint(len(obs), (self.n, len(obs)), generator=self.generator, device=obs.device)
            inputs, obs, next_obs = inputs[index], obs[index], next_obs[index]
        error = obs + self.net(inputs) - next_obs
        # Mean over batch and state, summed over members: each member's gradient ignores n.
        loss = error.square().mean(dim=(-2, -1)).sum()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return loss.item() / self.n

    def state_dict(self) -> dict[str, Any]:
        """Weights, optimiser state and bootstrap generator."""
        return {
            "net": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of `state_dict`."""
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])


class _DynamicsBonus:
    """Shared plumbing of the bonuses that learn forward dynamics models."""

    dynamics: ForwardDynamics

    def observe(self, batch: Batch) -> dict[str, float]:
        """One training step of the dynamics models on the batch."""
        return {"dynamics_loss": self.dynamics.train_step(batch.obs, batch.act, batch.next_obs)}

    def state_dict(self) -> dict[str, Any]:
        """The dynamics models' state."""
        return self.dynamics.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of `state_dict`."""
        self.dynamics.load_state_dict(state)


class DisagreementBonus(_DynamicsBonus):
    """`disagreement`: variance of an ensemble's next-state predictions (Pathak et al. 2019).

    r_int(s, a) = mean over state dimensions of Var_i[g_i(s, a)], the population variance (ddof 0,
    like RUNE's ensemble std) across members. The mean over dimensions rather than the sum keeps
    the bonus's scale, and so a good beta_0, independent of the observation size.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        device: torch.device,
        generator: torch.Generator,
        *,
        n_models: int = 5,
        hidden: int = 256,
        n_hidden_layers: int = 3,
        lr: float = 3e-4,
    ) -> None:
        """
        Args:
            n_models: Ensemble size (the paper: 5).
            hidden: Units per hidden layer.
            n_hidden_layers: Hidden layers per model.
            lr: Adam learning rate.
        """
        if n_models < 2:
            raise ValueError(f"disagreement needs at least 2 models, got {n_models}")
        self.dynamics = ForwardDynamics(
            n_models, obs_dim, act_dim, device, generator, hidden, n_hidden_layers, lr
        )

    def bonus(self, batch: Batch) -> torch.Tensor:
        """Ensemble variance of the predicted next state, (B,)."""
        with torch.no_grad():
            predictions = self.dynamics.predict(batch.obs, batch.act)
            return predictions.var(dim=0, correction=0).mean(dim=-1)


class ForwardCuriosityBonus(_DynamicsBonus):
    """`icm`: prediction error of one forward dynamics model, r_int = ||g(s, a) - s'||_2.

    The RUNE paper calls this ICM, and describes, as we implement, only the forward model and the
    L2 norm of its error (not squared). The full ICM (Pathak et al. 2017) also learns a feature
    encoder shaped by an inverse model a = h(phi(s), phi(s')); on raw states with an identity
    encoder, as URLB runs it for state inputs, the inverse model shares no parameters with the
    forward model and cannot change the bonus, so it is left out.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        device: torch.device,
        generator: torch.Generator,
        *,
        hidden: int = 256,
        n_hidden_layers: int = 3,
        lr: float = 3e-4,
    ) -> None:
        """
        Args:
            hidden: Units per hidden layer.
            n_hidden_layers: Hidden layers.
            lr: Adam learning rate.
        """
        self.dynamics = ForwardDynamics(1, obs_dim, act_dim, device, generator, hidden, n_hidden_layers, lr)

    def bonus(self, batch: Batch) -> torch.Tensor:
        """L2 error of the predicted next state, (B,)."""
        with torch.no_grad():
            prediction = self.dynamics.predict(batch.obs, batch.act)[0]
            return torch.linalg.vector_norm(prediction - batch.next_obs, dim=-1)


IntrinsicFactory = Callable[..., IntrinsicReward]
"""`(obs_dim, act_dim, device, generator, **options) -> IntrinsicReward`."""

INTRINSIC_REWARDS: dict[str, IntrinsicFactory] = {
    "rune": RuneBonus,
    "none": NoBonus,
    "statent": StateEntropyBonus,
    "disagreement": DisagreementBonus,
    "icm": ForwardCuriosityBonus,
}
"""Every intrinsic reward by name."""


def make_intrinsic(
    name: str, obs_dim: int, act_dim: int, device: torch.device, generator: torch.Generator, **options: Any
) -> IntrinsicReward:
    """Build the intrinsic reward called `name`; `options` are its keyword-only arguments.

    `generator` must be a CPU generator; it draws any initial weights.
    """
    if name not in INTRINSIC_REWARDS:
        raise ValueError(f"unknown intrinsic reward {name!r}; choose one of {', '.join(INTRINSIC_REWARDS)}")
    return INTRINSIC_REWARDS[name](obs_dim, act_dim, device, generator, **options)


# --------------------------------------------------------------------------------------------------
# Schedules
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ExponentialDecay:
    """beta_t = beta0 * (1 - rho)^t, t the global env step counted from 0 (rho = 0: constant)."""

    beta0: float = 0.05
    """Weight of the bonus at step 0 (the paper: 0.05)."""
    rho: float = 1e-5
    """Decay per step (the paper tunes it in {1e-3, 1e-4, 1e-5})."""

    def __post_init__(self) -> None:
        if self.beta0 < 0:
            raise ValueError(f"beta0 must be non-negative, got {self.beta0}")
        if not 0 <= self.rho < 1:
            raise ValueError(f"rho must be in [0, 1), got {self.rho}")

    def __call__(self, t: int) -> float:
        """beta at step `t`."""
        if t < 0:
            raise ValueError(f"step must be non-negative, got {t}")
        return self.beta0 * (1.0 - self.rho) ** t
