"""Train a reward ensemble offline from an exported preference dataset (`rune fit-reward`).

    rune export runs/door-close-v3-rune-s0 --out door-close.npz
    rune fit-reward door-close.npz --out reward.pt

or from Python: `fit_reward(...)`, then `load_reward("reward.pt").predict(obs, act)`.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch
import tyro

from rune.dataset import DatasetError, load_dataset
from rune.files import atomic_write
from rune.reward_model import RewardEnsemble, RewardTrainStats


@dataclasses.dataclass(frozen=True)
class FitRewardConfig:
    """Fit a reward ensemble to an exported dataset (.npz or .jsonl) and save it."""

    path: tyro.conf.Positional[Path]
    """A dataset written by `rune export`."""
    out: Path = Path("reward.pt")
    """Where to write the ensemble's weights (`torch.load`-able, see `load_reward`)."""
    ensemble_size: int = 3
    """Members of the ensemble."""
    epochs: int = 200
    """Most passes over the training pairs."""
    accuracy_stop: float = 0.97
    """Stop once the members' mean training accuracy reaches this."""
    holdout: float = 0.1
    """Fraction of pairs kept aside to measure accuracy on pairs the model never saw."""
    seed: int = 0
    """Seed of the split, the initial weights and the shuffling."""


@dataclasses.dataclass(frozen=True)
class FitResult:
    """How an offline fit went."""

    train: RewardTrainStats
    """What the training reported."""
    holdout_accuracy: float
    """Fraction of held-out decisive pairs the ensemble mean ranks on the labelled side (NaN: none)."""


def fit_reward(args: FitRewardConfig) -> tuple[RewardEnsemble, FitResult]:
    """Split, train and evaluate an ensemble on the dataset at `args.path`."""
    data = load_dataset(args.path)
    rng = np.random.default_rng(args.seed)
    order = rng.permutation(len(data))
    n_holdout = round(args.holdout * len(data))
    train, held = data.take(order[n_holdout:]), data.take(order[:n_holdout])
    obs_dim, act_dim = data.obs0.shape[-1], data.act0.shape[-1]
    ensemble = RewardEnsemble(
        obs_dim, act_dim, n_members=args.ensemble_size, generator=torch.Generator().manual_seed(args.seed)
    )
    stats = ensemble.train(train, args.epochs, accuracy_stop=args.accuracy_stop, rng=rng)
    return ensemble, FitResult(
        stats, holdout_accuracy(ensemble, held.obs0, held.act0, held.obs1, held.act1, held.label)
    )


def holdout_accuracy(
    ensemble: RewardEnsemble,
    obs0: np.ndarray,
    act0: np.ndarray,
    obs1: np.ndarray,
    act1: np.ndarray,
    label: np.ndarray,
) -> float:
    """Fraction of decisive pairs (label 0 or 1) whose mean preference falls on the labelled side."""
    decisive = label != 0.5
    if not decisive.any():
        return float("nan")
    mean_pref = ensemble.preference_probs(obs0, act0, obs1, act1).mean(0)
    return float(np.mean((mean_pref[decisive] > 0.5) == (label[decisive] > 0.5)))


def save_reward(ensemble: RewardEnsemble, path: Path) -> None:
    """Write the ensemble with the sizes needed to rebuild it."""
    sizes = {"obs_dim": ensemble.obs_dim, "act_dim": ensemble.act_dim, "n_members": ensemble.n_members}
    atomic_write(path, lambda tmp: torch.save({"sizes": sizes, "state": ensemble.state_dict()}, tmp))


def load_reward(path: Path, device: torch.device | None = None) -> RewardEnsemble:
    """Read an ensemble written by `save_reward` (or `rune fit-reward`)."""
    saved = torch.load(path, map_location=device or "cpu", weights_only=True)
    ensemble = RewardEnsemble(**saved["sizes"], device=device or torch.device("cpu"))
    ensemble.load_state_dict(saved["state"])
    return ensemble


def fit_reward_main(args: FitRewardConfig) -> int:
    """`rune fit-reward`: one line of result, or one line of error."""
    try:
        ensemble, result = fit_reward(args)
        save_reward(ensemble, args.out)
    except (DatasetError, ValueError) as error:
        print(f"rune fit-reward: error: {error}", file=sys.stderr)
        return 1
    except OSError as error:
        where = f" ({error.filename})" if error.filename else ""
        print(f"rune fit-reward: error: {error.strerror or error}{where}", file=sys.stderr)
        return 1
    train = result.train
    print(
        f"fitted {train.n_labels} pairs in {train.epochs} epochs: train accuracy "
        f"{np.nanmean(train.accuracy):.3f}, held-out accuracy {result.holdout_accuracy:.3f}; wrote {args.out}"
    )
    return 0
