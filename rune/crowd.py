"""Several labellers on one run: plan the checks, read the labels for the reliability model, and
turn its estimates into what reward training needs.

`rune.reliability` holds the maths; the store holds the checks (`rune.store.checks`); this module
connects them for the feedback loop, the app and the exports:

- `plan_checks`: when pairs are asked, draw which plan an overlap or a repeat (`--overlap`,
  `--repeat`) and mark gold pairs (`--gold`) from the true reward where the task has one, the
  clearest pairs first;
- `label_records` / `estimate_run`: a run's labels, checks included, as the reliability model
  reads them, and its estimate;
- `training_labels`: the labels reward training uses (every live label but skips and those of
  excluded labellers, checks included), each with its labeller's weight and eps.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from rune.reliability import Estimate, LabelRecord, ReliabilityMode, estimate
from rune.store import CheckKind, LabelledQuery, Store

GOLD_MARGIN = 0.1
"""A pair becomes a gold pair only if its true returns differ by more than this share of the
larger one's magnitude: its true answer is clear, not a tie a careful person could call either way."""

ESTIMATE_SEED = 28
"""Seeds the Gibbs chain of a run's estimate with the label count, so that the same labels always
give the same estimate (in the trainer, the app and an export alike)."""


def plan_checks(
    store: Store,
    run_id: str,
    query_ids: Sequence[int],
    true_returns: Sequence[tuple[float, float]],
    overlap: float,
    repeat: float,
    gold: int,
    rng: np.random.Generator,
) -> None:
    """Plan the checks of newly asked queries.

    Args:
        store: The run's store.
        run_id: The run.
        query_ids: The queries just asked.
        true_returns: Their segments' true returns (NaN where the task has no reward).
        overlap: Share of them also asked of a second labeller.
        repeat: Share of them asked again of the same labeller later.
        gold: Gold pairs the run should have in all; the clearest of these queries fill what is
            missing, if their true returns are known.
        rng: Draws the plans (its own stream, so that checks never change which pairs are asked).
    """
    if not query_ids:
        return
    gold_ids = _gold_candidates(query_ids, true_returns, gold - store.gold_count(run_id))
    with store.transaction():
        for query_id in gold_ids:
            r0, r1 = true_returns[query_ids.index(query_id)]
            store.set_truth(query_id, 1.0 if r1 > r0 else 0.0)
        draws = rng.random(len(query_ids)) if overlap + repeat > 0 else np.ones(len(query_ids))
        plans: dict[int, CheckKind] = {}
        for query_id, draw in zip(query_ids, draws, strict=True):
            if query_id in gold_ids:
                continue
            if draw < overlap:
                plans[query_id] = "overlap"
            elif draw < overlap + repeat:
                plans[query_id] = "repeat"
        store.plan_checks(plans)


def _gold_candidates(
    query_ids: Sequence[int], true_returns: Sequence[tuple[float, float]], wanted: int
) -> list[int]:
    """Up to `wanted` of the queries whose true answer is clear, clearest first."""
    if wanted <= 0:
        return []
    clear = []
    for query_id, (r0, r1) in zip(query_ids, true_returns, strict=True):
        if math.isfinite(r0) and math.isfinite(r1) and abs(r1 - r0) > GOLD_MARGIN * max(abs(r0), abs(r1)):
            clear.append((abs(r1 - r0), query_id))
    return [query_id for _, query_id in sorted(clear, reverse=True)[:wanted]]


def label_records(store: Store, run_id: str) -> list[LabelRecord]:
    """The run's live labels, checks and skips included, turned to their pairs' original sides."""
    checks = store.query_checks(run_id)
    records = []
    for item in store.labelled_queries(run_id, checks=True):
        info = checks[item.query.id]
        value, mean = item.label.value, item.query.mean_pref
        if info.swapped:
            value = None if value is None else 1.0 - value
            mean = 1.0 - mean
        records.append(
            LabelRecord(
                pair=info.pair,
                annotator=item.label.annotator,
                value=value,
                seconds=item.label.seconds,
                model_pref=0.5 if math.isnan(mean) else mean,
                truth=info.truth,
                check=info.check,
            )
        )
    return records


def estimate_run(store: Store, run_id: str) -> Estimate:
    """Every labeller's reliability in the run, from its labels as they stand (repeatable)."""
    records = label_records(store, run_id)
    rng = np.random.default_rng([ESTIMATE_SEED, len(records)])
    return estimate(records, rng, excluded=store.excluded(run_id))


class RunEstimates:
    """A run's reliability estimate for a reader that asks often (the app's monitor): recomputed
    only when the run's labels or exclusions have changed since the last call."""

    def __init__(self, store: Store, run_id: str) -> None:
        self.store, self.run_id = store, run_id
        self._key: tuple[int, str, frozenset[str]] | None = None
        self._estimate: Estimate | None = None

    def read(self) -> Estimate | None:
        """The estimate as the labels stand now; None before the first label."""
        labelled = self.store.labelled_queries(self.run_id, checks=True)
        # An undo and a new answer keep the count: the newest label's time tells them apart.
        last = labelled[-1].label.created_at if labelled else ""
        key = (len(labelled), last, self.store.excluded(self.run_id))
        if key != self._key:
            self._key = key
            self._estimate = estimate_run(self.store, self.run_id) if labelled else None
        return self._estimate


@dataclasses.dataclass(frozen=True)
class TrainingLabels:
    """The labels reward training uses, in the order given, with what each labeller's is worth."""

    labelled: tuple[LabelledQuery, ...]
    """The answered queries, skips and excluded labellers' left out, checks included."""
    weight: np.ndarray | None
    """Each label's weight for `--reliability weight`, (N,) float32: its labeller's information
    `(1 - 2 eps)^2`, scaled to a mean of 1; None to weigh all alike."""
    eps: np.ndarray | None
    """Each label's chance of being wrong, (N,) float32, for `--reliability model`; else None."""
    budget_index: np.ndarray
    """For each label, how many budget labels (originals, skips left out, excluded ones counted)
    had been given up to it, (N,) int64: the count the label schedule compares."""
    budget_labels: int
    """Budget labels given in all: the label budget's count, `Store.answered_pairs`' length."""


def training_labels(store: Store, run_id: str, mode: ReliabilityMode) -> TrainingLabels:
    """What reward training uses of the run's labels under `--reliability mode`."""
    excluded = store.excluded(run_id)
    checks = store.query_checks(run_id)
    kept, budget_index, count = [], [], 0
    for item in store.labelled_queries(run_id, checks=True):
        original = checks[item.query.id].check is None
        if item.label.value is None:
            continue
        count += original
        if item.label.annotator in excluded:
            continue
        kept.append(item)
        budget_index.append(count)
    weight = eps = None
    if mode != "off" and kept:
        result = estimate_run(store, run_id)
        values = np.array([result.of(item.label.annotator) for item in kept], np.float32)
        if mode == "model":
            eps = values[:, 0]
        else:  # weights of mean 1 keep the loss's scale, and so its learning rate, as without them
            mean = float(values[:, 1].mean())
            weight = values[:, 1] / mean if mean > 1e-6 else np.ones(len(kept), np.float32)
    return TrainingLabels(tuple(kept), weight, eps, np.array(budget_index, np.int64), count)
