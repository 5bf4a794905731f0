"""What people see of the learning: one snapshot of a run read from its store, and the pure maths.

The app's monitor thread reads one `RunSnapshot` per tick with a `SnapshotReader` and every tab
renders it; nothing here touches the UI.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
from collections.abc import Callable, Iterable, Mapping

import numpy as np

from rune import metrics
from rune.crowd import RunEstimates
from rune.reliability import Estimate
from rune.rundir import config_from_record
from rune.schedule import Schedule
from rune.store import LabelledQuery, Metric, Store, StoreError

SUCCESS_METRIC = metrics.EVAL_SUCCESS
RETURN_METRIC = metrics.EVAL_RETURN
REWARD_ACCURACY_METRIC = metrics.REWARD_ACCURACY
STEP_METRIC = metrics.TRAIN_RETURN
"""Logged at every episode's end: its step is the freshest env-step count the store holds."""

RATE_WINDOW = 5
"""Recent `STEP_METRIC` points the env-step rate is measured over."""


@dataclasses.dataclass(frozen=True)
class Agreement:
    """How often one annotator's decisive choices matched the ground truth (the oracle)."""

    decided: int
    """Left/right choices on pairs whose true returns differ."""
    agreed: int
    """Of those, how many picked the segment with the higher true return."""

    @property
    def rate(self) -> float | None:
        """Fraction agreed; None before any decisive choice."""
        return self.agreed / self.decided if self.decided else None


def oracle_agreement(
    labelled: Iterable[LabelledQuery], true_return: Callable[[int], float]
) -> dict[str, Agreement]:
    """Each annotator's agreement with the oracle, which prefers the higher true return.

    `equal` and `skip` are not decisive and are left out, as are pairs with equal returns.

    Args:
        labelled: Answered queries with their labels.
        true_return: Segment id -> the segment's ground-truth return.
    """
    counts: dict[str, list[int]] = {}
    for item in labelled:
        if item.label.choice not in ("left", "right"):
            continue
        r0, r1 = true_return(item.query.segment0_id), true_return(item.query.segment1_id)
        if r0 == r1:
            continue
        oracle = "right" if r1 > r0 else "left"
        decided_agreed = counts.setdefault(item.label.annotator, [0, 0])
        decided_agreed[0] += 1
        decided_agreed[1] += item.label.choice == oracle
    return {name: Agreement(decided, agreed) for name, (decided, agreed) in counts.items()}


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{max(1, round(seconds / 10) * 10):.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def next_pairs_text(
    schedule: Schedule,
    env_step: int,
    last_session: int | None,
    labels_used: int,
    steps_per_second: float | None,
    waiting: int = 0,
) -> str:
    """One sentence saying when the next pairs come, for a view with nothing to label.

    Args:
        schedule: The run's feedback schedule.
        env_step: The latest env step known.
        last_session: The latest session asked, or None.
        labels_used: Labels counted against the budget so far.
        steps_per_second: The recent env-step rate, if known (adds a time estimate).
        waiting: The latest session's queries still unanswered (held by other labellers).
    """
    if schedule.continuous:
        return _next_continuous(schedule, env_step, labels_used, steps_per_second, waiting)
    if waiting:
        pairs = "pair is" if waiting == 1 else "pairs are"
        return f"The last {waiting} {pairs} with other labellers; training goes on once they are answered."
    if labels_used >= schedule.budget:
        return f"The label budget ({schedule.budget}) is spent: this run asks for no more pairs."
    due = schedule.next_session_step(last_session)
    if due >= schedule.steps:
        return "This run asks for no more pairs: it ends before another feedback session."
    remaining = max(0, due - env_step)
    if remaining == 0:
        return "The next pairs are being chosen now."
    count = min(schedule.session_size, schedule.budget - labels_used)
    pairs = "pair comes" if count == 1 else f"{count} pairs come"
    text = f"The next {pairs} after about {remaining:,} more environment steps"
    if steps_per_second:
        text += f" (about {_duration(remaining / steps_per_second)})"
    return text + "."


def _next_continuous(
    schedule: Schedule, env_step: int, labels_used: int, steps_per_second: float | None, waiting: int
) -> str:
    """`next_pairs_text` for the `continuous` schedule: the queue is empty only between top-ups,
    with others' pairs in hand, or when the pace holds the next pair back."""
    if labels_used >= schedule.budget:
        return f"The label budget ({schedule.budget}) is spent: this run asks for no more pairs."
    if waiting:
        pairs = "pair is" if waiting == 1 else "pairs are"
        return f"The last {waiting} {pairs} with other labellers; more come as the trainer goes on."
    if env_step < schedule.first_query:
        remaining = schedule.first_query - env_step
        return (
            "The first pairs come once the random seed steps are done, in about "
            f"{remaining:,} more environment steps."
        )
    due = schedule.step_for(labels_used)
    if due is None or due >= schedule.steps:
        return "This run asks for no more pairs: it ends before the next is due."
    remaining = due - env_step
    if remaining <= 0:
        return "The next pairs are being chosen now."
    text = (
        f"The labels are paced over the run ({pace_text(schedule, env_step)}): the next pair comes after "
        f"about {remaining:,} more environment steps"
    )
    if steps_per_second:
        text += f" (about {_duration(remaining / steps_per_second)})"
    return text + "."


def pace_text(schedule: Schedule, env_step: int) -> str:
    """`continuous`: how much of the budget is open now, as a phrase."""
    return f"{schedule.allowance(env_step)} of {schedule.budget} open now"


def steps_per_second(points: list[Metric]) -> float | None:
    """The env-step rate over the last few `STEP_METRIC` points; None if it cannot be told."""
    recent = points[-RATE_WINDOW:]
    if len(recent) < 2:
        return None
    t0, t1 = (datetime.datetime.fromisoformat(p.created_at).timestamp() for p in (recent[0], recent[-1]))
    if t1 <= t0:
        return None
    return (recent[-1].step - recent[0].step) / (t1 - t0)


@dataclasses.dataclass(frozen=True)
class Curve:
    """One metric's history, ready for a plot."""

    steps: np.ndarray
    """Env steps, (N,) float64."""
    values: np.ndarray
    """Values, (N,) float64."""

    @classmethod
    def of(cls, points: list[Metric]) -> Curve:
        """From a metric's history."""
        return cls(np.array([p.step for p in points], np.float64), np.array([p.value for p in points]))

    def __len__(self) -> int:
        return len(self.steps)

    @property
    def last(self) -> float | None:
        """The latest value, or None."""
        return float(self.values[-1]) if len(self.values) else None

    def at(self, steps: np.ndarray) -> np.ndarray:
        """The values at `steps`, NaN (a gap in a plot) where this curve has none."""
        values = dict(zip(self.steps.tolist(), self.values.tolist(), strict=True))
        return np.array([values.get(step, np.nan) for step in steps.tolist()], np.float64)


@dataclasses.dataclass(frozen=True)
class RunSnapshot:
    """Everything the progress view shows of one run at one moment."""

    run_id: str
    """The run."""
    exists: bool
    """False until the trainer has created the run in the store."""
    status: str = "created"
    """The run's status: created, running, paused, finished or failed."""
    last_error: str | None = None
    """The trainer's last recorded error."""
    phase: str | None = None
    """The trainer's latest phase (collecting, pre-training, waiting for labels, ...)."""
    env_step: int = 0
    """Latest env step the store knows of."""
    total_steps: int = 0
    """Env steps of the whole run."""
    labels_used: int = 0
    """Labels counted against the budget (skips do not count)."""
    answered: int = 0
    """Answered queries, skips included."""
    budget: int = 0
    """The run's label budget."""
    session: int | None = None
    """The latest feedback session, or None before the first."""
    session_answered: int = 0
    """Answered queries of that session."""
    session_waiting: int = 0
    """Its queries still waiting for a label (pending or leased); in `continuous`, every open
    query of the run."""
    schedule: Schedule | None = None
    """When the run asks for labels (None until the run exists)."""
    next_pairs: str = ""
    """When the next pairs come, as a sentence."""
    success: Curve = dataclasses.field(default_factory=lambda: Curve.of([]))
    """Evaluation success rate by env step."""
    returns: Curve = dataclasses.field(default_factory=lambda: Curve.of([]))
    """Evaluation mean true return by env step."""
    reward_accuracy: Curve = dataclasses.field(default_factory=lambda: Curve.of([]))
    """The reward ensemble's training accuracy after each session."""
    reward_prequential: Curve = dataclasses.field(default_factory=lambda: Curve.of([]))
    """Its accuracy on each training's new labels, measured before it trained on them."""
    agreement: Mapping[str, Agreement] = dataclasses.field(default_factory=dict)
    """Each annotator's agreement with the oracle."""
    labellers: Estimate | None = None
    """Each labeller's estimated reliability (`rune.reliability`); None before the first label."""

    @property
    def budget_spent(self) -> bool:
        """The run has all the labels its budget allows: it asks nobody for more."""
        return self.exists and self.budget > 0 and self.labels_used >= self.budget


class SnapshotReader:
    """Reads `RunSnapshot`s of one run, remembering what never changes (segment returns, old events)."""

    def __init__(self, store: Store, run_id: str) -> None:
        self.store, self.run_id = store, run_id
        self._returns: dict[int, float] = {}
        self._last_event = 0
        self._phase: str | None = None
        self._phase_since = ""
        """When the latest phase began (ISO 8601), so the step rate is measured within it."""
        self._estimates = RunEstimates(store, run_id)

    def _true_return(self, segment_id: int) -> float:
        if segment_id not in self._returns:
            self._returns[segment_id] = self.store.get_segment(segment_id).true_return
        return self._returns[segment_id]

    def _latest_phase(self) -> str | None:
        events = self.store.events(self.run_id, "phase", after=self._last_event)
        if events:
            self._last_event, self._phase = events[-1].id, events[-1].message
            self._phase_since = events[-1].created_at
        return self._phase

    def read(self) -> RunSnapshot:
        """The run as the store has it now."""
        run = self.store.get_run(self.run_id)
        if run is None:
            return RunSnapshot(self.run_id, exists=False)
        schedule = Schedule.of(config_from_record(run.config))
        step_points = self.store.metrics(self.run_id, STEP_METRIC)
        success = Curve.of(self.store.metrics(self.run_id, SUCCESS_METRIC))
        env_step = max([0, *(int(s) for s in success.steps[-1:])] + [p.step for p in step_points[-1:]])
        labelled = self.store.labelled_queries(self.run_id)
        labels_used = sum(item.label.choice != "skip" for item in labelled)
        session = self.store.last_session(self.run_id)
        session_answered = sum(item.query.session == session for item in labelled)
        if schedule.continuous:  # every open batch is one queue
            waiting = self.store.pending_count(self.run_id)
        else:
            waiting = 0 if session is None else self.store.pending_count(self.run_id, session)
        phase = self._latest_phase()
        # Phases step at very different rates (random seed steps run many times faster than
        # learning), so the rate is measured within the current phase, and none is given during
        # the seed steps, which would promise the next pairs far too soon.
        in_phase = [p for p in step_points if p.created_at >= self._phase_since]
        rate = None if phase in (None, "collecting") else steps_per_second(in_phase)
        return RunSnapshot(
            run_id=self.run_id,
            exists=True,
            status=run.status,
            last_error=run.last_error,
            phase=phase,
            env_step=env_step,
            total_steps=schedule.steps,
            labels_used=labels_used,
            answered=len(labelled),
            budget=schedule.budget,
            session=session,
            session_answered=session_answered,
            session_waiting=waiting,
            schedule=schedule,
            next_pairs=next_pairs_text(schedule, env_step, session, labels_used, rate, waiting),
            success=success,
            returns=Curve.of(self.store.metrics(self.run_id, RETURN_METRIC)),
            reward_accuracy=Curve.of(self.store.metrics(self.run_id, REWARD_ACCURACY_METRIC)),
            reward_prequential=Curve.of(self.store.metrics(self.run_id, metrics.REWARD_PREQUENTIAL_ACCURACY)),
            agreement=self._agreement(labelled),
            labellers=self._estimates.read(),
        )

    def _agreement(self, labelled: list[LabelledQuery]) -> dict[str, Agreement]:
        try:
            return oracle_agreement(labelled, self._true_return)
        except StoreError:  # a segment imported without its rewards: no ground truth to compare
            return {}


def percent(value: float | None) -> str:
    """`0.873` -> `87%`; None or NaN -> an em dash."""
    return "—" if value is None or math.isnan(value) else f"{100 * value:.0f}%"
