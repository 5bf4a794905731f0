"""The PEBBLE/RUNE training loop (Algorithm 1 of the paper) as a short sequence of named phases,
and `run_training`, which runs (or resumes) one run of any algorithm.

Phases, in order: random seed steps; unsupervised pre-training on a k-NN state-entropy reward;
then SAC updates on `r_ext + beta_t * r_int` with the learned reward. Labels come on the run's
schedule (`rune.schedule`): in `sessions`, every `session_interval` steps from the end of
pre-training while the budget lasts (ask queries through the store, wait for labels, train the
reward ensemble, relabel the buffer); in `continuous`, pairs are kept ready from the end of the
seed steps, the ensemble retrains every `retrain_every` new labels and the buffer is relabelled a
chunk per step, and the loop never waits. Everything needed to resume lives in the run directory.

What every algorithm shares is `rune.loop.RunLoop`; this module adds SAC's (`Trainer`) and takes
PrefPPO's from `rune.train_ppo`, and keeps the loop's names importable from here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import sqlite3
import sys
import threading
from collections.abc import Callable
from typing import Any, Protocol

import torch

from rune import metrics
from rune.config import ConfigError, TrainConfig, one_line, validate, validate_for_task
from rune.families import check_task
from rune.loop import (
    EVAL_CLIP_EVENT,
    RELABEL_CHUNK,
    CheckpointError,
    Labeller,
    Phase,
    Progress,
    RunLoop,
    Stopped,
    StopSignal,
)
from rune.rundir import RunDir, RunLock, RunLockedError, new_run_record
from rune.runtime import retain_freed_memory
from rune.sac import SAC, Batch
from rune.schedule import advice
from rune.store import Store, StoreError
from rune.tasks import UnknownTaskError
from rune.train_ppo import PPOTrainer

__all__ = [
    "EVAL_CLIP_EVENT", "TRAINERS", "CheckpointError", "Labeller", "LabellerFactory", "Phase", "Progress",
    "RunLoop", "StopSignal", "Stopped", "Trainer", "run_training", "train_main",
]  # fmt: skip


class Trainer(RunLoop[SAC]):
    """PEBBLE/RUNE: SAC with one gradient step per environment step, one method per phase of Algorithm 1."""

    def buffer_capacity(self) -> int:
        """Every transition of the run: PEBBLE relabels them all after each session."""
        return self.config.steps

    def make_agent(self, obs_dim: int, act_dim: int) -> SAC:
        """SAC of `--sac`."""
        return SAC(obs_dim, act_dim, self.config.sac, self.device, seed=self.config.seed)

    def learner_metrics(self) -> dict[str, float]:
        """The temperature, and the policy's entropy in its latest update (once there is one)."""
        stats = self.agent.last_actor_stats
        if stats is None:
            return {}
        return {metrics.SAC_ALPHA: stats.alpha, metrics.SAC_ENTROPY: stats.entropy}

    def advance(self) -> None:
        """One environment step, then one gradient step of the phase's kind."""
        random_phase = self.progress.env_step < self.config.seed_steps
        self.env_step(self.collector.act(None if random_phase else self.agent, self.rng))
        if random_phase:
            self.set_phase("collecting")
        elif not self.asks_labels:
            self.task_reward_steps()
        elif not self.progress.pretrained:
            self.set_phase("pre-training")
            self.gradient_steps(self.pretrain_step)
        else:
            self.set_phase("learning")
            self.gradient_steps(self.policy_step)

    def gradient_steps(self, step: Callable[[], None]) -> None:
        """`--sac.updates-per-step` gradient steps of one kind, each on a fresh batch."""
        for _ in range(self.config.sac.updates_per_step):
            step()

    def pretrain_step(self) -> None:
        """SAC on the normalised k-NN state-entropy reward (PEBBLE's unsupervised phase)."""
        batch = self.buffer.sample(self.config.sac.sizes.batch_size, self.rng, self.device)
        reference = torch.from_numpy(self.buffer.obs[: self.buffer.size]).to(self.device)
        reward = self.state_entropy(batch.obs, reference)
        self.agent.update(dataclasses.replace(batch, ext_reward=reward, int_reward=torch.zeros_like(reward)))

    def policy_step(self) -> None:
        """SAC on the learned reward plus the method's intrinsic bonus.

        The transitions collected since the last labelling get the current ensemble's mean and std
        first (as the reference's `r_hat_std` at every step does), so no sampled transition holds a
        reward nobody computed.
        """
        p = self.progress
        if p.relabel_next is not None:
            p.relabel_next = self.feedback.relabel_chunk(
                self.buffer, p.sessions_trained, p.relabel_next, RELABEL_CHUNK
            )
        self.feedback.label_new(self.buffer, version=p.sessions_trained)
        batch = self.sample_batch()
        self.intrinsic.observe(batch)
        batch = dataclasses.replace(batch, int_reward=self.intrinsic.bonus(batch))
        self.agent.update(batch, beta=self.beta(self.progress.env_step))

    def sample_batch(self) -> Batch:
        """SAC's minibatch: uniform over the buffer, or QPA's hybrid of recent and all transitions
        while the label budget lasts (QPA's reference returns to uniform once it is spent)."""
        c = self.config
        size = c.sac.sizes.batch_size
        if c.hybrid_replay > 0 and self.labels_remain:
            recent = c.aligned_episodes * c.max_episode_steps
            return self.buffer.sample_hybrid(size, self.rng, self.device, recent, c.hybrid_replay)
        return self.buffer.sample(size, self.rng, self.device)

    def task_reward_steps(self) -> None:
        """`task-reward`'s gradient steps: on the task reward, after pre-training where
        `--task-reward-pretrain` asks for it, its critics reset at the end as PEBBLE's are."""
        p = self.progress
        if self.config.task_reward_pretrain and not p.pretrained:
            if p.env_step < self.schedule.first_session:
                self.set_phase("pre-training")
                self.gradient_steps(self.pretrain_step)
                return
            self.fresh_critics(self.task_reward_batch, self.task_reward_step)
            p.pretrained = True
        self.set_phase("learning")
        self.gradient_steps(self.task_reward_step)

    def task_reward_batch(self) -> Batch:
        """A uniform minibatch with the environment's own reward."""
        return self.buffer.sample(self.config.sac.sizes.batch_size, self.rng, self.device, task_reward=True)

    def task_reward_step(self) -> None:
        """SAC on the environment's own reward: the `task-reward` upper bound."""
        self.agent.update(self.task_reward_batch())

    def learned_from_session(self, first: bool) -> None:
        """Relabel the whole buffer with the new ensemble; after pre-training, fresh critics."""
        self.set_phase("relabelling")
        self.feedback.relabel(self.buffer, version=self.progress.sessions_trained)
        self.progress.relabel_next = None
        if first:  # PEBBLE: the pre-trained critic valued the entropy reward
            self.fresh_critics(self.sample_batch, self.policy_step)

    def fresh_critics(self, batch: Callable[[], Batch], step: Callable[[], None]) -> None:
        """PEBBLE's reset at the end of pre-training: fresh critics (their batch statistics from
        `batch()`, for critics that keep any), then `--reset-updates` gradient steps of `step`."""
        self.agent.reset_critic(batch() if self.agent.resets_from_batch else None)
        self.set_phase("learning")
        for _ in range(self.config.reset_updates):
            step()


class RunTrainer(Protocol):
    """What `run_training` needs of a trainer, whichever algorithm it runs."""

    def load_checkpoint(self) -> None: ...

    def save_checkpoint(self) -> None: ...

    def run(self, progress_bar: bool, stop: StopSignal | None = None) -> None: ...


TrainerFactory = Callable[[TrainConfig, Store, str, Labeller | None], RunTrainer]
"""`(config, store, run_id, labeller) -> trainer`, as `Trainer` is called."""


TRAINERS: dict[str, TrainerFactory] = {"sac": Trainer, "ppo": PPOTrainer}
"""The trainer of each `--algo`: PEBBLE's SAC loop, or PrefPPO's rollouts."""


def _open_run(config: TrainConfig, store: Store) -> tuple[str, TrainConfig]:
    """Create the run in its store, or find the one to resume; its id and the configuration to train.

    A resume trains the stored configuration (`RunDir.resumed_config`) and writes nothing here: a
    refused one leaves the run as it was.
    """
    files = RunDir(config.resolved_run_dir())
    run_id = files.run_id
    run = store.get_run(run_id)
    checkpointed = files.checkpoint.exists()
    if config.resume:
        if run is None or not checkpointed:
            raise StoreError(f"nothing to resume in {config.resolved_run_dir()}: start it without --resume")
        resumed = files.resumed_config(config, run.config)
        started = files.stored_config(run.config).steps
        if resumed.steps > started:  # trained on to a new length: the store says so from now on
            note = f"trained on to {resumed.steps} steps (started for {started})"
            store.set_run_config(run_id, {**run.config, "steps": resumed.steps}, note)
        return run_id, resumed
    if run is not None and not checkpointed and store.last_session(run_id) is None:
        # Killed before its first checkpoint: nothing was trained or asked, so it starts afresh.
        store.set_run_status(run_id, "running")
        return run_id, config
    if run is not None:
        raise StoreError(
            f"{config.resolved_run_dir()} already holds run {run_id!r}: pass --resume, or another --run-dir"
        )
    store.create_run(run_id, new_run_record(config))
    for name in config.exclude:  # the operator's switch, set from the start
        store.set_excluded(run_id, name, True)
    store.set_run_status(run_id, "running")
    return run_id, config


LabellerFactory = Callable[[TrainConfig, Store, str], Labeller | None]
"""`(config, store, run_id) -> labeller`: who answers a run's queries (None: people, through the
store). The launcher passes the scripted teachers' (`teachers.labeller_for`); the library knows none."""


def run_training(
    config: TrainConfig,
    labeller_factory: LabellerFactory,
    stop: StopSignal | None = None,
    lock: RunLock | None = None,
) -> None:
    """Run (or resume) `config` to completion; errors are recorded in the store and re-raised.

    Raises:
        Stopped: `stop` was set: the run checkpointed and is `paused`, for `--resume` to continue.
    """
    check_task(config.task)
    validate(config)
    validate_for_task(config)
    for note in advice(config):
        print(f"rune: note: {note}", file=sys.stderr)
    run_dir = config.resolved_run_dir()
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"--run-dir {run_dir} is a file, not a directory: name a directory")
    run_dir.mkdir(parents=True, exist_ok=True)
    if config.threads:
        torch.set_num_threads(config.threads)
    retain_freed_memory()
    # The lock comes first: a second trainer is refused before it touches the run's status. A
    # launcher that starts this in a child (`rune serve`) took it before it started anything.
    with lock or RunDir(run_dir).lock(), Store.open(run_dir) as store:
        run_id, config = _open_run(config, store)
        trainer = _start(config, store, run_id, labeller_factory)
        try:
            trainer.run(progress_bar=config.progress, stop=stop)
            store.set_run_status(run_id, "finished")
        except Stopped:
            store.set_run_status(run_id, "paused")  # not failed: `--resume` continues it
            raise
        except BaseException as error:
            _record_error(store, run_id, error)
            raise


def _start(config: TrainConfig, store: Store, run_id: str, labeller_factory: LabellerFactory) -> RunTrainer:
    """The run's trainer: checkpointed at once when new (so a run killed at any moment can be
    resumed), or from its checkpoint on a resume, which then marks the run `running` again.

    A checkpoint that cannot be read refuses the resume: its line becomes the run's last error and
    the run keeps its status, since nothing of it ran.
    """
    try:
        trainer = TRAINERS[config.algo](config, store, run_id, labeller_factory(config, store, run_id))
        if not config.resume:
            trainer.save_checkpoint()
            return trainer
    except BaseException as error:
        _record_error(store, run_id, error)
        raise
    try:
        trainer.load_checkpoint()
    except CheckpointError as error:
        _record_error(store, run_id, error, fail=False)
        raise
    store.set_run_status(run_id, "running")
    return trainer


def _record_error(store: Store, run_id: str, error: BaseException, fail: bool = True) -> None:
    """Mark the run failed with `error` (`fail=False`: only record it); a store that cannot be written
    (a full disk) keeps it as it was."""
    with contextlib.suppress(StoreError, sqlite3.Error, OSError):  # the error still reaches the caller
        store.set_error(run_id, one_line(error), fail=fail)


def train_main(config: TrainConfig, labeller_factory: LabellerFactory) -> int:
    """`rune train`: a headless run with a scripted teacher; clear one-line errors on bad input."""
    if config.teacher.human:
        print("rune train: --teacher human needs people: use `rune serve` for that", file=sys.stderr)
        return 2
    stop = StopSignal()
    previous = _on_sigterm(stop.set)
    try:
        run_training(config, labeller_factory, stop)
    except Stopped as stopped:
        print(f"rune train: {stopped}; continue with --resume", file=sys.stderr)
        return 128 + signal.SIGTERM
    except (UnknownTaskError, ConfigError, StoreError, RunLockedError, CheckpointError) as error:
        print(f"rune train: {error}", file=sys.stderr)
        return 2
    except (OSError, sqlite3.Error) as error:
        print(
            f"rune train: {one_line(error)}; the run resumes with --resume once this is fixed",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        print("rune train: interrupted; continue with --resume", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0


def _on_sigterm(handler: Callable[[], None]) -> Any:
    """Call `handler` on SIGTERM (a service manager, `kill`) instead of dying at once; the handler
    it replaces, or None where signals cannot be caught (not the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, lambda signum, frame: handler())
