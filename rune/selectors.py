"""Which segment pairs to ask about: candidate sampling, and query selectors by name.

A feedback session draws several times more candidate pairs than it will ask (B-Pref's
`large_batch`, 10 in every RUNE MetaWorld run), uniformly from the segments of recent episodes;
a selector then keeps the `n` it ranks highest (B-Pref's `feed_type`). The first session always
selects uniformly: before any labels the reward model's uncertainty means nothing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Protocol

import numpy as np

from rune.types import check_array


@dataclasses.dataclass(frozen=True)
class CandidatePairs:
    """Segment pairs a selector chooses among, with the start slot of each segment."""

    starts0: np.ndarray
    """Start index of each left segment in the step arrays it was cut from, (n,) int64."""
    starts1: np.ndarray
    """Start index of each right segment, (n,) int64."""
    obs0: np.ndarray
    """Observations of the left segments, (n, H, obs_dim) float32."""
    act0: np.ndarray
    """Actions of the left segments, (n, H, act_dim) float32."""
    obs1: np.ndarray
    """Observations of the right segments, (n, H, obs_dim) float32."""
    act1: np.ndarray
    """Actions of the right segments, (n, H, act_dim) float32."""

    def __post_init__(self) -> None:
        check_array("starts0", self.starts0, 1, np.int64)
        check_array("starts1", self.starts1, 1, np.int64, shape=self.starts0.shape)
        check_array("obs0", self.obs0, 3, np.float32)
        check_array("obs1", self.obs1, 3, np.float32, shape=self.obs0.shape)
        check_array("act0", self.act0, 3, np.float32)
        check_array("act1", self.act1, 3, np.float32, shape=self.act0.shape)
        if (
            not len(self.starts0) == len(self.obs0) == len(self.act0)
            or self.obs0.shape[1] != self.act0.shape[1]
        ):
            raise ValueError(f"pairs disagree on count or length: {self.obs0.shape}, {self.act0.shape}")

    def __len__(self) -> int:
        return len(self.starts0)

    @classmethod
    def gather(
        cls, obs: np.ndarray, act: np.ndarray, starts0: np.ndarray, starts1: np.ndarray, segment_length: int
    ) -> CandidatePairs:
        """Cut the pairs' segments out of (T, dim) step arrays; indices wrap past T as in a ring buffer."""
        steps = np.arange(segment_length)
        index0 = (starts0[:, None] + steps) % len(obs)
        index1 = (starts1[:, None] + steps) % len(obs)
        return cls(
            starts0=np.asarray(starts0, np.int64),
            starts1=np.asarray(starts1, np.int64),
            obs0=np.asarray(obs[index0], np.float32),
            act0=np.asarray(act[index0], np.float32),
            obs1=np.asarray(obs[index1], np.float32),
            act1=np.asarray(act[index1], np.float32),
        )


@dataclasses.dataclass(frozen=True)
class SelectedPairs:
    """The candidates a selector chose, with what the ensemble thought of them."""

    indices: np.ndarray
    """Positions of the chosen pairs in the `CandidatePairs`, (n,) int64, best first."""
    scores: np.ndarray
    """The selector's score of each chosen pair (higher was preferred for asking), (n,) float32."""
    mean_pref: np.ndarray
    """Ensemble mean of P[segment 1 preferred], (n,) float32; 0.5 without a reward model."""
    disagreement: np.ndarray
    """Std (ddof 0) over members of P[segment 1 preferred], (n,) float32; 0 without a reward model."""


class PreferenceModel(Protocol):
    """What selectors need of a reward model (`rune.reward_model.RewardEnsemble` is one)."""

    def preference_probs(
        self, obs0: np.ndarray, act0: np.ndarray, obs1: np.ndarray, act1: np.ndarray
    ) -> np.ndarray:
        """Each member's P[segment 1 preferred] for (n, H, dim) segment pairs: (members, n)."""
        ...


class QuerySelector(Protocol):
    """Chooses which candidate pairs to ask."""

    def select(
        self, candidates: CandidatePairs, n: int, ensemble: PreferenceModel | None, rng: np.random.Generator
    ) -> SelectedPairs:
        """Choose `n` distinct candidates (all of them if there are fewer), best first."""
        ...


def sample_candidates(
    obs: np.ndarray,
    act: np.ndarray,
    starts: np.ndarray,
    segment_length: int,
    n_pairs: int,
    rng: np.random.Generator,
) -> CandidatePairs:
    """Draw `n_pairs` pairs of two different starts, each uniform (with replacement) over `starts`.

    Args:
        obs: (T, obs_dim) observations of the steps the segments are cut from (a replay buffer's).
        act: (T, act_dim) actions of those steps.
        starts: Indices into the step arrays where a whole segment begins, at least two: the
            caller decides which (for example, only the most recent episodes'). A segment that
            runs past the end of the arrays continues at their start, as in a ring buffer.
        segment_length: Steps per segment, H.
        n_pairs: Candidate pairs: queries to ask times the oversampling factor.
        rng: Draws the pairs.
    """
    if len(starts) < 2:
        raise ValueError(f"need at least two segment starts to make a pair, got {len(starts)}")
    first = rng.integers(len(starts), size=n_pairs)
    # An offset in [1, len) makes the second uniform over the other starts, never the first again.
    second = (first + rng.integers(1, len(starts), size=n_pairs)) % len(starts)
    starts = np.asarray(starts, np.int64)
    return CandidatePairs.gather(obs, act, starts[first], starts[second], segment_length)


def top_k(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k highest scores, highest first; ties go to the lower index."""
    return np.argsort(-scores, kind="stable")[:k].astype(np.int64)


def disagreement_score(probs: np.ndarray) -> np.ndarray:
    """Std over members (ddof 0) of P[segment 1 preferred]: (members, n) -> (n,)."""
    return probs.std(axis=0)


def binary_entropy(p: np.ndarray) -> np.ndarray:
    """Entropy in nats of Bernoulli(p); 0 at p = 0 and p = 1."""
    q = np.clip(p, 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = -(q * np.log(q) + (1 - q) * np.log1p(-q))
    return np.nan_to_num(terms, nan=0.0)


def entropy_score(probs: np.ndarray) -> np.ndarray:
    """Mean over members of each member's binary entropy of P[segment 1 preferred]: (members, n) -> (n,).

    B-Pref's `entropy` (`get_entropy`): each member's uncertainty, averaged, so pairs the members
    are each unsure about rank first, not pairs on which confident members disagree.
    """
    return binary_entropy(probs).mean(axis=0)


def entropy_of_mean_score(probs: np.ndarray) -> np.ndarray:
    """Binary entropy of the ensemble mean of P[segment 1 preferred]: (members, n) -> (n,).

    The ensemble's total predictive uncertainty: high where members are unsure and also where
    they confidently disagree (it is the mean member entropy plus their mutual information).
    """
    return binary_entropy(probs.mean(axis=0))


def _selected(indices: np.ndarray, scores: np.ndarray, probs: np.ndarray | None) -> SelectedPairs:
    """Package a choice; `probs` are the chosen pairs' (members, n) preferences, if there is a model."""
    n = len(indices)
    return SelectedPairs(
        indices=np.asarray(indices, np.int64),
        scores=np.asarray(scores, np.float32),
        mean_pref=np.full(n, 0.5, np.float32) if probs is None else probs.mean(axis=0).astype(np.float32),
        disagreement=np.zeros(n, np.float32) if probs is None else probs.std(axis=0).astype(np.float32),
    )


def _probs(
    candidates: CandidatePairs, ensemble: PreferenceModel, indices: np.ndarray | None = None
) -> np.ndarray:
    """The ensemble's (members, n) preferences for all candidates, or those at `indices`."""
    c = candidates
    arrays = [c.obs0, c.act0, c.obs1, c.act1]
    if indices is not None:
        arrays = [a[indices] for a in arrays]
    return ensemble.preference_probs(*arrays)


class UniformSelector:
    """`uniform`: chooses uniformly at random without replacement; every score is 0."""

    def select(
        self, candidates: CandidatePairs, n: int, ensemble: PreferenceModel | None, rng: np.random.Generator
    ) -> SelectedPairs:
        indices = rng.choice(len(candidates), size=min(n, len(candidates)), replace=False)
        probs = None if ensemble is None else _probs(candidates, ensemble, indices)
        return _selected(indices, np.zeros(len(indices)), probs)


@dataclasses.dataclass(frozen=True)
class TopScoreSelector:
    """Chooses the candidates an uncertainty score of the ensemble's preferences ranks highest."""

    score: Callable[[np.ndarray], np.ndarray]
    """Maps each member's P[segment 1 preferred], (members, n), to one score per candidate, (n,)."""

    def select(
        self, candidates: CandidatePairs, n: int, ensemble: PreferenceModel | None, rng: np.random.Generator
    ) -> SelectedPairs:
        if ensemble is None:
            raise ValueError(
                "an uncertainty selector needs a reward model: use `uniform` before there is one"
            )
        probs = _probs(candidates, ensemble)
        scores = self.score(probs)
        indices = top_k(scores, n)
        return _selected(indices, scores[indices], probs[:, indices])


class PolicyAlignedSelector(UniformSelector):
    """`policy-aligned` (QPA, Hu et al. 2024): uniform among segments of the policy's own recent
    behaviour, the last `--aligned-episodes` episodes rather than the last `--candidate-episodes`.

    QPA's reference keeps a FIFO of the last N complete episodes (30 on drawer-open and
    door-unlock, 60 on door-open) and draws each segment of a pair from an independent episode
    and offset, with no scoring. Here the window is chosen by `FeedbackLoop.ask` (it knows the
    run's options) and the pairs come from `sample_candidates` as for every selector: segments
    of two different starts, so a pair never compares a segment with itself, and the episode in
    progress may contribute (QPA leaves it out).
    """


SELECTORS: dict[str, QuerySelector] = {
    "uniform": UniformSelector(),
    "policy-aligned": PolicyAlignedSelector(),
    "disagreement": TopScoreSelector(disagreement_score),
    "entropy": TopScoreSelector(entropy_score),
    "entropy-of-mean": TopScoreSelector(entropy_of_mean_score),
}
"""Query selectors by name; adding one is one scoring function and one line here."""


def make_selector(name: str) -> QuerySelector:
    """The selector registered as `name`."""
    if name not in SELECTORS:
        raise ValueError(f"unknown selector {name!r}: choose one of {', '.join(SELECTORS)}")
    return SELECTORS[name]


def selector_for_session(name: str, session: int) -> str:
    """The selector a feedback session uses: `uniform` for session 0, the configured one after."""
    make_selector(name)  # An unknown name fails at session 0 too, not only once labels exist.
    return "uniform" if session == 0 else name
