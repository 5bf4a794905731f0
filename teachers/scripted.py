"""Scripted teachers: B-Pref's simulated labellers, answering from the ground-truth reward.

One `TeacherModel` holds B-Pref's five "irrational" parameters; the oracle is the model with all of
them off. `TeacherModel.choose` decides one query from the two segments' per-step true rewards, in
B-Pref's order:

1. skip, if neither segment's true return exceeds `eps_skip * margin`;
2. equal, if the two true returns differ by less than `eps_equal * margin`;
3. otherwise compare the myopic returns (step j of H weighted `gamma ** (H - 1 - j)`): the higher
   one is preferred when `beta` is infinite (a tie is `equal`), else the right segment is preferred
   with probability sigmoid(beta * (R1 - R0));
4. flip that answer with probability `eps_mistake`.

`margin` is the agent's recent performance per segment: the mean true return of the last 10
training episodes times segment length / episode length (`threshold_margin`). Unlike B-Pref, the
thresholds are that margin times eps exactly once, in every session.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from rune import metrics
from rune.store import DEFAULT_LEASE_SECONDS, Store
from rune.types import Choice

RECENT_EPISODES = 10
"""Training episodes whose mean true return sets the skip and equal margin (B-Pref's 10)."""

RETURN_METRIC = metrics.TRAIN_RETURN
"""The store metric holding each finished training episode's true return (logged by the trainer)."""

_FLIP: dict[Choice, Choice] = {"left": "right", "right": "left"}


def threshold_margin(recent_returns: Sequence[float], segment_length: int, episode_length: int) -> float:
    """The recent return per segment: mean true return of the last `RECENT_EPISODES` episodes * H / T.

    Zero before any episode has finished, which turns the skip and equal rules off.
    """
    recent = list(recent_returns)[-RECENT_EPISODES:]
    if not recent:
        return 0.0
    return float(np.mean(recent)) * segment_length / episode_length


def myopic_return(true_reward: np.ndarray, gamma: float) -> float:
    """Sum of a segment's rewards with step j of H weighted `gamma ** (H - 1 - j)` (the last by 1)."""
    rewards = np.asarray(true_reward, np.float64)
    if gamma == 1.0:
        return float(rewards.sum())
    return float(rewards @ gamma ** np.arange(len(rewards) - 1, -1, -1, dtype=np.float64))


@dataclasses.dataclass(frozen=True)
class TeacherModel:
    """B-Pref's simulated teacher; the defaults are the oracle (perfectly rational, never errs)."""

    beta: float = math.inf
    """Rationality: P[right] = sigmoid(beta * (R1 - R0)); `inf` always prefers the higher return.
    Must be positive (B-Pref's `beta <= 0` for "rational" is spelled `inf` here)."""
    gamma: float = 1.0
    """Myopic discount over a segment's steps, in (0, 1]; 1 weighs every step equally."""
    eps_mistake: float = 0.0
    """Probability of flipping a left/right answer after it is drawn."""
    eps_skip: float = 0.0
    """Skip a query when neither true return exceeds `eps_skip * margin`; 0 never skips."""
    eps_equal: float = 0.0
    """Answer `equal` when the true returns differ by less than `eps_equal * margin`; 0 only on an
    exact tie of a rational teacher."""

    def __post_init__(self) -> None:
        if not self.beta > 0:
            raise ValueError(f"beta must be positive (inf for a rational teacher), got {self.beta}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must lie in (0, 1], got {self.gamma}")
        if not 0 <= self.eps_mistake <= 1:
            raise ValueError(f"eps_mistake must lie in [0, 1], got {self.eps_mistake}")
        if self.eps_skip < 0 or self.eps_equal < 0:
            raise ValueError(
                f"eps_skip and eps_equal must not be negative: {self.eps_skip}, {self.eps_equal}"
            )

    def choose(
        self,
        true_reward0: np.ndarray,
        true_reward1: np.ndarray,
        rng: np.random.Generator,
        margin: float = 0.0,
    ) -> Choice:
        """Answer one query from the segments' per-step true rewards, (H,) each.

        Args:
            true_reward0: Ground-truth reward of each step of the left segment.
            true_reward1: The same for the right segment.
            rng: Draws the stochastic answer and the mistake.
            margin: Recent return per segment (`threshold_margin`); scales the skip and equal
                thresholds.
        """
        return0 = float(np.sum(true_reward0, dtype=np.float64))
        return1 = float(np.sum(true_reward1, dtype=np.float64))
        skip_threshold, equal_threshold = self.eps_skip * margin, self.eps_equal * margin
        if skip_threshold > 0 and max(return0, return1) <= skip_threshold:
            return "skip"
        if equal_threshold > 0 and abs(return1 - return0) < equal_threshold:
            return "equal"
        difference = myopic_return(true_reward1, self.gamma) - myopic_return(true_reward0, self.gamma)
        choice = self._prefer(difference, rng)
        if choice != "equal" and self.eps_mistake > 0 and rng.random() < self.eps_mistake:
            choice = _FLIP[choice]
        return choice

    def _prefer(self, difference: float, rng: np.random.Generator) -> Choice:
        """Left or right from R1 - R0: Bradley-Terry with temperature 1 / beta."""
        if math.isinf(self.beta):
            return "right" if difference > 0 else "left" if difference < 0 else "equal"
        p_right = 0.5 * (1.0 + math.tanh(0.5 * self.beta * difference))  # sigmoid, without overflow
        return "right" if rng.random() < p_right else "left"


TEACHERS: dict[str, TeacherModel] = {
    "oracle": TeacherModel(),
    "noisy": TeacherModel(beta=1.0),
    "myopic": TeacherModel(gamma=0.9),
    "mistake": TeacherModel(eps_mistake=0.1),
    "skip": TeacherModel(eps_skip=0.1),
    "equal": TeacherModel(eps_equal=0.1),
}
"""B-Pref's presets (its README's values) by name."""


@dataclasses.dataclass
class Teacher:
    """A named teacher model with its random stream: what a labeller loop asks, query by query."""

    name: str
    """Recorded as the labels' annotator."""
    model: TeacherModel
    """How it answers."""
    rng: np.random.Generator
    """Its own random stream (stochastic answers, mistakes)."""
    episode_length: int
    """The environment's episode length T, for the skip and equal margin."""

    def margin(self, recent_returns: Sequence[float], segment_length: int) -> float:
        """The skip and equal margin for segments of `segment_length` steps."""
        return threshold_margin(recent_returns, segment_length, self.episode_length)

    def choose(self, true_reward0: np.ndarray, true_reward1: np.ndarray, margin: float = 0.0) -> Choice:
        """Answer one query from the segments' per-step true rewards."""
        return self.model.choose(true_reward0, true_reward1, self.rng, margin)


def make_teacher(
    name: str,
    *,
    rng: np.random.Generator,
    episode_length: int,
    beta: float | None = None,
    gamma: float | None = None,
    eps: float | None = None,
    skip: float | None = None,
    equal: float | None = None,
) -> Teacher:
    """The preset `name`, with any parameter given here overriding the preset's.

    Args:
        name: A key of `TEACHERS`.
        rng: The teacher's random stream.
        episode_length: The environment's episode length.
        beta: Rationality (`inf`: rational).
        gamma: Myopic discount.
        eps: Mistake probability.
        skip: Skip threshold as a fraction of the margin.
        equal: Equal threshold as a fraction of the margin.
    """
    if name not in TEACHERS:
        raise ValueError(f"unknown teacher {name!r}: choose one of {', '.join(TEACHERS)}")
    given = {"beta": beta, "gamma": gamma, "eps_mistake": eps, "eps_skip": skip, "eps_equal": equal}
    model = dataclasses.replace(TEACHERS[name], **{k: v for k, v in given.items() if v is not None})
    return Teacher(name=name, model=model, rng=rng, episode_length=episode_length)


def run_labeller(
    store: Store,
    run_id: str,
    teacher: Teacher,
    holder: str,
    lease_seconds: float = DEFAULT_LEASE_SECONDS,
    max_labels: int | None = None,
) -> int:
    """Answer the run's waiting queries with `teacher` through the store, as a person's tab would.

    Each query is leased, decided from its segments' stored true rewards and answered as a
    `scripted` label; the skip and equal margin comes from the training returns logged so far.

    Args:
        store: The run's preference store.
        run_id: The run whose queries to answer.
        teacher: Who answers; its name becomes the labels' annotator.
        holder: The lease holder name (one per labeller process).
        lease_seconds: How long a claimed query stays reserved.
        max_labels: Stop after this many labels; None answers until no query is waiting.

    Returns:
        The number of labels given.
    """
    recent = [metric.value for metric in store.metrics(run_id, RETURN_METRIC)]
    given = 0
    while (max_labels is None or given < max_labels) and answer_one(
        store, run_id, teacher, holder, recent, lease_seconds
    ):
        given += 1
    return given


def answer_one(
    store: Store,
    run_id: str,
    teacher: Teacher,
    holder: str,
    recent_returns: Sequence[float],
    lease_seconds: float = DEFAULT_LEASE_SECONDS,
) -> bool:
    """Claim one query as `teacher` (checks due to it included) and answer it; False if none waits."""
    query = store.claim_next(run_id, holder, lease_seconds, annotator=teacher.name)
    if query is None:
        return False
    left, right = store.get_segment(query.segment0_id), store.get_segment(query.segment1_id)
    margin = teacher.margin(recent_returns, left.length)
    choice = teacher.choose(left.true_reward, right.true_reward, margin)
    store.submit_label(query.id, holder, choice, annotator=teacher.name, source="scripted")
    return True


def run_crowd(
    store: Store,
    run_id: str,
    teachers: Sequence[Teacher],
    rng: np.random.Generator,
    lease_seconds: float = DEFAULT_LEASE_SECONDS,
) -> int:
    """Answer the run's waiting queries with several teachers, as several people would share them.

    Round after round, each teacher (in an order drawn anew every round) claims and answers one
    query, checks due to it first, until a whole round finds nothing: the pairs are shared about
    evenly, and an overlap or a repeat reaches its labeller as soon as it is due.

    Returns:
        The number of labels given.
    """
    recent = [metric.value for metric in store.metrics(run_id, RETURN_METRIC)]
    given = 0
    while True:
        answered = 0
        for i in rng.permutation(len(teachers)):
            teacher = teachers[int(i)]
            answered += answer_one(store, run_id, teacher, f"teacher:{teacher.name}", recent, lease_seconds)
        if answered == 0:
            return given
        given += answered
