"""An ensemble of reward networks trained from preferences with the Bradley-Terry model.

Each member maps one step, `(obs, act)`, to a reward in (-1, 1); a segment's predicted return is the
sum over its steps, and P[segment 1 preferred] = sigmoid(return1 - return0) (softmax over the two
returns). The members' weights are stacked along a leading member dimension so the whole ensemble
runs as one batched matrix product per layer; this matters when relabelling a replay buffer of a
million transitions after every feedback session.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rune.types import Segment, check_array

PREDICT_CHUNK = 4096
"""Steps per forward pass in `predict` and `preference_probs`. On 2 CPU cores 1024 to 4096 run
within 2% of each other, 16384 is 13% and 65536 23% slower (bench/bench_relabel.py): the
activations, members x chunk x hidden floats (12 MiB here), should stay in cache."""


class LabelledPairs(Protocol):
    """What reward training reads: `TrainingPairs`, or an exported `rune.dataset.PreferenceDataset`."""

    @property
    def obs0(self) -> np.ndarray: ...
    @property
    def act0(self) -> np.ndarray: ...
    @property
    def obs1(self) -> np.ndarray: ...
    @property
    def act1(self) -> np.ndarray: ...
    @property
    def label(self) -> np.ndarray: ...


@dataclasses.dataclass(frozen=True)
class TrainingPairs:
    """Labelled segment pairs, skips already left out: what the reward model trains on."""

    obs0: np.ndarray
    """Observations of the left segments, (N, H, obs_dim) float32."""
    act0: np.ndarray
    """Actions of the left segments, (N, H, act_dim) float32."""
    obs1: np.ndarray
    """Observations of the right segments, (N, H, obs_dim) float32."""
    act1: np.ndarray
    """Actions of the right segments, (N, H, act_dim) float32."""
    label: np.ndarray
    """P[segment 1 preferred], (N,) float32: 0 left, 1 right, 0.5 equal."""

    def __post_init__(self) -> None:
        check_array("label", self.label, 1, np.float32)
        check_array("obs0", self.obs0, 3, np.float32, shape=self.label.shape)
        check_array("act0", self.act0, 3, np.float32, shape=self.obs0.shape[:2])
        check_array("obs1", self.obs1, 3, np.float32, shape=self.obs0.shape)
        check_array("act1", self.act1, 3, np.float32, shape=self.act0.shape)
        if np.any((self.label < 0) | (self.label > 1)):
            raise ValueError("labels must lie in [0, 1]")

    def __len__(self) -> int:
        return len(self.label)

    def take(self, index: np.ndarray) -> TrainingPairs:
        """The pairs at `index`, in its order."""
        return TrainingPairs(
            self.obs0[index], self.act0[index], self.obs1[index], self.act1[index], self.label[index]
        )

    @classmethod
    def from_pairs(
        cls, segments0: Sequence[Segment], segments1: Sequence[Segment], labels: Sequence[float]
    ) -> TrainingPairs:
        """Stack labelled pairs of segments (labels as in `rune.types.CHOICE_TO_LABEL`, no skips)."""
        return cls(
            obs0=np.stack([s.obs for s in segments0]),
            act0=np.stack([s.act for s in segments0]),
            obs1=np.stack([s.obs for s in segments1]),
            act1=np.stack([s.act for s in segments1]),
            label=np.asarray(labels, np.float32),
        )


@dataclasses.dataclass(frozen=True)
class RewardTrainStats:
    """What one call of `RewardEnsemble.train` did."""

    loss: tuple[float, ...]
    """Per member, mean Bradley-Terry cross-entropy over the last epoch's minibatches."""
    accuracy: tuple[float, ...]
    """Per member, fraction of the last epoch's decisive labels (not `equal`) predicted on the right
    side; NaN when every label is `equal`."""
    epochs: int
    """Epochs run: the number asked for, or fewer after an early stop."""
    n_labels: int
    """Size of the labelled set."""
    pseudo_confident: float | None = None
    """With pseudo-labels: the share of drawn unlabelled pairs confident enough to count, over the
    last epoch (mean over members); None without."""
    prequential_accuracy: float | None = None
    """Accuracy, before this training, of the model then current on the labels that arrived since
    it was trained (`RewardEnsemble.accuracy`): how well it predicted answers it had not seen.
    None for the first training, or when no new label was decisive (set by the feedback loop)."""
    prequential_labels: int = 0
    """How many new labels `prequential_accuracy` was measured on."""


def preference_probability(returns0: torch.Tensor, returns1: torch.Tensor) -> torch.Tensor:
    """Bradley-Terry P[segment 1 preferred] from the two segments' predicted returns."""
    return torch.sigmoid(returns1 - returns0)


def bradley_terry_loss(
    returns0: torch.Tensor,
    returns1: torch.Tensor,
    labels: torch.Tensor,
    eps: torch.Tensor | None = None,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Cross-entropy of the Bradley-Terry preference against soft labels, averaged over the last axis.

    Args:
        returns0: Predicted returns of the left segments, (..., N).
        returns1: Predicted returns of the right segments, (..., N).
        labels: P[segment 1 preferred] per pair, broadcastable to (..., N); 0.5 for `equal`.
        eps: Per pair, the chance its labeller answers wrongly (`rune.reliability`), in [0, 0.5];
            the label is then modelled as P = eps + (1 - 2 eps) * sigmoid(returns1 - returns0),
            Bradley-Terry mixed with a uniform answer at weight 2 eps. None: plain Bradley-Terry.
        weight: Per pair, the weight of its loss. None: all alike.

    Returns:
        The mean loss over pairs, shape (...): one value per ensemble member for (M, N) returns.
    """
    logits = returns1 - returns0
    labels = labels.expand_as(logits)
    if eps is None:
        loss = F.binary_cross_entropy_with_logits(logits, labels, reduction="none")
    else:
        # log P and log(1 - P) as log-sum-exps, exact down to eps = 0 (log 0 = -inf drops out).
        eps = eps.clamp(0.0, 0.5).expand_as(logits)
        log_eps, log_signal = torch.log(eps), torch.log1p(-2.0 * eps)
        log_right = torch.logaddexp(log_eps, log_signal + F.logsigmoid(logits))
        log_left = torch.logaddexp(log_eps, log_signal + F.logsigmoid(-logits))
        loss = -(labels * log_right + (1.0 - labels) * log_left)
    if weight is not None:
        loss = loss * weight
    return loss.mean(-1)


@dataclasses.dataclass(frozen=True)
class TemporalCrop:
    """SURF's temporal cropping (Park et al. 2022): each pair is trained on a random crop of both
    segments, the label kept, a fresh crop for every member and every minibatch.

    The crop length is shared by the pair's two segments and uniform in `[H - max_cut, H]`; each
    segment gets its own start. SURF stores segments `H + 10` steps long and crops `H +- 5` out of
    them, so its crops may also reach 5 steps past the labelled ones; a store holds only the
    labelled `H` steps, so here crops stay inside the segment (QPA's cropping for DMC does the
    same, with lengths in [H - 15, H - 5] and 20 copies of each pair).
    """

    max_cut: int
    """Most steps a crop leaves out of a segment."""

    def masks(self, shape: tuple[int, ...], length: int, rng: np.random.Generator) -> np.ndarray:
        """0/1 step masks, `shape + (2, length)` float32: one crop per pair, one window per segment."""
        if not 0 <= self.max_cut < length:
            raise ValueError(f"a crop may leave out 0 to {length - 1} of {length} steps, not {self.max_cut}")
        kept = rng.integers(length - self.max_cut, length + 1, size=shape)[..., None]
        starts = rng.integers(0, length - kept + 1, size=(*shape, 2))
        steps = np.arange(length)
        return ((steps >= starts[..., None]) & (steps < (starts + kept)[..., None])).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class PseudoLabels:
    """SURF's semi-supervised reward learning: unlabelled pairs the members are confident about,
    with each member's own hard label, added to every minibatch.

    As in SURF's reference, for each member: P = its Bradley-Terry preference on the uncropped
    pair (no gradient); the pair counts where max(P, 1 - P) >= `threshold`, with the label
    `P > 0.5`; the loss is `weight * mean(mask * cross-entropy)` over all `ratio * batch` drawn
    pairs (FixMatch's normalisation), on a crop of the pair when cropping is on. SURF cycles
    through a shuffled pool; here each member draws its pairs uniformly with replacement.
    """

    obs0: np.ndarray
    """Observations of the left segments, (U, H, obs_dim) float32."""
    act0: np.ndarray
    """Actions of the left segments, (U, H, act_dim) float32."""
    obs1: np.ndarray
    """Observations of the right segments, (U, H, obs_dim) float32."""
    act1: np.ndarray
    """Actions of the right segments, (U, H, act_dim) float32."""
    threshold: float = 0.99
    """A member's confidence needed for a pseudo-label (SURF's tau for MetaWorld)."""
    ratio: int = 4
    """Unlabelled pairs per labelled pair in a minibatch (SURF's mu)."""
    weight: float = 1.0
    """Weight of the pseudo-label loss (SURF's lambda_u)."""

    def __post_init__(self) -> None:
        check_array("obs0", self.obs0, 3, np.float32)
        check_array("act0", self.act0, 3, np.float32, shape=self.obs0.shape[:2])
        check_array("obs1", self.obs1, 3, np.float32, shape=self.obs0.shape)
        check_array("act1", self.act1, 3, np.float32, shape=self.act0.shape)

    def __len__(self) -> int:
        return len(self.obs0)


def pseudo_label_loss(
    confident_returns: tuple[torch.Tensor, torch.Tensor],
    trained_returns: tuple[torch.Tensor, torch.Tensor],
    threshold: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per member, the masked pseudo-label cross-entropy and the share of pairs that were confident.

    Args:
        confident_returns: (returns0, returns1), each (M, U), on which the labels are decided
            (uncropped, without gradient).
        trained_returns: (returns0, returns1), each (M, U), that the loss trains (maybe cropped).
        threshold: The confidence a pair needs.
    """
    with torch.no_grad():
        p = preference_probability(*confident_returns)
        mask = (torch.maximum(p, 1 - p) >= threshold).float()
        hard = (p > 0.5).float()
    logits = trained_returns[1] - trained_returns[0]
    loss = F.binary_cross_entropy_with_logits(logits, hard, reduction="none")
    return (loss * mask).mean(-1), mask.mean(-1)


def _per_pair(name: str, values: np.ndarray, n: int) -> np.ndarray:
    """`values` checked to be one finite, non-negative number per labelled pair."""
    values = np.asarray(values, np.float32)
    if values.shape != (n,) or not np.all(np.isfinite(values)) or np.any(values < 0):
        raise ValueError(f"{name} must hold one finite, non-negative number per labelled pair ({n})")
    return values


def member_permutations(n_members: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """An independent random order of `range(n)` for each member, (n_members, n) int64."""
    return rng.permuted(np.broadcast_to(np.arange(n), (n_members, n)), axis=1)


class EnsembleMLP(nn.Module):
    """`n_members` MLPs of equal shape, run together: weights are stacked as (members, in, out)."""

    def __init__(
        self,
        in_dim: int,
        n_members: int,
        hidden: int,
        n_layers: int,
        generator: torch.Generator,
        negative_slope: float = 0.01,
    ) -> None:
        super().__init__()
        dims = [in_dim, *([hidden] * n_layers), 1]
        self.n_members = n_members
        self.negative_slope = negative_slope
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(dims):
            self.weights.append(nn.Parameter(torch.empty(n_members, fan_in, fan_out)))
            self.biases.append(nn.Parameter(torch.empty(n_members, 1, fan_out)))
        self.reset_parameters(generator)

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator) -> None:
        """Draw every weight afresh: nn.Linear's default initialisation, from `generator`."""
        for w, b in zip(self.weights, self.biases, strict=True):
            bound = 1.0 / math.sqrt(w.shape[1])
            w.copy_(torch.empty(w.shape).uniform_(-bound, bound, generator=generator))
            b.copy_(torch.empty(b.shape).uniform_(-bound, bound, generator=generator))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Rewards in (-1, 1) of B inputs.

        Args:
            x: (B, in_dim), shared by all members, or (members, B, in_dim), one batch per member.

        Returns:
            (members, B).
        """
        h = x.expand(self.n_members, *x.shape) if x.dim() == 2 else x
        members, rows, _ = h.shape
        split = _row_split(members, rows, h.device)
        h = h.reshape(members * split, rows // split, h.shape[-1])
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(_repeat_members(b, split), h, _repeat_members(w, split))
            if i < last:
                # In place is safe under autograd: leaky ReLU's backward only needs its output's sign.
                h = F.leaky_relu_(h, self.negative_slope)
        return torch.tanh(h.reshape(members, rows))


def _row_split(members: int, rows: int, device: torch.device) -> int:
    """How many row blocks to cut each member's batch into so the CPU's threads share the work evenly.

    A CPU batched matmul gives each thread whole matrices of the batch: 3 members on 2 threads leave
    one thread idle a third of the time (measured: 60 instead of 80 GFLOP/s on 2 cores). Cutting
    each member's rows in `split` blocks makes the batch a multiple of the thread count.
    """
    if device.type != "cpu":
        return 1
    threads = torch.get_num_threads()
    split = threads // math.gcd(members, threads)
    return split if rows % split == 0 else 1


def _repeat_members(param: torch.Tensor, split: int) -> torch.Tensor:
    """A member-stacked parameter repeated for each of its members' row blocks."""
    return param if split == 1 else param.repeat_interleave(split, dim=0)


@dataclasses.dataclass(frozen=True)
class _Pairs:
    """Pairs as tensors (N, 2, H, dim), so one gather and one forward pass serve both sides."""

    obs: torch.Tensor
    act: torch.Tensor

    @classmethod
    def of(
        cls, ensemble: RewardEnsemble, obs0: np.ndarray, act0: np.ndarray, obs1: np.ndarray, act1: np.ndarray
    ) -> _Pairs:
        t = ensemble._tensor
        return cls(torch.stack([t(obs0), t(obs1)], dim=1), torch.stack([t(act0), t(act1)], dim=1))


@dataclasses.dataclass(frozen=True)
class _Extras:
    """What a training adds to the plain Bradley-Terry fit: crops and pseudo-labelled pairs."""

    crop: TemporalCrop | None
    pseudo: PseudoLabels | None
    pool: _Pairs | None
    rng: np.random.Generator
    eps: torch.Tensor | None = None
    """Each labelled pair's chance of a wrong label, (N,), for the noisy Bradley-Terry loss."""
    weight: torch.Tensor | None = None
    """Each labelled pair's loss weight, (N,)."""

    def crop_mask(
        self, ensemble: RewardEnsemble, shape: tuple[int, ...], pairs: _Pairs
    ) -> torch.Tensor | None:
        """Step masks (shape, 2, H) of fresh crops, or None without cropping."""
        if self.crop is None:
            return None
        return ensemble._tensor(self.crop.masks(tuple(shape), pairs.obs.shape[2], self.rng))


class RewardEnsemble:
    """The learned reward: an ensemble of MLPs (obs, act) -> r in (-1, 1), with its optimiser.

    Args:
        obs_dim: Observation size.
        act_dim: Action size (the methods take actions whether or not the members read them).
        n_members: Ensemble size (3 in PEBBLE and RUNE).
        hidden: Hidden units per layer.
        n_layers: Hidden layers.
        lr: Adam learning rate.
        device: Where the weights live and the maths runs.
        generator: Draws the initial weights (on the CPU, so a seed gives the same network on any
            device); None means a generator seeded with 0.
        actions: The members read the action beside the observation (PEBBLE's r(s, a)); False
            gives r(s), the action left out.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        n_members: int = 3,
        hidden: int = 256,
        n_layers: int = 3,
        lr: float = 3e-4,
        device: torch.device = torch.device("cpu"),  # noqa: B008 (an immutable default)
        generator: torch.Generator | None = None,
        actions: bool = True,
    ) -> None:
        generator = generator if generator is not None else torch.Generator().manual_seed(0)
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.actions = actions
        self.n_members = n_members
        self.device = device
        in_dim = obs_dim + act_dim if actions else obs_dim
        self.net = EnsembleMLP(in_dim, n_members, hidden, n_layers, generator).to(device)
        self.lr = lr
        # One Adam over the stacked weights updates each member exactly as its own Adam would:
        # Adam is elementwise, and the summed loss gives each member only its own gradient.
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=lr)

    def reinitialise(self, generator: torch.Generator) -> None:
        """Start over: fresh weights drawn from `generator`, and an optimiser with no history."""
        self.net.reset_parameters(generator)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=self.lr)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Every member's reward for each step: (..., obs_dim), (..., act_dim) -> (n_members, ...)."""
        x = self._inputs(obs, act)
        return self.net(x.reshape(-1, x.shape[-1])).reshape(self.n_members, *x.shape[:-1])

    def _member_returns(
        self, obs: torch.Tensor, act: torch.Tensor, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Segment returns, a batch per member: (M, ..., H, obs_dim), (M, ..., H, act_dim) -> (M, ...).

        `mask`, (M, ..., H), keeps only some steps of each segment (a temporal crop).
        """
        x = self._inputs(obs, act)
        rewards = self.net(x.reshape(self.n_members, -1, x.shape[-1])).reshape(x.shape[:-1])
        return (rewards if mask is None else rewards * mask).sum(-1)

    def _inputs(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """What the members read of each step: the observation and, unless left out, the action."""
        return torch.cat([obs, act], dim=-1) if self.actions else obs

    @torch.inference_mode()
    def predict(
        self, obs: np.ndarray, act: np.ndarray, chunk_size: int = PREDICT_CHUNK
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ensemble mean and population std (ddof 0) of the reward of each step, as float32.

        Args:
            obs: (N, obs_dim) observations.
            act: (N, act_dim) actions.
            chunk_size: Steps per forward pass.

        Returns:
            `(mean, std)`, each (N,): RUNE's extrinsic and intrinsic rewards.
        """
        n = len(obs)
        mean, std = np.empty(n, np.float32), np.empty(n, np.float32)
        for start in range(0, n, chunk_size):
            stop = min(start + chunk_size, n)
            rewards = self.forward(self._tensor(obs[start:stop]), self._tensor(act[start:stop]))
            chunk_std, chunk_mean = torch.std_mean(rewards, dim=0, correction=0)
            mean[start:stop] = chunk_mean.cpu().numpy()
            std[start:stop] = chunk_std.cpu().numpy()
        return mean, std

    def accuracy(self, pairs: TrainingPairs) -> float:
        """Fraction of the decisive pairs (label 0 or 1) whose mean preference over the members falls
        on the labelled side; NaN when none is decisive."""
        decisive = pairs.label != 0.5
        if not decisive.any():
            return float("nan")
        mean_pref = self.preference_probs(pairs.obs0, pairs.act0, pairs.obs1, pairs.act1).mean(0)
        return float(np.mean((mean_pref[decisive] > 0.5) == (pairs.label[decisive] > 0.5)))

    @torch.inference_mode()
    def preference_probs(
        self,
        obs0: np.ndarray,
        act0: np.ndarray,
        obs1: np.ndarray,
        act1: np.ndarray,
        chunk_size: int = PREDICT_CHUNK,
    ) -> np.ndarray:
        """Each member's P[segment 1 preferred] for N pairs of (N, H, dim) segments: (n_members, N)."""
        n, h = obs0.shape[:2]
        pairs = max(1, chunk_size // (2 * h))
        probs = np.empty((self.n_members, n), np.float32)
        for start in range(0, n, pairs):
            chunk = slice(start, min(start + pairs, n))
            # Both sides in one forward pass: (pairs, 2, H, dim) -> returns (members, pairs, 2).
            obs = torch.stack([self._tensor(obs0[chunk]), self._tensor(obs1[chunk])], dim=1)
            act = torch.stack([self._tensor(act0[chunk]), self._tensor(act1[chunk])], dim=1)
            returns = self.forward(obs, act).sum(-1)
            probs[:, chunk] = preference_probability(returns[..., 0], returns[..., 1]).cpu().numpy()
        return probs

    def train(
        self,
        dataset: LabelledPairs,
        epochs: int,
        batch_size: int = 128,
        accuracy_stop: float = 0.97,
        *,
        rng: np.random.Generator,
        crop: TemporalCrop | None = None,
        unlabelled: PseudoLabels | None = None,
        eps: np.ndarray | None = None,
        weight: np.ndarray | None = None,
    ) -> RewardTrainStats:
        """Fit every member to the labelled set, each member with its own shuffling of it.

        Args:
            dataset: The labelled pairs (all of them, not only the new session's).
            epochs: Most passes over the labelled set (10 per feedback session in B-Pref's MetaWorld).
            batch_size: Pairs per minibatch per member.
            accuracy_stop: Stop after an epoch whose training accuracy, averaged over members,
                reaches this (B-Pref's 0.97).
            rng: Draws each member's order of the labelled set every epoch (and the crops and
                unlabelled pairs).
            crop: Train on temporal crops of the pairs (SURF); None trains on whole segments.
            unlabelled: Pairs to pseudo-label (SURF); None or empty: labelled pairs only.
            eps: Per labelled pair, its labeller's chance of a wrong answer (`--reliability
                model`): the loss models the label as Bradley-Terry flipped that often.
            weight: Per labelled pair, its loss weight (`--reliability weight`).
        """
        n = len(dataset.label)
        if n == 0:
            raise ValueError("cannot train on an empty labelled set")
        labelled = _Pairs.of(self, dataset.obs0, dataset.act0, dataset.obs1, dataset.act1)
        labels = self._tensor(dataset.label)
        pool = None if unlabelled is None or len(unlabelled) == 0 else unlabelled
        extra = _Extras(
            crop=crop,
            pseudo=pool,
            pool=None if pool is None else _Pairs.of(self, pool.obs0, pool.act0, pool.obs1, pool.act1),
            rng=rng,
            eps=None if eps is None else self._tensor(_per_pair("eps", eps, n)),
            weight=None if weight is None else self._tensor(_per_pair("weight", weight, n)),
        )
        loss, accuracy = np.full(self.n_members, np.nan), np.full(self.n_members, np.nan)
        confident = np.full(self.n_members, np.nan)
        run = 0
        while run < epochs:
            order = torch.from_numpy(member_permutations(self.n_members, n, rng)).to(self.device)
            loss, accuracy, confident = self._train_epoch(labelled, labels, order, batch_size, extra)
            run += 1
            if np.mean(accuracy) >= accuracy_stop:
                break
        return RewardTrainStats(
            loss=tuple(loss.tolist()),
            accuracy=tuple(accuracy.tolist()),
            epochs=run,
            n_labels=n,
            pseudo_confident=float(np.mean(confident)) if pool is not None else None,
        )

    def _train_epoch(
        self, pairs: _Pairs, labels: torch.Tensor, order: torch.Tensor, batch_size: int, extra: _Extras
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One pass over the pairs in each member's `order`, (members, N): per-member loss, accuracy
        and share of confident unlabelled pairs (NaN without any)."""
        n = order.shape[1]
        loss_sum = torch.zeros(self.n_members, device=self.device)
        correct = torch.zeros(self.n_members, dtype=torch.int64, device=self.device)
        decisive = torch.zeros(self.n_members, dtype=torch.int64, device=self.device)
        confident, batches = torch.zeros(self.n_members, device=self.device), 0
        for start in range(0, n, batch_size):
            index = order[:, start : start + batch_size]
            returns = self._member_returns(
                pairs.obs[index], pairs.act[index], extra.crop_mask(self, index.shape, pairs)
            )
            returns0, returns1, target = returns[..., 0], returns[..., 1], labels[index]
            member_loss = bradley_terry_loss(
                returns0,
                returns1,
                target,
                None if extra.eps is None else extra.eps[index],
                None if extra.weight is None else extra.weight[index],
            )
            total = member_loss.sum()
            if extra.pool is not None and extra.pseudo is not None:
                pseudo_loss, confident_share = self._pseudo_loss(extra, index.shape[1])
                total = total + extra.pseudo.weight * pseudo_loss.sum()
                confident += confident_share
            batches += 1
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            self.optimizer.step()
            with torch.no_grad():
                is_decisive = target != 0.5
                loss_sum += member_loss * index.shape[1]
                correct += (((returns1 > returns0) == (target > 0.5)) & is_decisive).sum(-1)
                decisive += is_decisive.sum(-1)
        with np.errstate(invalid="ignore"):  # 0 / 0 when every label is `equal`: NaN, as documented
            accuracy = correct.cpu().numpy() / decisive.cpu().numpy()
        shares = (
            confident.cpu().numpy() / batches if extra.pool is not None else np.full(self.n_members, np.nan)
        )
        return loss_sum.cpu().numpy().astype(np.float64) / n, accuracy, shares

    def _pseudo_loss(self, extra: _Extras, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Each member's pseudo-label loss on `ratio * batch` unlabelled pairs it draws, and the
        share of them it was confident about."""
        assert extra.pool is not None and extra.pseudo is not None
        pool = extra.pool
        draw = extra.rng.integers(0, len(pool.obs), size=(self.n_members, extra.pseudo.ratio * batch))
        index = torch.from_numpy(draw).to(self.device)
        obs, act = pool.obs[index], pool.act[index]
        with torch.no_grad():
            whole = self._member_returns(obs, act)
        trained = self._member_returns(obs, act, extra.crop_mask(self, index.shape, pool))
        return pseudo_label_loss(
            (whole[..., 0], whole[..., 1]), (trained[..., 0], trained[..., 1]), extra.pseudo.threshold
        )

    # torch's state dicts hold the live tensors, and `Optimizer.load_state_dict` adopts the tensors
    # it is given: without the copies below, a checkpoint held in memory would change as training
    # goes on, and two ensembles loaded from one state would step the same Adam moments.

    def state_dict(self) -> dict[str, Any]:
        """A snapshot of the weights and the optimiser state, for a checkpoint."""
        return copy.deepcopy({"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict()})

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` returned (copying it: the ensemble never shares its state)."""
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        # from_numpy shares memory: no copy when the array is already contiguous float32 on the CPU.
        return torch.from_numpy(np.ascontiguousarray(array, np.float32)).to(self.device)
