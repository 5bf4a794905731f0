"""How careful each labeller is: the share of their answers that are wrong, with its uncertainty.

The model is B-Pref's `mistake` teacher, Dawid and Skene's "one-coin" model: each labeller `a`
answers each decisive question (left or right) wrongly with probability `eps_a`, independently of
the pair and of everyone else. `eps = 0` is a perfect labeller, `eps = 0.5` one answering at
random, and `eps` near 1 one who answers the opposite (who misread the question); a labeller who
answers at random a share `rho` of the time has `eps = rho / 2`. Answered
this way, P[right] = eps + (1 - 2 eps) * P_BT[right]: the flip model and the mixture of
Bradley-Terry and a uniform answer at weight `2 eps` are one and the same (`rune.reward_model`
trains with it under `--reliability model`).

The truth is unknown, so `eps` is learnt from what the answers share:

- agreement with other labellers on the pairs both answered (`--overlap`),
- agreement with oneself on a pair asked again later (`--repeat`),
- gold pairs whose true preference is known (`--gold`),
- the reward model's prediction of the pair, made when it was asked, before any label on it
  existed (held out), used where the model was confident; the model is one more rater, its own
  `eps` estimated alongside.

The posterior over every rater's `eps` and every pair's true preference is sampled by Gibbs
sampling (numpy only): given the true preferences each `eps` has a Beta posterior, and given the
`eps`s each pair's truth is a coin whose log-odds sum the raters' votes, each weighted by
log((1 - eps) / eps). The model has one symmetry, everyone wrong about everything (every `eps`
mirrored to `1 - eps`, every truth flipped); the prior, which puts most of its weight below 0.5,
and a chain that starts from every rater at the prior's mean keep it in the mode where most
raters are better than a coin, so a lone labeller who answers the opposite shows as `eps` near 1.
A pair answered once tells nothing about anyone and is left out. Without overlap or gold, a
labeller is compared with the model alone, and the split of their disagreement between the two
rests on the prior: the interval stays wide, as it should.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection, Iterable, Sequence
from typing import Literal

import numpy as np

from rune.store.records import CHECK_KINDS, CheckKind

ReliabilityMode = Literal["off", "weight", "model"]
"""How reward training uses the estimates: not at all, weighting each label by its labeller's
information `(1 - 2 eps)^2`, or modelling each label as Bradley-Terry flipped with probability eps."""

MODEL_RATER = "\x00reward model"
"""The name the reward model's predictions go by among the raters: it starts with a control
character, which no labeller's name keeps (`rune.store.clean_annotator`)."""

MODEL_MARGIN = 0.1
"""The model's prediction counts as an answer only where it leaves P[right] 0.5 by at least this."""

PRIOR = (1.0, 3.0)
"""Beta prior on every rater's `eps`: mean 0.25, seven eighths of its weight below 0.5."""

INTERVAL = 0.9
"""Probability inside the reported credible interval."""

SWEEPS, BURN_IN = 600, 100
"""Gibbs sweeps in all, and the first ones left out of the posterior."""


@dataclasses.dataclass(frozen=True)
class LabelRecord:
    """One label as the reliability model reads it, turned to its pair's original orientation."""

    pair: int
    """The pair: the query first asked (a check's `copy_of`)."""
    annotator: str
    """Who answered."""
    value: float | None
    """P[right better] in the original orientation: 0, 0.5 or 1; None for a skip."""
    seconds: float
    """Time taken to answer (NaN if unknown)."""
    model_pref: float
    """The reward model's mean P[right better] when the pair was first asked, in the original
    orientation; 0.5 before any model."""
    truth: float | None = None
    """The pair's true preference (a gold pair: 0 or 1); None if unknown."""
    check: CheckKind | None = None
    """The check this label answered; None for the pair's first asking."""

    def __post_init__(self) -> None:
        if self.value not in (None, 0.0, 0.5, 1.0):
            raise ValueError(f"a label's value is 0, 0.5, 1 or None, got {self.value}")
        if self.truth not in (None, 0.0, 1.0):
            raise ValueError(f"a gold pair's truth is 0 or 1, got {self.truth}")
        if self.check is not None and self.check not in CHECK_KINDS:
            raise ValueError(f"check must be one of {', '.join(CHECK_KINDS)} or None, got {self.check!r}")

    @property
    def decisive(self) -> bool:
        """A left or right answer: the only kind that can be right or wrong."""
        return self.value in (0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class Rate:
    """How often one kind of comparison agreed."""

    agreed: int
    """Comparisons that agreed."""
    compared: int
    """Comparisons made (decisive answers on both sides)."""

    @property
    def rate(self) -> float | None:
        """The share that agreed; None before any comparison."""
        return self.agreed / self.compared if self.compared else None


@dataclasses.dataclass(frozen=True)
class LabellerReliability:
    """What the labels say of one labeller."""

    annotator: str
    """The labeller's name."""
    labels: int
    """Labels given, skips and checks included."""
    decisive: int
    """Of those, left or right answers."""
    others: Rate
    """Agreement with other labellers on the pairs both answered."""
    repeats: Rate
    """Agreement with their own earlier answer on pairs asked again."""
    gold: Rate
    """Agreement with the truth on gold pairs."""
    model: Rate
    """Agreement with the reward model's held-out, confident predictions."""
    eps: float
    """Posterior mean of the share of wrong answers."""
    eps_low: float
    """Lower end of the `INTERVAL` credible interval of `eps`."""
    eps_high: float
    """Upper end of it."""
    weight: float
    """Posterior mean of `(1 - 2 eps)^2` where eps < 0.5, else 0: the information a label carries
    relative to a perfect labeller's, the weight `--reliability weight` gives it. A labeller who
    answers the opposite carries information too, but only the flip of `--reliability model`
    uses it; a weight would teach their labels as given."""
    median_seconds: float
    """Median time taken per answer; NaN if unknown."""
    excluded: bool = False
    """The operator excluded this labeller's labels from training."""

    @property
    def reliability(self) -> float:
        """1 - eps: the share of right answers."""
        return 1.0 - self.eps


@dataclasses.dataclass(frozen=True)
class Estimate:
    """Every labeller's reliability and the reward model's, from one set of labels."""

    labellers: tuple[LabellerReliability, ...]
    """One per labeller with a label, by name."""
    model_eps: float | None
    """Posterior mean of the reward model's own share of wrong predictions; None if it made none."""

    def get(self, annotator: str) -> LabellerReliability | None:
        """The labeller's entry, or None if they gave no label."""
        return next((entry for entry in self.labellers if entry.annotator == annotator), None)

    def of(self, annotator: str) -> tuple[float, float]:
        """(eps, weight) of a labeller; a labeller unknown here counts as the prior's mean."""
        entry = self.get(annotator)
        if entry is None:
            prior_eps = PRIOR[0] / (PRIOR[0] + PRIOR[1])
            return prior_eps, (1.0 - 2.0 * prior_eps) ** 2
        return entry.eps, entry.weight


@dataclasses.dataclass(frozen=True)
class Observations:
    """The decisive answers as arrays: rater i said `right[k]` about pair `pair[k]`."""

    pair: np.ndarray
    """Index of the pair among `truth`'s, (K,) int64."""
    rater: np.ndarray
    """Index of the rater among the raters' names, (K,) int64."""
    right: np.ndarray
    """The answer: True for right better, (K,) bool."""
    truth: np.ndarray
    """Each pair's known truth (1 right, 0 left) or -1 if unknown, (P,) int8."""
    n_raters: int
    """How many raters there are."""

    def __post_init__(self) -> None:
        if not len(self.pair) == len(self.rater) == len(self.right):
            raise ValueError("pair, rater and right must have one entry per answer")


def observations(records: Sequence[LabelRecord], raters: Sequence[str]) -> Observations:
    """The informative decisive answers of `records` by `raters` (the last may be `MODEL_RATER`).

    The model answers once per pair, where it was confident. A pair answered by a single rater
    once and without a known truth is left out: it cannot tell anyone's answers right from wrong.
    """
    index = {name: i for i, name in enumerate(raters)}
    answers: dict[int, list[tuple[int, bool]]] = {}
    truths = {r.pair: r.truth for r in records if r.truth is not None}
    for record in records:
        if record.decisive and record.annotator in index and record.annotator != MODEL_RATER:
            answers.setdefault(record.pair, []).append((index[record.annotator], record.value == 1.0))
    if MODEL_RATER in index:
        for pair, right in _model_votes(records).items():
            answers.setdefault(pair, []).append((index[MODEL_RATER], right))
    kept = [p for p, votes in answers.items() if len(votes) + (p in truths) >= 2]
    rows = [(k, r, right) for k, p in enumerate(kept) for r, right in answers.get(p, [])]
    return Observations(
        pair=np.array([row[0] for row in rows], np.int64),
        rater=np.array([row[1] for row in rows], np.int64),
        right=np.array([row[2] for row in rows], bool),
        truth=np.array([int(truths.get(p, -1)) for p in kept], np.int8),
        n_raters=len(raters),
    )


def _model_votes(records: Iterable[LabelRecord]) -> dict[int, bool]:
    """The model's confident prediction per pair."""
    return {r.pair: r.model_pref > 0.5 for r in records if abs(r.model_pref - 0.5) >= MODEL_MARGIN}


def gibbs_eps(obs: Observations, rng: np.random.Generator, sweeps: int = SWEEPS) -> np.ndarray:
    """Posterior draws of every rater's `eps`, (sweeps - BURN_IN, n_raters) float64.

    Args:
        obs: The answers.
        rng: Draws the chain.
        sweeps: Gibbs sweeps, `BURN_IN` of them left out.
    """
    n_pairs, n_raters = len(obs.truth), obs.n_raters
    known = obs.truth >= 0
    a, b = PRIOR
    eps = np.full(n_raters, a / (a + b))
    draws = np.empty((max(0, sweeps - BURN_IN), n_raters))
    answered = np.bincount(obs.rater, minlength=n_raters).astype(np.float64)
    for sweep in range(sweeps):
        clipped = np.clip(eps, 1e-4, 1.0 - 1e-4)
        vote = np.log1p(-clipped) - np.log(clipped)
        log_odds = np.bincount(obs.pair, np.where(obs.right, vote[obs.rater], -vote[obs.rater]), n_pairs)
        truth = rng.random(n_pairs) < 0.5 * (1.0 + np.tanh(0.5 * log_odds))  # sigmoid
        truth[known] = obs.truth[known] == 1
        wrong = np.bincount(obs.rater, obs.right != truth[obs.pair], n_raters)
        eps = rng.beta(a + wrong, b + answered - wrong)
        if sweep >= BURN_IN:
            draws[sweep - BURN_IN] = eps
    return draws


def _rates(records: Sequence[LabelRecord], model_votes: dict[int, bool]) -> dict[str, dict[str, Rate]]:
    """Each labeller's raw agreement with others, with themselves, with gold and with the model."""
    by_pair: dict[int, list[LabelRecord]] = {}
    for record in records:
        if record.decisive:
            by_pair.setdefault(record.pair, []).append(record)
    counts: dict[str, dict[str, list[int]]] = {}

    def count(name: str, kind: str, agreed: bool) -> None:
        tally = counts.setdefault(name, {}).setdefault(kind, [0, 0])
        tally[0] += agreed
        tally[1] += 1

    for pair, answers in by_pair.items():
        for i, one in enumerate(answers):
            for other in answers[:i] + answers[i + 1 :]:
                kind = "repeats" if other.annotator == one.annotator else "others"
                count(one.annotator, kind, one.value == other.value)
            if one.truth is not None:
                count(one.annotator, "gold", one.value == one.truth)
            if pair in model_votes:
                count(one.annotator, "model", (one.value == 1.0) == model_votes[pair])
    # Each repeat pair was counted from both of its answers: once per comparison is what is meant.
    rates: dict[str, dict[str, Rate]] = {}
    for name, kinds in counts.items():
        rates[name] = {}
        for kind, (agreed, compared) in kinds.items():
            halve = 2 if kind == "repeats" else 1
            rates[name][kind] = Rate(agreed // halve, compared // halve)
    return rates


def estimate(
    records: Sequence[LabelRecord],
    rng: np.random.Generator,
    excluded: Collection[str] = (),
    sweeps: int = SWEEPS,
) -> Estimate:
    """Every labeller's reliability from their labels (`LabelRecord`s of one run).

    Args:
        records: The run's labels, checks and skips included.
        rng: Draws the Gibbs chain (seed it for a repeatable estimate).
        excluded: Labellers the operator excluded from training (they are estimated all the same).
        sweeps: Gibbs sweeps.
    """
    names = sorted({r.annotator for r in records})
    model_votes = _model_votes(records)
    raters = [*names, MODEL_RATER]
    obs = observations(records, raters)
    draws = gibbs_eps(obs, rng, sweeps) if sweeps > BURN_IN else np.full((1, len(raters)), np.nan)
    rates = _rates(records, model_votes)
    tail = (1.0 - INTERVAL) / 2
    low, high = np.quantile(draws, [tail, 1.0 - tail], axis=0)
    entries = []
    for i, name in enumerate(names):
        own = [r for r in records if r.annotator == name]
        seconds = [r.seconds for r in own if math.isfinite(r.seconds)]
        kinds = rates.get(name, {})
        entries.append(
            LabellerReliability(
                annotator=name,
                labels=len(own),
                decisive=sum(r.decisive for r in own),
                others=kinds.get("others", Rate(0, 0)),
                repeats=kinds.get("repeats", Rate(0, 0)),
                gold=kinds.get("gold", Rate(0, 0)),
                model=kinds.get("model", Rate(0, 0)),
                eps=float(draws[:, i].mean()),
                eps_low=float(low[i]),
                eps_high=float(high[i]),
                weight=float(np.mean(np.where(draws[:, i] < 0.5, (1.0 - 2.0 * draws[:, i]) ** 2, 0.0))),
                median_seconds=float(np.median(seconds)) if seconds else math.nan,
                excluded=name in excluded,
            )
        )
    model_answered = bool(np.any(obs.rater == len(names)))
    return Estimate(tuple(entries), float(draws[:, -1].mean()) if model_answered else None)
