"""Query selection: candidate sampling, each selector against a naive top-k, the session rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rune.reward_model import RewardEnsemble
from rune.selectors import (
    SELECTORS,
    CandidatePairs,
    binary_entropy,
    make_selector,
    sample_candidates,
    selector_for_session,
)

OBS_DIM, ACT_DIM, H = 5, 2, 4


class TablePreferences:
    """A stand-in ensemble whose preferences for candidate i are column i of a fixed table.

    Candidate i is recognised by its left segment's first observation, which `candidates` sets to i.
    """

    def __init__(self, probs: np.ndarray) -> None:
        self.probs = probs

    def preference_probs(
        self, obs0: np.ndarray, act0: np.ndarray, obs1: np.ndarray, act1: np.ndarray
    ) -> np.ndarray:
        return self.probs[:, obs0[:, 0, 0].astype(np.int64)]


def candidates(n: int) -> CandidatePairs:
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((n, H, OBS_DIM), dtype=np.float32)
    obs[:, 0, 0] = np.arange(n)
    act = np.zeros((n, H, ACT_DIM), np.float32)
    starts = np.arange(n, dtype=np.int64)
    return CandidatePairs(starts, starts + 1, obs, act, obs.copy(), act.copy())


def naive_top_k(scores: list[float], k: int) -> list[int]:
    return sorted(range(len(scores)), key=lambda i: -scores[i])[:k]


def _entropy(p: float) -> float:
    return -(p * math.log(p) + (1 - p) * math.log(1 - p))


@pytest.mark.parametrize("name", ["disagreement", "entropy", "entropy-of-mean"])
def test_uncertainty_selectors_pick_the_naive_top_k(name: str) -> None:
    rng = np.random.default_rng(1)
    probs = rng.uniform(size=(3, 200))
    if name == "disagreement":
        scores = [float(np.std(probs[:, i])) for i in range(200)]
    elif name == "entropy":  # B-Pref's: each member's entropy, then the mean over members
        scores = [sum(_entropy(p) for p in probs[:, i].tolist()) / 3 for i in range(200)]
    else:
        scores = [_entropy(p) for p in probs.mean(0).tolist()]
    chosen = make_selector(name).select(candidates(200), 20, TablePreferences(probs), rng)
    assert chosen.indices.tolist() == naive_top_k(scores, 20)
    np.testing.assert_allclose(chosen.scores, [scores[i] for i in chosen.indices], rtol=1e-5)
    np.testing.assert_allclose(chosen.mean_pref, probs.mean(0)[chosen.indices], rtol=1e-5)
    np.testing.assert_allclose(chosen.disagreement, probs.std(0)[chosen.indices], rtol=1e-5)


def test_uniform_picks_distinct_candidates_reproducibly() -> None:
    pool = candidates(50)
    first = make_selector("uniform").select(pool, 10, None, np.random.default_rng(4))
    again = make_selector("uniform").select(pool, 10, None, np.random.default_rng(4))
    assert len(set(first.indices.tolist())) == 10 and first.indices.max() < 50
    np.testing.assert_array_equal(first.indices, again.indices)
    assert (first.mean_pref == 0.5).all() and (first.disagreement == 0).all() and (first.scores == 0).all()
    probs = np.random.default_rng(2).uniform(size=(3, 50))
    with_model = make_selector("uniform").select(pool, 10, TablePreferences(probs), np.random.default_rng(4))
    np.testing.assert_allclose(with_model.mean_pref, probs.mean(0)[with_model.indices], rtol=1e-6)


def test_asking_for_more_than_there_are_gives_all_of_them() -> None:
    pool, probs = candidates(5), np.full((2, 5), 0.5)
    for name in SELECTORS:
        chosen = make_selector(name).select(pool, 9, TablePreferences(probs), np.random.default_rng(0))
        assert sorted(chosen.indices.tolist()) == list(range(5))


def test_disagreement_with_a_real_ensemble_ranks_by_member_spread() -> None:
    ensemble = RewardEnsemble(
        OBS_DIM, ACT_DIM, n_members=2, hidden=16, generator=torch.Generator().manual_seed(0)
    )
    pool = candidates(30)
    chosen = make_selector("disagreement").select(pool, 5, ensemble, np.random.default_rng(0))
    spread = ensemble.preference_probs(pool.obs0, pool.act0, pool.obs1, pool.act1).std(0)
    assert chosen.indices.tolist() == naive_top_k(spread.tolist(), 5)


def test_uncertainty_selectors_need_a_reward_model() -> None:
    with pytest.raises(ValueError, match="uniform"):
        make_selector("entropy").select(candidates(4), 2, None, np.random.default_rng(0))


def test_the_first_session_is_uniform() -> None:
    assert selector_for_session("disagreement", 0) == "uniform"
    assert selector_for_session("disagreement", 1) == "disagreement"
    assert selector_for_session("entropy", 7) == "entropy"
    with pytest.raises(ValueError, match="disagreement"):
        selector_for_session("k-center", 0)


def test_binary_entropy_endpoints() -> None:
    np.testing.assert_allclose(binary_entropy(np.array([0.0, 0.5, 1.0])), [0.0, math.log(2), 0.0])


def test_sample_candidates_draws_distinct_starts_from_the_valid_ones() -> None:
    rng = np.random.default_rng(0)
    t = 40
    obs = np.arange(t, dtype=np.float32)[:, None].repeat(OBS_DIM, 1)
    act = -np.arange(t, dtype=np.float32)[:, None].repeat(ACT_DIM, 1)
    starts = np.array([0, 5, 17, 38])  # 38 wraps past the end, as a ring buffer's newest slots do
    pool = sample_candidates(obs, act, starts, H, 500, rng)
    assert len(pool) == 500 and pool.obs0.shape == (500, H, OBS_DIM) and pool.act1.shape == (500, H, ACT_DIM)
    assert set(pool.starts0.tolist()) == set(pool.starts1.tolist()) == set(starts.tolist())
    assert (pool.starts0 != pool.starts1).all()
    expected = (pool.starts1[:, None] + np.arange(H)) % t
    np.testing.assert_array_equal(pool.obs1[:, :, 0], expected)
    np.testing.assert_array_equal(pool.act1[:, :, 0], -expected)
    again = sample_candidates(obs, act, starts, H, 500, np.random.default_rng(0))
    np.testing.assert_array_equal(again.starts0, pool.starts0)
    with pytest.raises(ValueError, match="two"):
        sample_candidates(obs, act, starts[:1], H, 5, rng)


def test_candidate_pairs_reject_mismatched_arrays() -> None:
    pool = candidates(4)
    with pytest.raises(ValueError, match="obs1"):
        CandidatePairs(pool.starts0, pool.starts1, pool.obs0, pool.act0, pool.obs1[:3], pool.act1)
    with pytest.raises(ValueError, match="starts0"):
        CandidatePairs(
            pool.starts0.astype(np.int32), pool.starts1, pool.obs0, pool.act0, pool.obs1, pool.act1
        )
