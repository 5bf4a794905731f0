"""When a run asks for labels: the paper's feedback sessions, or a queue kept ahead of people.

Two schedules (`--schedule`):

- `sessions` (the paper's, the default of `rune train` and `rune experiment`): `session_size`
  pairs every `session_interval` env steps from the end of pre-training; training waits for each
  session's labels.
- `continuous` (the default of `rune serve`): from the end of the random seed steps, pairs are
  kept waiting for labellers between a low and a high water mark (`queue_min`, `queue_max`), and
  the reward model retrains every `retrain_every` new labels while SAC goes on; nobody waits for
  anybody. The budget is paced over the run so that a fast labeller cannot spend it all on the
  first minutes' behaviour: by env step t the run has asked at most

      queue_max + (budget - queue_max) * (t - seed_steps) / (spend_by * steps - seed_steps)

  pairs (capped at the budget), so the whole budget is open by `spend_by` of the run. A labeller
  slower than that pace never meets the cap: the queue stays full and they label as they go.
  With `hold_behind` set, training holds while the labels given trail the allowance by more than
  that many pairs (for at most `hold_limit` seconds in all), so a slow labeller's labels still
  describe the behaviour the pace was set for.

Both the trainer (what to ask when) and the app (what to tell a person with nothing to label)
ask this module.
"""

from __future__ import annotations

import dataclasses
import math

from rune.config import ScheduleKind, TrainConfig


@dataclasses.dataclass(frozen=True)
class Schedule:
    """When a run asks for labels."""

    first_session: int
    """Env step of the first feedback session (`sessions`), and the end of pre-training."""
    interval: int
    """Env steps between sessions (`sessions`)."""
    steps: int
    """Env steps of the whole run."""
    budget: int
    """Total label budget."""
    session_size: int
    """Queries asked per session (`sessions`)."""
    kind: ScheduleKind = "sessions"
    """`sessions` or `continuous`."""
    first_query: int = 0
    """Env step from which `continuous` asks (the end of the random seed steps)."""
    queue_min: int = 0
    """`continuous`: more pairs are asked once fewer than this wait for a label."""
    queue_max: int = 0
    """`continuous`: at most this many pairs wait for a label."""
    spend_by: float = 1.0
    """`continuous`: fraction of the run's steps by which the whole budget is open."""

    @classmethod
    def of(cls, config: TrainConfig) -> Schedule:
        """The schedule `config` trains on."""
        return cls(
            first_session=config.first_session_step(),
            interval=config.session_interval,
            steps=config.steps,
            budget=config.feedback,
            session_size=config.session_size,
            kind=config.schedule,
            first_query=config.seed_steps,
            queue_min=config.queue_min,
            queue_max=config.queue_max,
            spend_by=config.spend_by,
        )

    @property
    def continuous(self) -> bool:
        """Whether pairs are kept ready ahead of labellers (rather than asked in sessions)."""
        return self.kind == "continuous"

    def next_session_step(self, last_session: int | None) -> int:
        """`sessions`: env step of the session after `last_session` (None: before the first).

        A session starts on the first step at or past its due step and the wait for labels
        takes no steps, so session k starts at exactly `first_session + k * interval`.
        """
        return self.first_session + (0 if last_session is None else last_session + 1) * self.interval

    def allowance(self, env_step: int) -> int:
        """`continuous`: how many pairs the run may have asked by `env_step` (skips not counted)."""
        if env_step < self.first_query:
            return 0
        head = min(self.queue_max, self.budget)
        fraction = min(1.0, (env_step - self.first_query) / self._spend_span())
        return min(self.budget, head + math.floor((self.budget - head) * fraction))

    def last_ask_step(self) -> int:
        """The env step by which the whole budget has been asked, if labels keep pace (a session
        starts when it is due; in `continuous`, the allowance reaches the budget)."""
        if self.budget <= 0:
            return 0
        if self.continuous:
            return self.step_for(self.budget - 1) or self.first_query
        sessions = math.ceil(self.budget / self.session_size)
        return self.next_session_step(sessions - 2) if sessions > 1 else self.first_session

    def step_for(self, asked: int) -> int | None:
        """`continuous`: the first env step whose allowance exceeds `asked` (None: never)."""
        if asked >= self.budget:
            return None
        head = min(self.queue_max, self.budget)
        if asked < head:
            return self.first_query
        fraction = (asked + 1 - head) / (self.budget - head)
        step = self.first_query + math.ceil(fraction * self._spend_span())
        while step > self.first_query and self.allowance(step - 1) > asked:  # float rounding
            step -= 1
        return step

    def _spend_span(self) -> int:
        return max(1, round(self.spend_by * self.steps) - self.first_query)

    def behind(self, env_step: int, labels_used: int) -> int:
        """`continuous`: how many pairs the labels given trail the pace by at `env_step`."""
        return max(0, self.allowance(env_step) - labels_used)

    def to_ask(self, env_step: int, labels_used: int, waiting: int) -> int:
        """`continuous`: pairs to ask now, given the labels used and the pairs still waiting.

        Zero while at least `queue_min` wait; otherwise enough to fill the queue to `queue_max`,
        within the pace (which is within the budget).
        """
        if waiting >= self.queue_min:
            return 0
        asked = labels_used + waiting
        return max(0, min(self.queue_max - waiting, self.allowance(env_step) - asked))


def advice(config: TrainConfig) -> list[str]:
    """Settings that are valid but probably not what was meant, a line each: printed when a run
    starts, never fatal. (Here rather than in `rune.config`, as the notes are about when the
    schedule asks: the configuration stays below the schedule.)"""
    notes = []
    aligned = config.selector == "policy-aligned" or config.hybrid_replay > 0
    window = config.aligned_episodes * config.max_episode_steps
    last_ask = Schedule.of(config).last_ask_step()
    if aligned and config.method != "task-reward" and window >= last_ask:
        notes.append(
            f"--aligned-episodes {config.aligned_episodes} episodes of {config.max_episode_steps} steps "
            f"hold {window} transitions, more than the buffer holds until the last pairs are asked "
            f"(about step {last_ask}): policy-aligned queries and hybrid replay draw from the whole "
            f"buffer in this run; fewer --aligned-episodes keep them on the policy's recent behaviour"
        )
    if config.overlap > 0 and not config.teacher.human and len(config.crowd) < 2:
        notes.append(
            f"--overlap {config.overlap} asks pairs of a second labeller, and this run has one scripted "
            "labeller: no overlap is asked; name two or more with --crowd"
        )
    return notes
