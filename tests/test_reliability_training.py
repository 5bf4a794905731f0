"""Reliability in reward training: with one labeller answering at random, weighting by reliability
learns the reward better than treating every label alike (tiny, synthetic, on a real store)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from store_writer import make_segment

from rune import crowd
from rune.reliability import ReliabilityMode
from rune.reward_model import RewardEnsemble, TrainingPairs, bradley_terry_loss
from rune.store import NewQuery, Store
from rune.types import Segment

RUN = "run-0"
H = 5
TRUE_W = np.zeros(39, np.float32)
TRUE_W[:3] = (1.0, -0.5, 0.8)
"""The true reward is linear in the first three observation dimensions."""


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """Nets this small gain nothing from a second thread, and lose much to a busy machine's."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def segment(rng: np.random.Generator, episode: int) -> Segment:
    """A random segment whose true reward is `TRUE_W`'s."""
    random = make_segment(rng, H, episode)
    return dataclasses.replace(random, true_reward=(random.obs @ TRUE_W).astype(np.float32))


def labelled_run(store: Store, rng: np.random.Generator, pairs: int) -> None:
    """`pairs` queries labelled by ada and bo (oracles) and cy (at random, and three times as fast),
    with a third of them also asked of a second labeller."""
    store.create_run(RUN, {"task": "door-close-v3"})
    segments = [segment(rng, i) for i in range(2 * pairs)]
    ids = [store.add_segment(RUN, s) for s in segments]
    returns = [s.true_return for s in segments]
    queries = store.add_queries(RUN, 0, [NewQuery(ids[2 * i], ids[2 * i + 1], 1.0) for i in range(pairs)])
    truth = [(returns[2 * i], returns[2 * i + 1]) for i in range(pairs)]
    crowd.plan_checks(store, RUN, queries, truth, overlap=0.3, repeat=0.0, gold=0, rng=rng)
    true_return = dict(zip(ids, returns, strict=True))
    turns = ["ada", "bo", "cy", "cy", "cy"]
    while True:
        given = 0
        for name in turns:
            query = store.claim_next(RUN, f"tab-{name}", annotator=name)
            if query is None:
                continue
            right = true_return[query.segment1_id] > true_return[query.segment0_id]
            if name == "cy":
                right = bool(rng.random() < 0.5)
            store.submit_label(query.id, f"tab-{name}", "right" if right else "left", name, "human")
            given += 1
        if not given:
            return


def held_out_pairs(rng: np.random.Generator, n: int) -> tuple[TrainingPairs, np.ndarray]:
    """`n` fresh pairs labelled by the true reward, and which of them prefer the right segment."""
    obs0 = rng.standard_normal((n, H, 39), dtype=np.float32)
    obs1 = rng.standard_normal((n, H, 39), dtype=np.float32)
    act = np.zeros((n, H, 4), np.float32)
    right = (obs1 @ TRUE_W).sum(1) > (obs0 @ TRUE_W).sum(1)
    return TrainingPairs(obs0, act, obs1, act, right.astype(np.float32)), right


def accuracy_after_training(store: Store, mode: ReliabilityMode, seed: int) -> float:
    """How often a tiny ensemble trained on the run's labels under `mode` ranks held-out pairs right."""
    labels = crowd.training_labels(store, RUN, mode)
    segments: dict[int, Segment] = {}
    for item in labels.labelled:
        for sid in (item.query.segment0_id, item.query.segment1_id):
            segments.setdefault(sid, store.get_segment(sid))
    data = TrainingPairs.from_pairs(
        [segments[i.query.segment0_id] for i in labels.labelled],
        [segments[i.query.segment1_id] for i in labels.labelled],
        [i.label.value for i in labels.labelled],  # type: ignore[misc]
    )
    ensemble = RewardEnsemble(
        39, 4, n_members=2, hidden=16, n_layers=1, lr=3e-3, generator=torch.Generator().manual_seed(seed)
    )
    ensemble.train(
        data, 30, 32, accuracy_stop=1.1, rng=np.random.default_rng(seed), eps=labels.eps, weight=labels.weight
    )
    held_out, right = held_out_pairs(np.random.default_rng(1000 + seed), 400)
    probs = ensemble.preference_probs(held_out.obs0, held_out.act0, held_out.obs1, held_out.act1).mean(0)
    return float(np.mean((probs > 0.5) == right))


@pytest.mark.parametrize("seed", [0, 1])
def test_weighting_by_reliability_beats_treating_every_label_alike(tmp_path: Path, seed: int) -> None:
    with Store.open(tmp_path) as store:
        labelled_run(store, np.random.default_rng(seed), 200)
        estimate = crowd.estimate_run(store, RUN)
        careless = estimate.get("cy")
        assert careless is not None and careless.labels > 150
        assert careless.weight < min(e.weight for e in estimate.labellers if e.annotator != "cy")
        off, weight, model = (
            accuracy_after_training(store, mode, seed) for mode in ("off", "weight", "model")
        )
    assert weight > off + 0.03, (off, weight)
    assert model > off + 0.03, (off, model)


def test_the_noisy_loss_is_bradley_terry_at_eps_0_and_learns_nothing_at_eps_half() -> None:
    returns0 = torch.tensor([[0.3, -1.0, 2.0]], requires_grad=True)
    returns1 = torch.tensor([[1.0, 0.5, -3.0]])
    labels = torch.tensor([1.0, 0.0, 0.5])
    plain = bradley_terry_loss(returns0, returns1, labels)
    noisy = bradley_terry_loss(returns0, returns1, labels, eps=torch.zeros(3))
    torch.testing.assert_close(noisy, plain)
    coin = bradley_terry_loss(returns0, returns1, labels, eps=torch.full((3,), 0.5))
    torch.testing.assert_close(coin, torch.tensor([np.log(2.0)], dtype=torch.float32))
    coin.sum().backward()
    assert returns0.grad is not None and torch.all(returns0.grad == 0)
    weighted = bradley_terry_loss(returns0, returns1, labels, weight=torch.tensor([2.0, 0.0, 1.0]))
    each = torch.nn.functional.binary_cross_entropy_with_logits(
        returns1 - returns0, labels.expand(1, 3), reduction="none"
    )
    torch.testing.assert_close(weighted, (each * torch.tensor([2.0, 0.0, 1.0])).mean(-1))


def test_excluded_labellers_are_left_out_of_training_but_counted_in_the_budget(tmp_path: Path) -> None:
    with Store.open(tmp_path) as store:
        labelled_run(store, np.random.default_rng(3), 30)
        every = crowd.training_labels(store, RUN, "off")
        store.set_excluded(RUN, "cy", True)
        kept = crowd.training_labels(store, RUN, "weight")
        assert {i.label.annotator for i in kept.labelled} == {"ada", "bo"}
        assert (
            kept.budget_labels
            == every.budget_labels
            == len(store.answered_pairs(RUN))
            == store.count_labels(RUN, skips=False)
            == 30
        )
        assert len(every.labelled) > 30  # the overlaps train too
        assert kept.weight is not None and kept.weight.mean() == pytest.approx(1.0)
        assert every.weight is None and every.eps is None
        assert list(kept.budget_index) == sorted(kept.budget_index)
