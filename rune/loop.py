"""The loop every algorithm shares (`RunLoop`): phases, feedback on either schedule, evaluation,
checkpoints, pauses; and what it is made of (progress counters, the exploration bonus, the events
it writes).

`rune.train` builds on it with PEBBLE's SAC (`Trainer`) and `rune.train_ppo` with PrefPPO: both
sit above this module, so neither imports the other.
"""

from __future__ import annotations

import abc
import dataclasses
import pickle
import threading
import time
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, Generic, Literal, Protocol, TypeVar

import numpy as np
import torch

from rune import metrics
from rune.buffer import BufferSpec, ReplayBuffer
from rune.collect import Collector, EvalStats, Policy, evaluate
from rune.config import TrainConfig, check_observation_entries, one_line
from rune.epic import Coverage, coverage_from_random_policy, epic_distance_to_true
from rune.families import open_task
from rune.feedback import FeedbackLoop, reward_metrics
from rune.files import atomic_write
from rune.intrinsic import ExponentialDecay, IntrinsicReward, StateEntropyReward, make_intrinsic
from rune.metrics import MetricsLog
from rune.reward_model import RewardEnsemble, RewardTrainStats
from rune.rundir import RunDir
from rune.schedule import Schedule
from rune.store import Store

Phase = Literal[
    "collecting",
    "pre-training",
    "waiting for labels",
    "training the reward model",
    "relabelling",
    "learning",
    "paused",
    "done",
]
"""What the trainer is doing, as shown to people."""

Labeller = Callable[[], object]
"""Answers whatever queries are pending when called (a scripted teacher in headless runs)."""


@dataclasses.dataclass
class Progress:
    """The loop's counters; saved in every checkpoint."""

    env_step: int = 0
    """Environment steps taken."""
    episode: int = 0
    """Episodes started."""
    session: int = 0
    """Next feedback session number."""
    awaiting: int | None = None
    """A session whose queries are asked but not yet all answered and learned from."""
    next_session_step: int = 0
    """Environment step of the next feedback session."""
    next_eval_step: int = 0
    """Environment step of the next evaluation."""
    last_success: float = 0.0
    """Latest evaluation's success rate."""
    sessions_trained: int = 0
    """Trainings of the reward model so far (the version of its rewards in the buffer)."""
    pretrained: bool = False
    """Pre-training has ended: the agent learns from the learned reward."""
    labels_trained: int = 0
    """Labels (skips not counted) the reward model last trained on."""
    relabel_next: int | None = None
    """`continuous`: the next buffer slot of a relabelling pass under way (None: none is)."""
    seconds: float = 0.0
    """Wall seconds the run has spent in this and earlier processes, up to the last evaluation or
    checkpoint."""
    eval_seconds: float = 0.0
    """Of those, the seconds spent in evaluations."""
    held_seconds: float = 0.0
    """`continuous`: wall seconds training held for labels that trailed the pace (`hold_behind`)."""


class CheckpointError(RuntimeError):
    """A checkpoint that could not be written or read; the message says what to do."""


class Stopped(Exception):
    """The run was asked to stop (`rune train` got SIGTERM) and checkpointed where it stood."""


StopSignal = threading.Event
"""Set from outside (a signal handler) to have the loop checkpoint and raise `Stopped` at its next step."""


class Agent(Policy, Protocol):
    """What the shared loop needs of an agent: acting, and its state for checkpoints."""

    def state_dict(self) -> Any: ...  # each agent's own typed record (`SACState`, PPO's dict)

    def load_state_dict(self, state: Any) -> None: ...


AgentT = TypeVar("AgentT", bound=Agent)
POSTFIX_EVERY = 100
"""Env steps between updates of the progress bar's phase, success and label count."""
PAUSE_CHECK_EVERY = 50
"""Env steps between checks of whether the app paused the run (PPO checks once per rollout)."""
PAUSE_POLL_SECONDS = 0.5
"""How often a paused run checks whether it may continue."""
HOLD_POLL_SECONDS = 0.05
"""How often training held for labels (`hold_behind`) looks for new ones."""
HOLD_HEARTBEAT_SECONDS = 1.0
"""How often training held for labels tells the app it is alive (a write to the store) and looks
whether the app paused the run."""
RELABEL_CHUNK = 2048
"""`continuous`: buffer slots relabelled per environment step after a reward training, so SAC
never stops for a whole pass (about 1 ms per thousand slots on two cores)."""


EVAL_CLIP_EVENT = "eval-episode"
"""The event announcing a recorded evaluation episode: `"<segment id> <env step> solved|not solved"`,
or `"<segment id> <env step> return R"` for a task without a success flag."""


_DAMAGED = (RuntimeError, ValueError, EOFError, KeyError, TypeError, AttributeError, IndexError)
"""What reading a truncated, empty or wrong-shaped checkpoint or buffer raises (torch, numpy, and the
state dicts' own checks)."""


def _damaged(file: Path, error: BaseException) -> CheckpointError:
    """One line naming a checkpoint file that cannot be read, and what to do."""
    reason = one_line(error).split(". ")[0]  # torch's zip errors go on for four more sentences
    return CheckpointError(
        f"{file} cannot be read ({reason}): it is damaged or from another run; restore it from a copy, "
        "or start the run again in a new --run-dir"
    )


def _missing(error: FileNotFoundError, run_dir: Path) -> CheckpointError:
    return CheckpointError(
        f"{error.filename} is missing, so {run_dir} cannot resume: start the run again in a new --run-dir"
    )


def _crossed(before: int, after: int, every: int) -> bool:
    """Whether a multiple of `every` lies in (before, after]."""
    return after // every > before // every


class RunLoop(abc.ABC, Generic[AgentT]):
    """One run's loop, shared by every algorithm, in Stable-Baselines3's manner.

    `__init__` builds what every algorithm shares (environments, buffer, reward ensemble,
    exploration bonus, feedback loop, metrics) and `run` runs the phases: pauses, feedback
    sessions, evaluations and checkpoints fall between calls of `advance`. A subclass supplies
    what differs: its agent and buffer size, `advance` (one environment step and gradient step
    for SAC, one rollout and its epochs for PPO) and `learned_from_session` (what the agent does
    once the reward model has learnt from a session).
    """

    def __init__(self, config: TrainConfig, store: Store, run_id: str, labeller: Labeller | None) -> None:
        self.config, self.store, self.run_id = config, store, run_id
        self.run_dir = config.resolved_run_dir()
        self.files = RunDir(self.run_dir)
        self.device = torch.device(config.device)
        self.rng = np.random.default_rng(config.seed)
        self.last_checkpoint = self.clock = time.monotonic()
        limit = config.max_episode_steps
        self.env = open_task(config.task, config.seed, limit, config.goals)
        self.eval_env = open_task(config.task, config.seed + 10_000, limit, config.goals)
        obs_dim, act_dim = self.env.obs_dim, self.env.act_dim
        self.buffer = ReplayBuffer(BufferSpec(self.buffer_capacity(), obs_dim, act_dim, self.env.physics_dim))
        self.agent = self.make_agent(obs_dim, act_dim)
        self.ensemble = RewardEnsemble(
            obs_dim,
            act_dim,
            n_members=config.ensemble_size,
            device=self.device,
            generator=torch.Generator().manual_seed(config.seed + 2),
            actions=config.reward_inputs == "obs-act",
        )
        self.intrinsic = _intrinsic_for(config, obs_dim, act_dim, self.device, self.reference_states)
        check_observation_entries(config, obs_dim)
        self.state_entropy = StateEntropyReward(k=config.knn_k, device=self.device, dims=config.entropy_dims)
        self.beta = ExponentialDecay(*config.bonus_weight())
        self.feedback = FeedbackLoop(config, store, run_id, self.ensemble, labeller)
        self.metrics = MetricsLog(store, run_id, self.files.metrics)
        self.schedule = Schedule.of(config)
        self.progress = Progress(
            next_session_step=self.schedule.first_session, next_eval_step=config.eval_every
        )
        self.coverage: Coverage | None = None
        if config.epic_samples > 0:
            epic_rng = np.random.default_rng(config.seed + 5)
            self.coverage = coverage_from_random_policy(self.eval_env, config.epic_samples, epic_rng)
        self.phase: Phase | None = None
        self._collector: Collector | None = None  # `run` starts it: starting resets the environment
        self.asks_labels = config.method != "task-reward"
        self.continuous = self.asks_labels and self.schedule.continuous
        self.next_check = 0
        self.labels_remain = True
        """Whether the budget had labels left at the last look (hybrid replay stops once it has none)."""
        self._stop: StopSignal | None = None

    # What each algorithm supplies.

    @abc.abstractmethod
    def buffer_capacity(self) -> int:
        """Transitions the buffer holds."""

    @abc.abstractmethod
    def make_agent(self, obs_dim: int, act_dim: int) -> AgentT:
        """The algorithm's agent, seeded from the run's seed."""

    @abc.abstractmethod
    def advance(self) -> None:
        """Take the next environment steps (through `env_step`) and learn from them."""

    @abc.abstractmethod
    def learned_from_session(self, first: bool) -> None:
        """What the agent does after a reward update (`first`: the one that ends pre-training)."""

    def learner_metrics(self) -> dict[str, float]:
        """The learner's own state worth logging at each evaluation (none unless a subclass says)."""
        return {}

    # The loop.

    def run(self, progress_bar: bool, stop: StopSignal | None = None) -> None:
        """Train until the step budget is spent, then evaluate once more and checkpoint.

        Raises:
            Stopped: `stop` was set; the loop checkpointed between two steps first.
        """
        from tqdm import tqdm

        p, c = self.progress, self.config
        self._stop = stop
        self._collector = Collector(self.env, self.buffer, p.episode)
        bar = tqdm(
            total=c.steps, initial=p.env_step, disable=not progress_bar, unit="step", dynamic_ncols=True
        )
        if p.awaiting is not None:
            self.finish_session(p.awaiting)
        while p.env_step < c.steps:
            if stop is not None and stop.is_set():
                bar.close()
                self.save_checkpoint()
                raise Stopped(f"stopped at step {p.env_step} of {c.steps} with a checkpoint")
            if p.env_step >= self.next_check:
                self.hold_while_paused()
                if self.continuous:
                    self.feedback_as_labels_arrive()
                self.next_check = p.env_step + PAUSE_CHECK_EVERY
            if self.session_due():
                self.feedback_session()
            before = p.env_step
            self.advance()
            if p.env_step >= p.next_eval_step:
                self.evaluate()
            if _crossed(before, p.env_step, c.checkpoint_every) or self.checkpoint_due():
                self.save_checkpoint()
            bar.update(p.env_step - before)
            if progress_bar and _crossed(before, p.env_step, POSTFIX_EVERY):  # counting labels is a query
                bar.set_postfix(
                    phase=self.phase,
                    **({"success": f"{p.last_success:.2f}"} if self.env.has_success else {}),
                    labels=f"{self.feedback.labels_used()}/{c.feedback}",
                    refresh=False,
                )
        bar.close()
        if self.continuous:
            self.store.close_open_sessions(self.run_id)  # the run learns from no more labels
        if p.next_eval_step != p.env_step + c.eval_every:  # not evaluated at this very step
            due = p.next_eval_step
            self.evaluate()
            p.next_eval_step = due  # on the run's grid still: trained on longer, it evaluates there
        self.save_checkpoint()
        self.set_phase("done")

    @property
    def collector(self) -> Collector:
        """The collector of the training environment, started by `run`."""
        if self._collector is None:
            raise RuntimeError("the loop has not started: call run()")
        return self._collector

    def session_due(self) -> bool:
        """Whether a feedback session should start now (`sessions` schedule)."""
        p = self.progress
        if not self.asks_labels or self.continuous or p.env_step < p.next_session_step:
            return False
        return self.feedback.budget_left() > 0

    def feedback_as_labels_arrive(self) -> None:
        """`continuous`: take in new labels (`take_labels`); then, with `hold_behind` set, hold
        while the labels given trail the pace by more than it, taking them in as they come, until
        they catch up, `hold_limit` seconds of holding are spent, or the run is stopped. A pause
        from the app during a hold is kept, and its time not counted as held."""
        used = self.take_labels()
        c, p = self.config, self.progress
        if not c.hold_behind or self.schedule.behind(p.env_step, used) <= c.hold_behind:
            return
        previous, beat = self.phase, time.monotonic()
        self.set_phase("waiting for labels")
        while self.schedule.behind(p.env_step, used) > c.hold_behind and p.held_seconds < c.hold_limit:
            if self._stop is not None and self._stop.is_set():
                break
            then = time.monotonic()
            time.sleep(HOLD_POLL_SECONDS)
            used = self.take_labels()
            p.held_seconds += time.monotonic() - then
            if time.monotonic() - beat >= HOLD_HEARTBEAT_SECONDS:
                self.hold_while_paused()  # tells the app the trainer is alive
                beat = time.monotonic()
        if previous is not None:
            self.set_phase(previous)

    def take_labels(self) -> int:
        """`continuous`: top the queue of pairs up, retrain on new labels, end pre-training when
        due; return the labels used.

        Nothing here waits: pairs are asked within the schedule's pace, a scripted teacher answers
        what is pending at once, and the reward model retrains every `retrain_every` new labels
        (and once more on the last ones when the budget is spent).
        """
        p, c = self.progress, self.config
        used = self.feedback.labels_used()
        self.labels_remain = used < c.feedback
        if not self.labels_remain:
            self.take_the_freed_cores()
        self.top_up(used)
        if self.feedback.answer_pending():
            used = self.feedback.labels_used()
        new = used - p.labels_trained
        if new >= c.retrain_every or (new > 0 and used >= c.feedback):
            self.retrain(refit_epochs=c.refit_epochs if used >= c.feedback else 0)
        if not p.pretrained and p.sessions_trained > 0 and p.env_step >= self.schedule.first_session:
            self.learned_from_session(first=True)
            p.pretrained = True
        return used

    def top_up(self, used: int) -> None:
        """`continuous`: put pairs to labellers as the queue and the pace allow, those held back
        first; with `ask_ahead`, while the pace is what keeps the queue short, hold up to that many
        more back, chosen now, so that the app has them rendered when the pace opens them."""
        p, c = self.progress, self.config
        waiting = self.store.pending_count(self.run_id)
        n = self.schedule.to_ask(p.env_step, used, waiting)
        ahead = more = 0
        if c.ask_ahead:
            released = self.store.release_ahead(self.run_id, n)
            n, waiting = n - released, waiting + released
            ahead = self.store.ahead_count(self.run_id)
            if self.schedule.allowance(p.env_step) <= used + waiting + n < used + c.queue_max:
                more = max(0, min(c.ask_ahead - ahead, c.feedback - used - waiting - n - ahead))
        if n + more > 0 and self.feedback.ask(
            self.buffer, p.session, first=p.sessions_trained == 0, n=n, ahead=more
        ):
            p.session += 1

    def take_the_freed_cores(self) -> None:
        """With the budget spent nothing is left to render: train on `threads_when_spent` threads."""
        wanted = self.config.threads_when_spent
        if wanted and torch.get_num_threads() != wanted:
            torch.set_num_threads(wanted)

    def retrain(self, refit_epochs: int = 0) -> None:
        """`continuous`: train the ensemble on every label so far, warm or (`refit_epochs`, once the
        budget is spent) cold; then relabel the buffer a chunk per step."""
        previous = self.phase
        if refit_epochs:  # many epochs, not a warm training's few: the page says what holds the run
            self.set_phase("training the reward model")
        stats = self.feedback.train_reward(self.progress.labels_trained, refit_epochs)
        if refit_epochs and previous is not None:
            self.set_phase(previous)
        if stats is None:
            return
        self.trained(stats)
        if self.progress.pretrained:
            self.progress.relabel_next = 0

    def env_step(self, action: np.ndarray) -> None:
        """One environment step into the buffer; a finished episode's true return into the metrics."""
        p = self.progress
        finished = self.collector.step(action)
        p.env_step += 1
        p.episode = self.collector.episode
        if finished is not None:
            success = finished.success if self.env.has_success else None
            self.metrics.log(p.env_step, metrics.episode_metrics(finished.true_return, success))

    def reference_states(self) -> torch.Tensor:
        """A uniform sample of the buffer's states, (STATENT_REFERENCE, obs_dim), for `statent`."""
        slots = self.rng.integers(0, self.buffer.size, size=STATENT_REFERENCE)
        return torch.from_numpy(self.buffer.obs[slots]).to(self.device)

    def set_phase(self, phase: Phase) -> None:
        """Record a phase change (the app shows it)."""
        if phase != self.phase:
            self.phase = phase
            self.store.add_event(self.run_id, "phase", phase)

    def save_checkpoint(self) -> None:
        """Write agent, ensemble, counters, RNG and buffer, each atomically.

        A failed write (a full disk) leaves no temporary file and the previous checkpoint in
        place, so the run resumes from there once there is room.
        """
        self.last_checkpoint = time.monotonic()
        self.tick()
        try:
            self.buffer.save(self.files.buffer)
            atomic_write(self.files.checkpoint, lambda tmp: torch.save(self._checkpoint_state(), tmp))
        except OSError as error:
            then = "continue with --resume" if self.files.checkpoint.exists() else "start it again"
            raise CheckpointError(
                f"could not write the checkpoint in {self.run_dir} ({error.strerror or error}): "
                f"make room, then {then}"
            ) from error

    def tick(self) -> float:
        """Add the wall time since the last tick to `progress.seconds`; return that time."""
        now = time.monotonic()
        elapsed, self.clock = now - self.clock, now
        self.progress.seconds += elapsed
        return elapsed

    def checkpoint_due(self) -> bool:
        """Whether `checkpoint_minutes` have passed since the last checkpoint."""
        return time.monotonic() - self.last_checkpoint >= 60 * self.config.checkpoint_minutes

    def _checkpoint_state(self) -> dict[str, object]:
        return {
            "progress": dataclasses.asdict(self.progress),
            "agent": self.agent.state_dict(),
            "ensemble": self.ensemble.state_dict(),
            "state_entropy": self.state_entropy.state_dict(),
            "intrinsic": self.intrinsic.state_dict(),
            "rng": self.rng.bit_generator.state,
            "checks_rng": self.feedback.checks_rng.bit_generator.state,
            "feedback_rng": self.feedback.rng.bit_generator.state,
        }

    def load_checkpoint(self) -> None:
        """Continue from the run directory's last checkpoint.

        Loading runs no code from the file (`weights_only`): a checkpoint is tensors and plain data.

        Raises:
            CheckpointError: A file is missing, damaged or from another run; the message names it.
        """
        checkpoint, buffer = self.files.checkpoint, self.files.buffer
        try:
            with warnings.catch_warnings():  # torch warns of pickle protocols it may not read
                warnings.simplefilter("ignore", UserWarning)
                state = torch.load(checkpoint, map_location=self.device, weights_only=True)
            self._restore(state)
        except FileNotFoundError as error:
            raise _missing(error, self.run_dir) from error
        except pickle.UnpicklingError as error:
            raise CheckpointError(
                f"{checkpoint} cannot be read: it holds objects other than tensors and plain "
                "data, so rune did not write it; nothing of it was run. Start the run again in a new "
                "--run-dir"
            ) from error
        except _DAMAGED as error:
            raise _damaged(checkpoint, error) from error
        try:
            self.buffer.load(buffer)
        except FileNotFoundError as error:
            raise _missing(error, self.run_dir) from error
        except (*_DAMAGED, zipfile.BadZipFile) as error:
            raise _damaged(buffer, error) from error

    def _restore(self, state: Any) -> None:
        """Take up the counters, models and generator of a loaded checkpoint."""
        stored = state["progress"]  # checkpoints from before `pretrained` ended it with the first session
        self.progress = Progress(**{"pretrained": stored["sessions_trained"] > 0, **stored})
        self.agent.load_state_dict(state["agent"])
        self.ensemble.load_state_dict(state["ensemble"])
        self.state_entropy.load_state_dict(state["state_entropy"])
        self.rng.bit_generator.state = state["rng"]
        if "checks_rng" in state:  # checkpoints from before the labellers' checks have none
            self.feedback.checks_rng.bit_generator.state = state["checks_rng"]
        if "feedback_rng" in state:  # checkpoints from before feedback drew apart go on with a fresh stream
            self.feedback.rng.bit_generator.state = state["feedback_rng"]
        if "intrinsic" in state:  # PrefPPO checkpoints from before the shared loop have none (stateless)
            self.intrinsic.load_state_dict(state["intrinsic"])
        # Queries asked after the checkpoint are in the store: never ask them again, and in
        # `sessions` wait for them (in `continuous` they are simply still in the queue).
        last = self.store.last_session(self.run_id)
        if last is not None and last >= self.progress.session:
            self.progress.session = last + 1
            self.progress.awaiting = None if self.continuous else last
        # A new episode starts on resume: the interrupted one is cut off where the buffer ends.
        self.progress.episode += 1
        self._replay_resets()

    def _replay_resets(self) -> None:
        """Put both tasks' generators where the run left them by making again the resets they made
        (one per episode started, one per evaluation episode logged up to the checkpoint): a
        resumed run then meets the placements an uninterrupted one would, not its first episodes'
        again. A reset costs milliseconds; a run of 500k steps makes about 6000."""
        p, c = self.progress, self.config
        evaluations = sum(m.step <= p.env_step for m in self.store.metrics(self.run_id, metrics.EVAL_RETURN))
        for _ in range(p.episode):
            self.env.reset()
        for _ in range(evaluations * c.eval_episodes):
            self.eval_env.reset()

    def feedback_session(self) -> None:
        """Ask a session's queries and learn from their answers."""
        p = self.progress
        session = p.session
        self.feedback.ask(self.buffer, session, first=p.sessions_trained == 0)
        p.awaiting, p.session = session, session + 1
        p.next_session_step = p.env_step + self.config.session_interval
        self.save_checkpoint()
        self.finish_session(session)

    def finish_session(self, session: int) -> None:
        """Wait for a session's labels, train the ensemble on all labels so far, then let the agent follow."""
        first = self.progress.sessions_trained == 0
        self.set_phase("waiting for labels")
        self.feedback.wait(session, heartbeat=lambda: self.store.heartbeat(self.run_id))
        self.set_phase("training the reward model")
        self.labels_remain = self.feedback.budget_left() > 0
        refit = 0 if self.labels_remain else self.config.refit_epochs
        stats = self.feedback.train_reward(self.progress.labels_trained, refit)
        self.store.close_session(self.run_id, session)
        self.progress.awaiting = None
        if stats is None:  # every answer was a skip: nothing to learn from yet
            return
        self.trained(stats)
        self.learned_from_session(first)
        self.progress.pretrained = True
        self.save_checkpoint()

    def trained(self, stats: RewardTrainStats) -> None:
        """Count a reward training (the model's version from here on) and log what it did."""
        p = self.progress
        p.sessions_trained += 1
        p.labels_trained = stats.n_labels
        self.metrics.log(p.env_step, reward_metrics(stats))

    def evaluate(self) -> None:
        """Deterministic episodes; success rate, true return and the wall time so far into the metrics."""
        self.tick()
        c = self.config
        stats: EvalStats = evaluate(self.agent, self.eval_env, c.eval_episodes, record_first=c.show_eval)
        p = self.progress
        if stats.first_episode is not None:
            segment_id = self.store.add_segment(self.run_id, stats.first_episode)
            outcome = "solved" if stats.first_success else "not solved"
            if not self.eval_env.has_success:
                outcome = f"return {stats.first_return:.1f}"
            self.store.add_event(self.run_id, EVAL_CLIP_EVENT, f"{segment_id} {p.env_step} {outcome}")
        p.eval_seconds += self.tick()
        p.last_success, p.next_eval_step = stats.success_rate, p.env_step + self.config.eval_every
        values = {
            **({metrics.EVAL_SUCCESS: stats.success_rate} if self.eval_env.has_success else {}),
            metrics.EVAL_RETURN: stats.mean_return,
            metrics.LABELS: float(self.feedback.labels_used()),
            metrics.BETA: self.beta(p.env_step),
            metrics.SECONDS: p.seconds,
            metrics.EVAL_SECONDS: p.eval_seconds,
            **({metrics.HELD_SECONDS: p.held_seconds} if self.config.hold_behind else {}),
        }
        values.update(self.learner_metrics())
        if self.coverage is not None and p.sessions_trained > 0:
            values[metrics.REWARD_EPIC] = epic_distance_to_true(
                lambda o, a: self.ensemble.predict(o, a)[0], self.coverage
            )
        self.metrics.log(p.env_step, values)
        self.store.heartbeat(self.run_id)

    def hold_while_paused(self) -> None:
        """Hold while the run is paused from the app, then restore the phase it was in."""
        self.store.heartbeat(self.run_id)
        previous = self.phase
        while (run := self.store.get_run(self.run_id)) is not None and run.status == "paused":
            self.set_phase("paused")
            time.sleep(PAUSE_POLL_SECONDS)
        if previous is not None and self.phase == "paused":
            self.set_phase(previous)


STATENT_REFERENCE = 512
"""States of the buffer the `statent` baseline searches for neighbours, drawn afresh per batch (the
RUNE paper's appendix, after RE3)."""


def _intrinsic_for(
    config: TrainConfig,
    obs_dim: int,
    act_dim: int,
    device: torch.device,
    reference: Callable[[], torch.Tensor],
) -> IntrinsicReward:
    """The method's exploration bonus (`pebble` has none); `reference` draws states of the buffer."""
    name = {"pebble": "none", "task-reward": "none"}.get(config.method, config.method)
    options: dict[str, object] = {"k": config.knn_k, "reference": reference} if name == "statent" else {}
    generator = torch.Generator().manual_seed(config.seed + 3)
    return make_intrinsic(name, obs_dim, act_dim, device, generator, **options)
