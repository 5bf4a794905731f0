"""The preference side of the loop: ask queries through the store, wait for labels, learn, relabel.

Queries and labels always travel through the preference store, so a headless run with a scripted
teacher exercises the same path as people labelling in the browser.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import torch

from rune import crowd, metrics
from rune.buffer import ReplayBuffer
from rune.config import TrainConfig
from rune.reward_model import PseudoLabels, RewardEnsemble, RewardTrainStats, TemporalCrop, TrainingPairs
from rune.selectors import CandidatePairs, make_selector, sample_candidates, selector_for_session
from rune.store import Store
from rune.types import Segment

WAIT_POLL_SECONDS = 0.2
"""How often a session waiting for people checks the store for new labels."""
PSEUDO_POOL_LIMIT = 20_000
"""Most unlabelled pairs kept for `--pseudo-labels` (the newest; about 0.35 GB of MetaWorld
segments). SURF keeps up to 500k, but its runs ask for 10k labels."""
FEEDBACK_SEED = 7
"""Mixed with the run's seed for the feedback's own random stream (`FeedbackLoop.rng`)."""


class FeedbackLoop:
    """One run's reward learning: query selection, the wait for labels, ensemble training, relabel."""

    def __init__(
        self,
        config: TrainConfig,
        store: Store,
        run_id: str,
        ensemble: RewardEnsemble,
        labeller: Callable[[], object] | None,
    ) -> None:
        self.config, self.store, self.run_id = config, store, run_id
        self.ensemble, self.labeller = ensemble, labeller
        self.rng = np.random.default_rng([config.seed, FEEDBACK_SEED])
        """Draws the candidate pairs and the reward model's minibatches, apart from the loop's own
        stream: when labels arrive never changes the random actions, SAC's batches or pre-training,
        so a seed's pre-training is the same run however fast its labeller answers."""
        self._segments: dict[int, Segment] = {}
        self.checks_rng = np.random.default_rng([config.seed, crowd.ESTIMATE_SEED])
        """Draws the overlap and repeat plans, apart from `rng`: checks never change which pairs
        are asked."""
        self._unlabelled: list[CandidatePairs] = []
        """`--pseudo-labels`' pool, in memory only: it is never stored, so no export can hold a
        pseudo-label (a resumed run starts a new pool)."""

    def labels_used(self) -> int:
        """Labels that count against the budget: every answer but a skip."""
        return self.store.count_labels(self.run_id, skips=False)

    def budget_left(self) -> int:
        """Labels the run may still ask for."""
        return max(0, self.config.feedback - self.labels_used())

    def ask(
        self, buffer: ReplayBuffer, session: int, first: bool, n: int | None = None, ahead: int = 0
    ) -> list[int]:
        """Select `n` pairs (default: a session's) from recent episodes and put them to labellers,
        and `ahead` more to hold back until the schedule opens them (`Store.release_ahead`).

        The candidates number `candidate_factor` per pair asked, and never fewer than for a full
        queue of the `continuous` schedule, which often tops up a pair or two at a time.
        """
        c = self.config
        n = min(c.session_size if n is None else n, self.budget_left())
        due, n = n, n + max(0, min(ahead, self.budget_left() - n))
        starts = buffer.segment_starts(c.segment_length, c.query_episodes())
        if n == 0 or len(starts) < 2:
            return []
        pool = c.candidate_factor * (max(n, c.queue_max) if c.schedule == "continuous" else n)
        candidates = sample_candidates(buffer.obs, buffer.act, starts, c.segment_length, pool, self.rng)
        selector = make_selector(selector_for_session(c.selector, 0 if first else session))
        chosen = selector.select(candidates, n, self.ensemble, self.rng)
        if c.pseudo_labels:
            self._draw_unlabelled(buffer, starts, c.pseudo_pool * len(chosen.indices))
        rows, true_returns = [], []
        for i, score, mean_pref, disagreement in zip(
            chosen.indices, chosen.scores, chosen.mean_pref, chosen.disagreement, strict=True
        ):
            pair_starts = (candidates.starts0[i], candidates.starts1[i])
            segments = [buffer.segment(int(start), c.segment_length) for start in pair_starts]
            ids = [self.store.add_segment(self.run_id, segment) for segment in segments]
            rows.append((ids[0], ids[1], float(score), float(mean_pref), float(disagreement)))
            true_returns.append((segments[0].true_return, segments[1].true_return))
        # The first `due` are put to labellers now; the rest wait for the schedule to open them.
        query_ids = self.store.add_queries(self.run_id, session, rows[:due])
        if rows[due:]:
            query_ids += self.store.add_queries(self.run_id, session, rows[due:], ahead=True)
        crowd.plan_checks(
            self.store, self.run_id, query_ids, true_returns, c.overlap, c.repeat, c.gold, self.checks_rng
        )
        return query_ids

    def _draw_unlabelled(self, buffer: ReplayBuffer, starts: np.ndarray, n: int) -> None:
        """Add `n` uniform pairs of the query window to the unlabelled pool (SURF: 10 per query)."""
        c = self.config
        self._unlabelled.append(
            sample_candidates(buffer.obs, buffer.act, starts, c.segment_length, n, self.rng)
        )
        while sum(len(p) for p in self._unlabelled) > PSEUDO_POOL_LIMIT and len(self._unlabelled) > 1:
            self._unlabelled.pop(0)

    def unlabelled(self) -> PseudoLabels | None:
        """The unlabelled pool, ready for the reward model (None without `--pseudo-labels`)."""
        c = self.config
        if not c.pseudo_labels or not self._unlabelled:
            return None
        pool = self._unlabelled
        return PseudoLabels(
            obs0=np.concatenate([p.obs0 for p in pool]),
            act0=np.concatenate([p.act0 for p in pool]),
            obs1=np.concatenate([p.obs1 for p in pool]),
            act1=np.concatenate([p.act1 for p in pool]),
            threshold=c.pseudo_threshold,
            ratio=c.pseudo_ratio,
            weight=c.pseudo_weight,
        )

    def wait(self, session: int, heartbeat: Callable[[], None]) -> None:
        """Return once every query of `session` is answered (or the label timeout passes)."""
        timeout = self.config.label_timeout
        deadline = time.monotonic() + timeout if timeout > 0 else float("inf")
        while self.store.pending_count(self.run_id, session) > 0 and time.monotonic() < deadline:
            if self.labeller is not None:
                self.labeller()
                continue
            heartbeat()
            time.sleep(WAIT_POLL_SECONDS)

    def answer_pending(self) -> bool:
        """Have a scripted teacher answer whatever is pending now; False when people label."""
        if self.labeller is None:
            return False
        self.labeller()
        return True

    def dataset(self) -> TrainingPairs | None:
        """Every label of the run so far that training uses, as a training set (None before the
        first): `training_set`'s pairs."""
        found = self.training_set()
        return None if found is None else found[0]

    def training_set(self) -> tuple[TrainingPairs, crowd.TrainingLabels] | None:
        """Every label of the run so far that training uses (no skips, checks included, excluded
        labellers left out), as a training set, with each label's reliability (None before the
        first)."""
        labels = crowd.training_labels(self.store, self.run_id, self.config.reliability)
        if not labels.labelled:
            return None
        left = [self._segment(item.query.segment0_id) for item in labels.labelled]
        right = [self._segment(item.query.segment1_id) for item in labels.labelled]
        values = [item.label.value for item in labels.labelled]
        return TrainingPairs.from_pairs(left, right, values), labels  # type: ignore[arg-type]

    def _segment(self, segment_id: int) -> Segment:
        if segment_id not in self._segments:
            self._segments[segment_id] = self.store.get_segment(segment_id)
        return self._segments[segment_id]

    def train_reward(self, trained: int = 0, refit_epochs: int = 0) -> RewardTrainStats | None:
        """Fit the ensemble on all labels so far (None when there are none yet).

        The stats' `n_labels` is the label budget's count the training covered (originals, skips left
        out, excluded labellers' counted), which the schedule compares with `labels_used`; the
        training set differs from it by the checks and the excluded labels.

        Args:
            trained: How many of the run's budget labels, in the order answered, the current
                model was trained on (0: it is untrained). It is first scored on the labels after
                those, which it has never seen: the prequential accuracy.
            refit_epochs: Positive: start from fresh weights (drawn from the feedback's generator)
                and fit for up to this many epochs, a cold refit; 0: train on from the current
                weights for the run's `reward_update_epochs`.
        """
        found = self.training_set()
        if found is None:
            return None
        data, labels = found
        prequential = None
        later = np.flatnonzero(labels.budget_index > trained)
        new = data.take(later) if trained > 0 and len(later) else None
        if new is not None:
            accuracy = self.ensemble.accuracy(new)
            prequential = None if np.isnan(accuracy) else accuracy
        c = self.config
        if refit_epochs:
            seed = int(self.rng.integers(2**63))
            self.ensemble.reinitialise(torch.Generator().manual_seed(seed))
        stats = self.ensemble.train(
            data,
            refit_epochs or c.reward_update_epochs(),
            c.reward_batch_size,
            c.reward_accuracy_stop,
            rng=self.rng,
            crop=TemporalCrop(c.crop_steps) if c.augment == "crop" else None,
            unlabelled=self.unlabelled(),
            eps=labels.eps,
            weight=labels.weight,
        )
        stats = dataclasses.replace(stats, n_labels=labels.budget_labels)
        if prequential is None:
            return stats
        assert new is not None
        return dataclasses.replace(stats, prequential_accuracy=prequential, prequential_labels=len(new))

    def relabel(self, buffer: ReplayBuffer, version: int) -> None:
        """Every stored transition gets r_ext = ensemble mean and r_int = ensemble std."""
        buffer.relabel(self.ensemble.predict, version)

    def relabel_chunk(self, buffer: ReplayBuffer, version: int, start: int, n: int) -> int | None:
        """Relabel slots `[start, start + n)`; the next slot to relabel, or None once the pass is done."""
        stop = min(start + n, buffer.size)
        buffer.relabel_slots(self.ensemble.predict, version, np.arange(start, stop))
        return stop if stop < buffer.size else None

    def label_new(self, buffer: ReplayBuffer, version: int) -> int:
        """The transitions stored since the last (re)labelling get the ensemble's mean and std."""
        return buffer.label_new(self.ensemble.predict, version)


def reward_metrics(stats: RewardTrainStats) -> dict[str, float]:
    """Per-member and mean accuracy and loss of a reward training, for the metrics log."""
    values = {
        metrics.REWARD_ACCURACY: float(np.nanmean(stats.accuracy)),
        metrics.REWARD_LOSS: float(np.mean(stats.loss)),
        metrics.REWARD_EPOCHS: float(stats.epochs),
        metrics.REWARD_LABELS: float(stats.n_labels),
    }
    values.update({metrics.reward_member_accuracy(i): float(a) for i, a in enumerate(stats.accuracy)})
    if stats.pseudo_confident is not None:
        values[metrics.REWARD_PSEUDO_CONFIDENT] = stats.pseudo_confident
    if stats.prequential_accuracy is not None:
        values[metrics.REWARD_PREQUENTIAL_ACCURACY] = stats.prequential_accuracy
        values[metrics.REWARD_PREQUENTIAL_LABELS] = float(stats.prequential_labels)
    return values
