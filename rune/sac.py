"""Soft actor-critic with twin critics evaluated as one stacked network.

Actor and critics start as pytorch_sac's (the SAC of B-Pref and the RUNE paper): orthogonal
weights of gain 1, zero biases (`--sac.init linear`: torch's `nn.Linear` default instead).

The critics come in kinds (`--sac.critic`, `CRITICS`). `crossq` follows sb3-contrib's CrossQ
(Bhatt et al., ICLR 2024): batch renormalisation before every critic layer with its momentum 0.01,
eps 1e-3, r/d clipping 3/5 and 100k warm-up calls, no target critics, current and next
state-actions through the critics as one batch in training mode and the actor's step in eval mode.
By default the rest of the learner stays the paper SAC's, and each place where sb3-contrib's
differs is an option of its own:

- the actor is a plain MLP; `--sac.actor-norm batch-renorm` gives it sb3-contrib's batch
  renormalisation (before every layer, its statistics learnt in the actor's step only, the next
  actions of the critic's step drawn with the running ones);
- its log-std is squashed into [-5, 2] by a tanh; sb3-contrib clips it to [-20, 2]
  (`--sac.log-std-bound clip --sac.log-std-min -20`);
- the temperature starts at 0.1 and learns at 1e-4 on pytorch_sac's loss `alpha * (...)` with the
  run's `adam_betas`; sb3-contrib starts it at 1.0, learns at 1e-3 on `log_alpha * (...)` with
  torch's betas (`--sac.init-temperature 1 --sac.alpha-lr 1e-3 --sac.alpha-loss log-alpha
  --sac.alpha-betas 0.9 0.999`);
- weights start orthogonal; sb3-contrib's as `nn.Linear`'s (`--sac.init linear`);
- the run's seed steps come first (100 there), and the sizes are the run's (sb3-contrib's critics
  are 1024x2, the paper's 2048x2), so that a step costs what the paper SAC's does here.

After PEBBLE's critic reset the fresh critics' running statistics start from the replay's
(`reset_critic`), which the reference, with no reset, has no counterpart for.

`simba` follows SimBa (Lee et al., ICLR 2025) for the critics only: residual pre-LayerNorm blocks
and a final LayerNorm, on observations standardised by running statistics (`obs_norm`); its actor
stays the plain one.

The maths is split the way the update is: `update_critic` and `update_actor_and_alpha` each take a
batch and return a small stats record. The critic's target reward is `r_ext + beta * r_int`, so an
intrinsic bonus (RUNE's ensemble std, or a baseline's) needs no change here.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any, Literal, NamedTuple, NotRequired, TypedDict

import torch
from torch import nn

from rune.files import atomic_write
from rune.nets import INITS, Init, NormalisedMLP, RunningNorm, StackedMLP, StackedSimba, set_batch_statistics

LOG_NORMAL_AND_SQUASH = 0.5 * math.log(2 * math.pi) + 2 * math.log(2.0)
"""The constant part, per action dimension, of minus a squashed Gaussian's log-density."""


SACProfile = Literal["paper", "cpu"]
"""Named network and batch sizes of SAC (`SAC_PROFILES`)."""

SAC_PROFILES: dict[str, tuple[int, int, int]] = {"paper": (256, 3, 512), "cpu": (256, 2, 256)}
"""(hidden units, hidden layers, batch size) of each profile: `paper` is the paper's SAC table for
MetaWorld, the default everywhere; `cpu` costs half as much per step on two cores but, in the
profile study (BENCHMARKS.md: door-close-v3 on the task reward, 3 seeds), learned so much more
slowly per step that it was slower to success in wall time too. It is there for quick trials."""


CriticKind = Literal["mlp", "layernorm", "simba", "crossq"]
"""The critics' network, and with it how they are trained (`CRITICS`)."""

ActorNorm = Literal["none", "batch-renorm"]
"""Normalisation inside the actor: none (the paper's), or CrossQ's batch renormalisation."""

ACTOR_NORMS: tuple[ActorNorm, ...] = ("none", "batch-renorm")

LogStdBound = Literal["tanh", "clip"]
"""How the actor keeps its log std within `[log_std_min, log_std_max]`: pytorch_sac's tanh, rescaled
onto the range (the paper's), or a clip of the raw output (Stable-Baselines3's and sb3-contrib's,
whose range is [-20, 2])."""

LOG_STD_BOUNDS: tuple[LogStdBound, ...] = ("tanh", "clip")

AlphaLoss = Literal["alpha", "log-alpha"]
"""The temperature's loss: `alpha * (-log pi - target)`, pytorch_sac's, whose gradient in log alpha
shrinks with alpha, or `log_alpha * (-log pi - target)`, Stable-Baselines3's, whose does not."""

ALPHA_LOSSES: tuple[AlphaLoss, ...] = ("alpha", "log-alpha")


class SACSizes(NamedTuple):
    """The network and batch sizes a `SACConfig` resolves to."""

    hidden: int
    """Units per hidden layer of actor and critics."""
    n_hidden_layers: int
    """Hidden layers of actor and critics."""
    batch_size: int
    """Transitions per gradient step."""


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters; defaults are the paper's SAC table for MetaWorld.

    `profile` names the network and batch sizes; `hidden`, `n_hidden_layers` and `batch_size`
    override them where set (not 0). Read the sizes in use from `sizes`.
    """

    profile: SACProfile = "paper"
    """Network and batch sizes: `paper` (256x3, batch 512: the paper's, and the fastest to learn
    door-close-v3 in wall time too) or `cpu` (256x2, batch 256: half the cost per step, for quick
    trials)."""
    hidden: int = 0
    """Units per hidden layer of actor and critics (0: the profile's)."""
    n_hidden_layers: int = 0
    """Hidden layers of actor and critics (0: the profile's)."""
    batch_size: int = 0
    """Transitions per gradient step (0: the profile's)."""
    actor_lr: float = 3e-4
    """Actor learning rate."""
    critic_lr: float = 3e-4
    """Critic learning rate."""
    alpha_lr: float = 1e-4
    """Temperature learning rate."""
    init_temperature: float = 0.1
    """Initial entropy temperature alpha (learned)."""
    gamma: float = 0.99
    """Discount."""
    tau: float = 0.005
    """Polyak averaging rate of the target critics."""
    target_update_every: int = 2
    """Critic updates between target-critic updates."""
    log_std_min: float = -5.0
    """Lower bound of the actor's log standard deviation."""
    log_std_max: float = 2.0
    """Upper bound of the actor's log standard deviation."""
    adam_betas: tuple[float, float] = (0.9, 0.999)
    """Adam's (beta1, beta2) for actor and critics, and for the temperature unless `alpha_betas`."""
    alpha_betas: tuple[float, float] | None = None
    """Adam's (beta1, beta2) for the temperature (None: `adam_betas`; sb3-contrib's CrossQ keeps
    torch's 0.9 and 0.999 there while its networks use 0.5 and 0.999)."""
    alpha_loss: AlphaLoss = "alpha"
    """The temperature's loss (`AlphaLoss`): `alpha` (pytorch_sac's) or `log-alpha` (SB3's)."""
    log_std_bound: LogStdBound = "tanh"
    """How the actor's log std is bounded (`LogStdBound`): `tanh` (pytorch_sac's) or `clip` (SB3's,
    with `--sac.log-std-min -20`)."""
    init: Init = "orthogonal"
    """How the actor's and the `mlp`, `layernorm` and `crossq` critics' layers start: `orthogonal`
    (pytorch_sac's: orthogonal weights of gain 1, zero biases) or `linear` (torch's `nn.Linear`
    default, as Stable-Baselines3 and sb3-contrib start theirs). `simba` keeps its own."""
    critic: CriticKind = "mlp"
    """The twin critics: `mlp` (the paper's: plain MLPs with target critics), `layernorm` (LayerNorm
    after every hidden layer), `simba` (SimBa's residual blocks, `n_hidden_layers` of them, with
    pre-LayerNorm), or `crossq` (CrossQ's: batch renormalisation before every layer and no target
    critics; current and next state-actions go through the critics as one batch, so both share its
    statistics). CrossQ's other settings are options of their own: `--sac.critic-lr 1e-3
    --sac.actor-lr 1e-3 --sac.adam-betas 0.5 0.999 --sac.policy-delay 3`."""
    actor_norm: ActorNorm = "none"
    """The actor's normalisation: `none` (the paper's plain MLP) or `batch-renorm` (sb3-contrib's
    CrossQ actor: batch renormalisation before every layer, in training mode in the actor's step
    only, so that acting, evaluation and the critic's next actions use its running statistics)."""
    obs_norm: bool = False
    """Standardise observations for actor and critics by running statistics of the batches trained
    on (SimBa's RSNorm)."""
    updates_per_step: int = 1
    """Gradient steps per environment step (B-Pref's `gradient_update`, the update-to-data ratio)."""
    policy_delay: int = 1
    """Critic updates per actor-and-temperature update (pytorch_sac: 1; CrossQ and TD3: 3)."""
    hidden_dtype: Literal["float32", "bfloat16"] = "float32"
    """Precision of the critics' hidden-layer matrix products (most of an update's arithmetic; the
    actor stays float32): `bfloat16` runs them on a CPU's bfloat16 units (AMX, AVX512-BF16)
    several times faster, weights and outputs staying float32; where the CPU has no such units it
    is slower. Not yet checked for learning over enough seeds (BENCHMARKS.md)."""

    def __post_init__(self) -> None:
        choices: dict[str, tuple[str, Collection[str]]] = {
            "SAC profile": (self.profile, SAC_PROFILES),
            "critic": (self.critic, CRITICS),
            "actor norm": (self.actor_norm, ACTOR_NORMS),
            "log-std bound": (self.log_std_bound, LOG_STD_BOUNDS),
            "alpha loss": (self.alpha_loss, ALPHA_LOSSES),
            "init": (self.init, INITS),
        }
        for what, (value, allowed) in choices.items():
            if value not in allowed:
                raise ValueError(f"unknown {what} {value!r}: choose one of {', '.join(allowed)}")
        if self.alpha_betas is not None:  # a run record's JSON gives a list
            object.__setattr__(self, "alpha_betas", tuple(self.alpha_betas))
        if self.log_std_min >= self.log_std_max:
            raise ValueError(
                f"--sac.log-std-min {self.log_std_min} must be below --sac.log-std-max {self.log_std_max}"
            )

    @property
    def sizes(self) -> SACSizes:
        """The sizes in use: the profile's, with any size set here instead."""
        hidden, layers, batch = SAC_PROFILES[self.profile]
        return SACSizes(self.hidden or hidden, self.n_hidden_layers or layers, self.batch_size or batch)


@dataclasses.dataclass(frozen=True)
class Batch:
    """A minibatch of transitions as tensors on the agent's device."""

    obs: torch.Tensor
    """(B, obs_dim) float32."""
    act: torch.Tensor
    """(B, act_dim) float32."""
    next_obs: torch.Tensor
    """(B, obs_dim) float32."""
    ext_reward: torch.Tensor
    """(B,) extrinsic reward: the learned reward, or the true one."""
    int_reward: torch.Tensor
    """(B,) intrinsic reward; scaled by beta in the critic target."""
    not_done: torch.Tensor
    """(B,) 0.0 where the transition reached a terminal state, else 1.0."""


@dataclasses.dataclass(frozen=True)
class CriticStats:
    """What one critic update measured."""

    critic_loss: float
    """Sum of the twin critics' mean squared TD errors."""
    q_mean: float
    """Mean Q over the batch and both critics."""
    target_mean: float
    """Mean TD target."""


@dataclasses.dataclass(frozen=True)
class ActorStats:
    """What one actor-and-temperature update measured."""

    actor_loss: float
    """alpha * log pi - min Q, averaged over the batch."""
    alpha: float
    """Temperature after the update."""
    entropy: float
    """Mean of -log pi over the batch."""


def sac_mlp(
    n: int,
    in_dim: int,
    out_dim: int,
    config: SACConfig,
    generator: torch.Generator,
    low_precision: bool = False,
) -> StackedMLP:
    """`n` stacked networks of the config's sizes, started as `config.init` says; with
    `low_precision`, their hidden layers multiply in `config.hidden_dtype` (the critics do; the actor
    stays float32)."""
    hidden, layers, _ = config.sizes
    dtype = getattr(torch, config.hidden_dtype) if low_precision else torch.float32
    return StackedMLP(n, in_dim, hidden, out_dim, layers, generator, init=config.init, hidden_dtype=dtype)


def _mlp_critic(in_dim: int, config: SACConfig, generator: torch.Generator) -> nn.Module:
    return sac_mlp(2, in_dim, 1, config, generator, low_precision=True)


def _normalised_critic(norm: Literal["layer", "batch-renorm"]) -> CriticBuilder:
    def build(in_dim: int, config: SACConfig, generator: torch.Generator) -> nn.Module:
        hidden, layers, _ = config.sizes
        return NormalisedMLP(2, in_dim, hidden, 1, layers, generator, norm, init=config.init)

    return build


def _simba_critic(in_dim: int, config: SACConfig, generator: torch.Generator) -> nn.Module:
    hidden, blocks, _ = config.sizes
    return StackedSimba(2, in_dim, hidden, 1, blocks, generator)


CriticBuilder = Callable[[int, SACConfig, torch.Generator], nn.Module]
"""`(input size, config, generator) -> twin critics`: a module mapping `(B, in)` to `(2, B, 1)`."""

CRITICS: dict[str, CriticBuilder] = {
    "mlp": _mlp_critic,
    "layernorm": _normalised_critic("layer"),
    "simba": _simba_critic,
    "crossq": _normalised_critic("batch-renorm"),
}
"""How each `CriticKind` is built."""

WITHOUT_TARGET: frozenset[str] = frozenset({"crossq"})
"""Critic kinds trained without target critics (their TD target comes from the online critics)."""


class Actor(nn.Module):
    """Tanh-squashed diagonal Gaussian policy, in eval mode but for `SAC.update_actor_and_alpha`'s
    sample (only batch renormalisation, with `actor_norm`, tells the modes apart)."""

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig, generator: torch.Generator) -> None:
        super().__init__()
        self.net: nn.Module
        if config.actor_norm == "batch-renorm":
            hidden, layers, _ = config.sizes
            self.net = NormalisedMLP(
                1, obs_dim, hidden, 2 * act_dim, layers, generator, "batch-renorm", init=config.init
            )
        else:
            self.net = sac_mlp(1, obs_dim, 2 * act_dim, config, generator)
        self.log_std_min = config.log_std_min
        self.log_std_max = config.log_std_max
        self.log_std_bound = config.log_std_bound
        self.eval()

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-squash mean and log std for a batch of observations."""
        mean, log_std = self.net(obs)[0].chunk(2, dim=-1)
        if self.log_std_bound == "clip":
            return mean, log_std.clamp(self.log_std_min, self.log_std_max)
        # Soft bounds keep gradients alive at the edges (as pytorch_sac does).
        log_std = torch.tanh(log_std)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (log_std + 1)
        return mean, log_std

    def sample(self, obs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action sample and its log-probability, (B, act_dim) and (B,)."""
        mean, log_std = self.distribution(obs)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device)
        u = torch.addcmul(mean, log_std.exp(), noise)
        # log pi = log N(u; mean, std) - log|d tanh(u)/du|, where log|d tanh(u)/du| is
        # 2 (log 2 - u - softplus(-2u)) in its numerically stable form; with v = -2u the terms
        # that depend on the sample are log std + noise^2 / 2 + v - 2 softplus(v).
        v = -2 * u
        per_dim = log_std + 0.5 * noise.square() + torch.add(v, nn.functional.softplus(v), alpha=-2)
        return torch.tanh(u), -per_dim.sum(-1) - mean.shape[-1] * LOG_NORMAL_AND_SQUASH

    def act(self, obs: torch.Tensor, generator: torch.Generator | None, deterministic: bool) -> torch.Tensor:
        """Actions for acting in the environment, without gradients."""
        with torch.no_grad():
            mean, log_std = self.distribution(obs)
            if deterministic or generator is None:
                return torch.tanh(mean)
            noise = torch.randn(mean.shape, generator=generator, device=mean.device)
            return torch.tanh(torch.addcmul(mean, log_std.exp(), noise))


class SACState(TypedDict):
    """What `SAC.state_dict` holds: tensors and plain data only, so it loads with `weights_only`."""

    config: dict[str, Any]
    """The `SACConfig` as a dict."""
    actor: dict[str, torch.Tensor]
    """Actor weights."""
    critic: dict[str, torch.Tensor]
    """Twin critic weights."""
    critic_target: dict[str, torch.Tensor]
    """Target critic weights (empty where the critic kind has none)."""
    log_alpha: torch.Tensor
    """Log temperature."""
    actor_opt: dict[str, Any]
    """Actor optimiser state."""
    critic_opt: dict[str, Any]
    """Critic optimiser state."""
    alpha_opt: dict[str, Any]
    """Temperature optimiser state."""
    critic_updates: int
    """Critic steps taken (target updates follow every `target_update_every`)."""
    generator: torch.Tensor
    """State of the sampling generator."""
    obs_norm: NotRequired[dict[str, torch.Tensor]]
    """Running observation statistics, with `obs_norm` (checkpoints before it have none)."""


class SAC:
    """The agent: actor, twin critics with targets, learned temperature and their optimisers."""

    def __init__(
        self, obs_dim: int, act_dim: int, config: SACConfig, device: torch.device, seed: int
    ) -> None:
        self.config = config
        self.device = device
        self.obs_dim, self.act_dim = obs_dim, act_dim
        init = torch.Generator().manual_seed(seed)
        self.generator = torch.Generator(device=device).manual_seed(seed + 1)
        self.actor = Actor(obs_dim, act_dim, config, init).to(device)
        self.obs_norm = RunningNorm(obs_dim).to(device) if config.obs_norm else None
        self.critic, self.critic_target = self._new_critics(init)
        self.log_alpha = torch.tensor(math.log(config.init_temperature), device=device, requires_grad=True)
        self.target_entropy = -float(act_dim)
        self.actor_opt = self._adam(self.actor.parameters(), config.actor_lr)
        self.critic_opt = self._adam(self.critic.parameters(), config.critic_lr)
        self.alpha_opt = self._adam([self.log_alpha], config.alpha_lr, config.alpha_betas)
        self.critic_updates = 0
        self.last_actor_stats: ActorStats | None = None
        """What the latest actor-and-temperature update measured (None before the first)."""

    def _new_critics(self, generator: torch.Generator) -> tuple[nn.Module, nn.Module | None]:
        """Fresh twin critics in eval mode (`update_critic` trains a batch-statistics layer in
        training mode only) and their targets, or None where the kind has none."""
        build = CRITICS[self.config.critic]
        critic = build(self.obs_dim + self.act_dim, self.config, generator).to(self.device).eval()
        if self.config.critic in WITHOUT_TARGET:
            return critic, None
        target = build(self.obs_dim + self.act_dim, self.config, generator).to(self.device).eval()
        target.load_state_dict(critic.state_dict())
        target.requires_grad_(False)
        return critic, target

    def _adam(self, params: object, lr: float, betas: tuple[float, float] | None = None) -> torch.optim.Adam:
        # The fused kernel does Adam's arithmetic in one pass per tensor instead of one per operation.
        fused = self.device.type in ("cpu", "cuda")
        betas = self.config.adam_betas if betas is None else betas
        return torch.optim.Adam(params, lr=lr, betas=betas, fused=fused)  # type: ignore[arg-type]

    @property
    def alpha(self) -> torch.Tensor:
        """Current temperature."""
        return self.log_alpha.exp()

    @property
    def resets_from_batch(self) -> bool:
        """Whether `reset_critic` uses a batch: the critics' batch renormalisation starts from it."""
        return self.config.critic in WITHOUT_TARGET

    def reset_critic(self, batch: Batch | None = None) -> None:
        """Fresh critics and critic optimiser (PEBBLE does this after pre-training); the actor stays.

        Batch renormalisation's running statistics go with the critics, and observation statistics
        stay. Given a `batch` (the replay the critics will learn from), a fresh batch-renormalised
        critic's running statistics start as that batch's state-actions give them, where they would
        otherwise start at mean 0 and variance 1 and take some 600 updates (momentum 0.01) to reach
        the data's: until then the eval-mode critic the actor climbs is another function than the
        training-mode one being fitted, and the pre-trained actor, which goes on learning, was seen
        to collapse to a constant action on door-close. At the start of training sb3-contrib's
        CrossQ has the same transient, with an actor that has learnt nothing to lose; it is kept there.
        """
        init = torch.Generator().manual_seed(int(torch.randint(2**31, (1,), generator=self.generator)))
        self.critic, self.critic_target = self._new_critics(init)
        self.critic_opt = self._adam(self.critic.parameters(), self.config.critic_lr)
        if batch is not None and self.resets_from_batch:
            current, following, _ = self._state_actions(batch)
            set_batch_statistics(self.critic, torch.cat([current, following]))  # `update_critic`'s joint pass

    def normalise(self, obs: torch.Tensor) -> torch.Tensor:
        """Observations as actor and critics see them (standardised with `obs_norm`)."""
        return obs if self.obs_norm is None else self.obs_norm(obs)

    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """Actions for observations (B, obs_dim) or (obs_dim,)."""
        single = obs.dim() == 1
        actions = self.actor.act(self.normalise(obs.view(-1, self.obs_dim)), self.generator, deterministic)
        return actions[0] if single else actions

    def _state_actions(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The critics' inputs: current state-actions, next states with actions the actor samples
        for them, and those actions' log-probabilities."""
        obs, next_obs = self.normalise(batch.obs), self.normalise(batch.next_obs)
        with torch.no_grad():
            next_act, next_log_prob = self.actor.sample(next_obs, self.generator)
        return torch.cat([obs, batch.act], -1), torch.cat([next_obs, next_act], -1), next_log_prob

    def update_critic(self, batch: Batch, beta: float) -> CriticStats:
        """One TD step on both critics towards r_ext + beta * r_int + gamma * soft V(s')."""
        current, following, next_log_prob = self._state_actions(batch)
        if self.critic_target is None:
            # CrossQ: one pass over both halves in training mode, so the batch statistics are those
            # of their mixture; the next half's values are targets only.
            self.critic.train()
            q, next_q = self.critic(torch.cat([current, following])).squeeze(-1).split(len(current), dim=1)
            self.critic.eval()
            next_q = next_q.detach()
        else:
            with torch.no_grad():
                next_q = self.critic_target(following).squeeze(-1)
            q = self.critic(current).squeeze(-1)
        with torch.no_grad():
            soft_v = next_q.amin(0) - self.alpha * next_log_prob
            reward = batch.ext_reward + beta * batch.int_reward
            target = reward + self.config.gamma * batch.not_done * soft_v
        loss = (q - target).pow(2).mean(-1).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        self.critic_updates += 1
        if self.critic_target is not None and self.critic_updates % self.config.target_update_every == 0:
            self._soft_update_target()
        return CriticStats(loss.item(), q.detach().mean().item(), target.mean().item())

    def _soft_update_target(self) -> None:
        assert self.critic_target is not None
        with torch.no_grad():
            online: list[torch.Tensor] = list(self.critic.parameters())
            target: list[torch.Tensor] = list(self.critic_target.parameters())
            torch._foreach_lerp_(target, online, self.config.tau)

    def update_actor_and_alpha(self, batch: Batch) -> ActorStats:
        """One policy step on min-Q minus entropy, then one temperature step."""
        obs = self.normalise(batch.obs)
        self.actor.train()  # an actor's batch renormalisation learns its statistics here only
        action, log_prob = self.actor.sample(obs, self.generator)
        self.actor.eval()
        # The actor's gradient needs dQ/da only: freezing critic weights skips their gradients.
        self.critic.requires_grad_(False)
        q = self.critic(torch.cat([obs, action], -1)).amin(0).squeeze(-1)
        self.critic.requires_grad_(True)
        alpha = self.alpha.detach()
        actor_loss = (alpha * log_prob - q).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        scale = self.log_alpha if self.config.alpha_loss == "log-alpha" else self.alpha
        alpha_loss = (scale * (-log_prob.detach() - self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()
        entropy = -log_prob.detach().mean().item()
        self.last_actor_stats = ActorStats(actor_loss.item(), self.alpha.item(), entropy)
        return self.last_actor_stats

    def update(self, batch: Batch, beta: float = 0.0) -> tuple[CriticStats, ActorStats | None]:
        """One full gradient step: critic, then (every `policy_delay` critic steps) actor and
        temperature. With `obs_norm` the batch's observations join the statistics first."""
        if self.obs_norm is not None:
            self.obs_norm.update(batch.obs)
        critic = self.update_critic(batch, beta)
        if self.critic_updates % self.config.policy_delay:
            return critic, None
        return critic, self.update_actor_and_alpha(batch)

    def state_dict(self) -> SACState:
        """Everything needed to continue training exactly, optimiser state and RNG included."""
        state = SACState(
            config=dataclasses.asdict(self.config),
            actor=self.actor.state_dict(),
            critic=self.critic.state_dict(),
            critic_target={} if self.critic_target is None else self.critic_target.state_dict(),
            log_alpha=self.log_alpha.detach().clone(),
            actor_opt=self.actor_opt.state_dict(),
            critic_opt=self.critic_opt.state_dict(),
            alpha_opt=self.alpha_opt.state_dict(),
            critic_updates=self.critic_updates,
            generator=self.generator.get_state(),
        )
        if self.obs_norm is not None:
            state["obs_norm"] = self.obs_norm.state_dict()
        return state

    def load_state_dict(self, state: SACState) -> None:
        """Inverse of `state_dict`."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        if self.critic_target is not None:
            self.critic_target.load_state_dict(state["critic_target"])
        if self.obs_norm is not None:
            self.obs_norm.load_state_dict(state["obs_norm"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        self.critic_updates = int(state["critic_updates"])
        self.generator.set_state(state["generator"])

    def save(self, path: Path) -> None:
        """Write a checkpoint atomically."""
        atomic_write(path, lambda tmp: torch.save(self.state_dict(), tmp))

    def load(self, path: Path) -> None:
        """Read a checkpoint written by `save`."""
        self.load_state_dict(torch.load(path, map_location=self.device, weights_only=True))
