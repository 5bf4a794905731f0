"""The reliability model against simulated labellers whose share of wrong answers is known."""

from __future__ import annotations

import numpy as np
import pytest

from rune.reliability import LabelRecord, estimate
from teachers.simulated_crowd import simulate

TRUE_EPS = {"ada": 0.05, "bo": 0.1, "cy": 0.4}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_estimates_are_near_the_truth_and_the_careless_labeller_stands_out(seed: int) -> None:
    """900 pairs shared by three labellers at the default 10% overlap and 5% repeats, no gold."""
    rng = np.random.default_rng(seed)
    records = simulate(TRUE_EPS, 900, rng)
    result = estimate(records, np.random.default_rng(seed))
    for name, truth in TRUE_EPS.items():
        entry = result.get(name)
        assert entry is not None
        assert abs(entry.eps - truth) < 0.07, (name, truth, entry)
    careless = result.get("cy")
    assert careless is not None
    careful_high = max(e.eps_high for e in result.labellers if e.annotator != "cy")
    assert careless.eps_low > careful_high
    assert careless.weight < 0.25 < min(e.weight for e in result.labellers if e.annotator != "cy")


def test_coverage_over_many_simulations_is_near_the_nominal_level() -> None:
    """Across 40 small simulated runs the 90% intervals cover the true eps about 90% of the time."""
    covered, total = 0, 0
    for seed in range(40):
        rng = np.random.default_rng(100 + seed)
        eps = {"p": float(rng.uniform(0.02, 0.45)), "q": float(rng.uniform(0.02, 0.45)), "r": 0.1}
        result = estimate(simulate(eps, 300, rng, overlap=0.2, gold=10), rng, sweeps=400)
        for name, truth in eps.items():
            entry = result.get(name)
            assert entry is not None
            covered += entry.eps_low <= truth <= entry.eps_high
            total += 1
    assert 0.78 <= covered / total <= 0.99, covered / total


def test_a_labeller_who_answers_the_opposite_shows_as_eps_near_1_and_gets_no_weight() -> None:
    rng = np.random.default_rng(6)
    records = simulate({"ada": 0.05, "bo": 0.1, "zed": 0.9}, 600, rng, overlap=0.15)
    result = estimate(records, np.random.default_rng(6))
    zed, ada = result.get("zed"), result.get("ada")
    assert zed is not None and ada is not None
    assert zed.eps_low > 0.75 and zed.weight < 0.05
    assert ada.eps_high < 0.2


def test_gold_alone_pins_a_labeller_without_overlap_or_model() -> None:
    rng = np.random.default_rng(3)
    records = simulate({"ada": 0.3}, 200, rng, overlap=0, repeat=0, gold=200, model_confident=0)
    entry = estimate(records, rng).get("ada")
    assert entry is not None and entry.gold.compared == 200
    assert entry.eps_low <= 0.3 <= entry.eps_high
    assert entry.gold.rate == pytest.approx(1 - entry.eps, abs=0.03)


def test_raw_rates_count_each_comparison_once() -> None:
    def record(pair: int, name: str, value: float, check: str | None = None) -> LabelRecord:
        return LabelRecord(pair, name, value, 3.0, 0.5, check=check)  # type: ignore[arg-type]

    records = [
        record(1, "ada", 1.0),
        record(1, "ada", 0.0, "repeat"),
        record(2, "ada", 1.0),
        record(2, "bo", 1.0, "overlap"),
        record(3, "bo", 0.5),
        LabelRecord(4, "bo", None, 3.0, 0.5),
    ]
    result = estimate(records, np.random.default_rng(0), sweeps=200)
    ada, bo = result.get("ada"), result.get("bo")
    assert ada is not None and bo is not None
    assert (ada.repeats.agreed, ada.repeats.compared) == (0, 1)
    assert (ada.others.agreed, ada.others.compared) == (1, 1)
    assert (bo.others.agreed, bo.others.compared) == (1, 1)
    assert (bo.labels, bo.decisive) == (3, 1)
    assert ada.median_seconds == 3.0
    assert result.model_eps is None


def test_a_labeller_compared_with_nobody_keeps_a_wide_interval() -> None:
    """One labeller, no overlap, no gold, no confident model: the labels say nothing of them."""
    rng = np.random.default_rng(4)
    records = simulate({"ada": 0.0}, 100, rng, overlap=0, repeat=0, model_confident=0)
    entry = estimate(records, rng).get("ada")
    assert entry is not None
    assert entry.eps_high - entry.eps_low > 0.3


def test_a_labeller_named_like_the_reward_model_is_a_labeller() -> None:
    records = simulate({"reward model": 0.05, "bo": 0.3}, 300, np.random.default_rng(7), overlap=0.3)
    result = estimate(records, np.random.default_rng(7))
    assert [e.annotator for e in result.labellers] == ["bo", "reward model"]
    assert result.model_eps is not None


def test_the_same_seed_gives_the_same_estimate() -> None:
    records = simulate(TRUE_EPS, 200, np.random.default_rng(5))
    first = estimate(records, np.random.default_rng(9))
    assert first == estimate(records, np.random.default_rng(9))


def test_a_record_refuses_values_that_are_not_labels() -> None:
    with pytest.raises(ValueError, match=r"0, 0\.5, 1 or None"):
        LabelRecord(1, "ada", 0.7, 1.0, 0.5)
    with pytest.raises(ValueError, match="check must be"):
        LabelRecord(1, "ada", 1.0, 1.0, 0.5, check="twice")  # type: ignore[arg-type]
