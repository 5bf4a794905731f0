"""The names of every scalar a run logs, and the log that writes them.

The trainer writes these names; the app's plots, the experiment summary and the scripted teachers
read them. A name lives here once, so a reader and the writer cannot drift apart.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping
from pathlib import Path

from rune.store import Store

EVAL_SUCCESS = "eval/success_rate"
"""Fraction of the deterministic evaluation episodes that ever succeeded (not logged for a task
without a success flag: readers show `EVAL_RETURN` instead)."""
EVAL_RETURN = "eval/return"
"""Mean true return of the deterministic evaluation episodes."""
TRAIN_RETURN = "train/return"
"""True return of a training episode, logged when it ends."""
TRAIN_SUCCESS = "train/success"
"""Whether a training episode ever succeeded (0 or 1), logged when it ends."""
LABELS = "labels"
"""Labels charged to the budget so far, at each evaluation."""
BETA = "beta"
"""The intrinsic reward's weight beta_t, at each evaluation."""
SAC_ALPHA = "sac/alpha"
"""SAC's temperature after its latest update, at each evaluation."""
SAC_ENTROPY = "sac/entropy"
"""The mean of -log pi over SAC's latest actor batch, at each evaluation (its target is minus the
action size)."""
SECONDS = "time/seconds"
"""Wall seconds the run has taken so far (resumed runs add up their processes), at each evaluation."""
EVAL_SECONDS = "time/eval_seconds"
"""Of `SECONDS`, the part spent evaluating, at each evaluation."""
HELD_SECONDS = "time/held_seconds"
"""Of `SECONDS`, the part training held for labels that trailed the pace (`--hold-behind`), at
each evaluation of a run that holds."""
REWARD_EPIC = "reward/epic"
"""EPIC distance of the learned reward to the true one, at each evaluation after the first labels."""
REWARD_ACCURACY = "reward/accuracy"
"""The reward members' mean training accuracy after a session's reward training."""
REWARD_LOSS = "reward/loss"
"""The members' mean Bradley-Terry loss after a reward training."""
REWARD_EPOCHS = "reward/epochs"
"""Epochs a reward training ran."""
REWARD_PREQUENTIAL_ACCURACY = "reward/prequential_accuracy"
"""The reward model's accuracy on the labels that arrived since its last training, measured before
it trains on them: how well it predicts answers it has not seen."""
REWARD_PREQUENTIAL_LABELS = "reward/prequential_labels"
"""How many new labels the prequential accuracy was measured on."""
REWARD_LABELS = "reward/labels"
"""Labels a reward training learned from."""
REWARD_PSEUDO_CONFIDENT = "reward/pseudo_confident"
"""With `--pseudo-labels`: the share of drawn unlabelled pairs confident enough to be pseudo-labelled."""


def episode_metrics(true_return: float, success: bool | None) -> dict[str, float]:
    """What a finished training episode logs (no success for a task without a success flag)."""
    if success is None:
        return {TRAIN_RETURN: true_return}
    return {TRAIN_RETURN: true_return, TRAIN_SUCCESS: float(success)}


def reward_member_accuracy(member: int) -> str:
    """The name of one reward member's training accuracy."""
    return f"{REWARD_ACCURACY}_{member}"


def ppo_metric(stat: str) -> str:
    """The name of one PPO update statistic (`ppo/approx_kl`, ...)."""
    return f"ppo/{stat}"


class MetricsLog:
    """Scalars into the store (for the app) and into `metrics.csv` (for everyone else)."""

    def __init__(self, store: Store, run_id: str, path: Path) -> None:
        self.store, self.run_id, self.path = store, run_id, path
        if not path.exists():
            path.write_text("step,name,value\n")

    def log(self, step: int, values: Mapping[str, float]) -> None:
        """Record `values` at environment step `step`."""
        self.store.add_metrics(self.run_id, step, values)
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerows([step, name, value] for name, value in values.items())
