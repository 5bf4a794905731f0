"""Run configuration: one dataclass, one docstring per field, parsed by tyro for `rune train`."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Literal

import tyro

from rune.envs import Goals
from rune.ppo import PPOConfig
from rune.reliability import ReliabilityMode
from rune.sac import SACConfig

Method = Literal["rune", "pebble", "statent", "disagreement", "icm", "task-reward"]
"""`rune`: ensemble-std bonus; `pebble`: no bonus; `statent`, `disagreement`, `icm`: the paper's
exploration baselines; `task-reward`: SAC on the environment's own reward with no labels and no
pre-training (unless `--task-reward-pretrain`), the upper bound the paper's figures plot."""

ScheduleKind = Literal["sessions", "continuous"]
"""When labels are asked: in the paper's feedback sessions, or continuously ahead of people
(`rune.schedule` says how)."""

Preset = Literal["none", "paper"]
"""`none`: the options as given; `paper`: the RUNE paper's scripts' settings for the task and label
budget (`rune.presets` has the table)."""

Learner = Literal["paper", "crossq", "crossq-sb3"]
"""Named settings of the SAC learner (`rune.presets.LEARNERS`): `paper`, the RUNE paper's SAC;
`crossq`, CrossQ's critics and optimiser settings; `crossq-sb3`, those and sb3-contrib's actor and
temperature."""

PPO_METHODS: tuple[Method, ...] = ("rune", "pebble")
"""Methods PrefPPO supports (the paper compares PrefPPO with and without RUNE)."""


@dataclasses.dataclass(frozen=True)
class TeacherConfig:
    """Who labels a run: people, or one of B-Pref's scripted teachers with its parameters.

    A parameter left unset keeps the named teacher's preset (`teachers.scripted.TEACHERS`).
    """

    name: Annotated[str, tyro.conf.arg(aliases=("--teacher",))] = "oracle"
    """Who labels: a scripted teacher (oracle, noisy, myopic, mistake, skip, equal: B-Pref's
    models) or `human` (people in the browser, `rune serve` only)."""
    beta: Annotated[float | None, tyro.conf.arg(aliases=("--teacher-beta",))] = None
    """Rationality: the Bradley-Terry temperature of a stochastic teacher."""
    gamma: Annotated[float | None, tyro.conf.arg(aliases=("--teacher-gamma",))] = None
    """Myopic discount over a segment's steps (1 weighs all equally)."""
    eps: Annotated[float | None, tyro.conf.arg(aliases=("--teacher-eps",))] = None
    """Mistake probability (the label flipped)."""
    skip: Annotated[float | None, tyro.conf.arg(aliases=("--teacher-skip",))] = None
    """Skip threshold, a fraction of the recent-return margin."""
    equal: Annotated[float | None, tyro.conf.arg(aliases=("--teacher-equal",))] = None
    """Equal threshold, a fraction of the recent-return margin."""

    @property
    def human(self) -> bool:
        """Whether people label the run (through the app) rather than a scripted teacher."""
        return self.name == "human"

    def overrides(self) -> dict[str, float]:
        """The parameters set here, by the names `teachers.make_teacher` takes."""
        values = {name: getattr(self, name) for name in TEACHER_OPTIONS}
        return {name: value for name, value in values.items() if value is not None}


TEACHER_OPTIONS = tuple(field.name for field in dataclasses.fields(TeacherConfig) if field.name != "name")
"""The scripted teacher's parameters: `beta`, `gamma`, `eps`, `skip`, `equal`."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A PEBBLE/RUNE run. Defaults follow the paper's tables and its door-close script (1000 labels);
    `--preset paper` takes the script of the run's own task."""

    task: str = "door-close-v3"
    """The task: a MetaWorld v3 name (`door-close-v3`), `gym:ID` (a gymnasium MuJoCo environment,
    `gym:HalfCheetah-v5`), `dmc:DOMAIN-TASK` (a DeepMind Control Suite task, `dmc:walker-walk`) or
    `module:MODULE:FACTORY` (your own gymnasium environment over a MuJoCo model)."""
    goals: Goals = "paper"
    """MetaWorld's environment protocol (other families have one and ignore it): `paper` (B-Pref's
    and the RUNE paper's: a fresh goal placement every reset, goal hidden from the observation) or
    `mt1` (one of MT1's 50 fixed variations, goal observable)."""
    method: Method = "rune"
    """Exploration bonus added to the learned reward (or `task-reward`: no learned reward at all)."""
    algo: Literal["sac", "ppo"] = "sac"
    """RL algorithm: `sac` (PEBBLE) or `ppo` (PrefPPO)."""
    teacher: TeacherConfig = dataclasses.field(default_factory=TeacherConfig)
    """Who labels, and the scripted teacher's parameters."""
    feedback: int = 1000
    """Total label budget."""
    crowd: tuple[str, ...] = ()
    """Several scripted labellers sharing the budget instead of the one `--teacher`, each `PRESET`
    or `PRESET:PARAM=VALUE,...` (PARAM one of beta, gamma, eps, skip, equal), for example
    `--crowd oracle oracle mistake:eps=0.4`; each is named after its preset and place (`oracle-1`)."""
    overlap: float = 0.0
    """Share of the pairs asked that are also asked of a second labeller (an overlap check), to
    measure how the labellers agree; checks never count against the label budget."""
    repeat: float = 0.0
    """Share of the pairs asked that are asked again of the same labeller a few labels later, sides
    swapped (a repeat check), to measure how consistent each labeller is."""
    gold: int = 0
    """Gold pairs: this many of the first pairs with a clear true answer (the true reward) are asked
    of every labeller once, to measure them against the truth; never revealed on the page."""
    exclude: tuple[str, ...] = ()
    """Labellers whose labels never train the reward model, from the start of the run (they stay in
    the store and in exports, flagged): the Run tab's switch, set beforehand, for example
    `--exclude mistake-3`."""
    reliability: ReliabilityMode = "off"
    """How reward training uses each labeller's estimated reliability (`rune.reliability`): `off`,
    `weight` (each label weighted by its labeller's information, (1 - 2 eps)^2) or `model` (each
    label modelled as Bradley-Terry answered wrongly with its labeller's probability eps)."""
    preset: Preset = "none"
    """`paper`: the RUNE paper's run script for the task, from the one of the nearest label budget,
    sets `--steps`, `--session-size`, `--session-interval`, `--unsup-steps` (`--ppo.unsup-steps`),
    `--rho` and `--schedule sessions`, except those given other values here; tasks the paper did not
    run keep the defaults."""
    learner: Learner = "paper"
    """Named `--sac.*` settings: `paper` (the paper's SAC, the options as given), `crossq`
    (CrossQ, Bhatt et al. 2024: batch-renormalised critics without target critics, batch 256,
    learning rates 1e-3, Adam betas (0.5, 0.999), the actor stepped every third critic step; the
    learner study in BENCHMARKS.md), or `crossq-sb3` (that, with sb3-contrib's batch-renormalised
    actor, its temperature's start, learning rate, betas and loss, its log-std clip and `nn.Linear`
    initialisation); a `--sac.*` option given a value other than its default keeps it."""
    steps: int = 500_000
    """Environment steps in all, seed and pre-training steps included."""
    seed: int = 0
    """Seed of everything random in the run."""
    run_dir: Path | None = None
    """Where the store, checkpoints and metrics go; default runs/TASK-METHOD-sSEED."""
    resume: bool = False
    """Continue the run in run_dir from its last checkpoint."""
    seed_steps: int = 1000
    """Uniformly random steps before any learning (SAC; `--algo ppo` reads `--ppo.unsup-steps`)."""
    unsup_steps: int = 9000
    """Steps of unsupervised pre-training on the k-NN state-entropy reward (SAC; `--algo ppo`
    reads `--ppo.unsup-steps`)."""
    task_reward_pretrain: bool = False
    """`task-reward`: pre-train first, as PEBBLE does (`--unsup-steps` on the state-entropy reward,
    then fresh critics), so that a run on the task reward starts from the policy a learned-reward run
    meets its first labels with; separates what pre-training does from what the learned reward does."""
    schedule: ScheduleKind = "sessions"
    """When labels are asked: `sessions` (the paper's: `session_size` pairs every
    `session_interval` steps, training waits for them) or `continuous` (pairs kept ready ahead of
    people, the reward model retrained as labels arrive, nobody waits; `--algo sac` only)."""
    session_interval: int = 10_000
    """Environment steps between feedback sessions (`sessions`)."""
    session_size: int = 50
    """Queries asked per feedback session (`sessions`)."""
    queue_min: int = 4
    """`continuous`: more pairs are asked once fewer than this wait for a label."""
    queue_max: int = 10
    """`continuous`: most pairs waiting for a label at once (also the labels open from the start)."""
    retrain_every: int = 10
    """`continuous`: new labels between trainings of the reward model (warm-started)."""
    spend_by: float = 0.35
    """`continuous`: fraction of the run's steps by which the whole budget is open to labelling;
    the budget opens evenly from the seed steps to there."""
    hold_behind: int = 0
    """`continuous`: training holds while the labels given trail the pace by more than this many
    pairs, so that a labeller slower than the pace still labels the behaviour it was paced for
    (0: training never holds)."""
    hold_limit: float = 600.0
    """`continuous`: most wall seconds a run holds for labels, in all (`hold_behind`); past them it
    trains on without waiting."""
    ask_ahead: int = 0
    """`continuous`: pairs chosen (and rendered by the app) before the pace opens them, and held
    back until it does, so that a person faster than the pace finds each pair ready the moment it
    comes rather than waiting for it to be chosen and rendered (0: each pair is chosen when the
    pace opens it)."""
    segment_length: int = 50
    """Steps per segment shown in a query."""
    ensemble_size: int = 3
    """Members of the reward-model ensemble."""
    reward_inputs: Literal["obs-act", "obs"] = "obs-act"
    """What the learned reward reads of each step: `obs-act`, the observation and the action
    (PEBBLE's and RUNE's r(s, a)), or `obs`, the observation alone (r(s))."""
    selector: str = "disagreement"
    """Query selection: uniform, disagreement, entropy (B-Pref's: the members' mean entropy),
    entropy-of-mean (the entropy of the ensemble's mean preference) or policy-aligned (QPA's:
    uniform over the last `aligned_episodes` episodes); the first session is always uniform."""
    candidate_factor: int = 10
    """Candidate pairs scored per query asked."""
    candidate_episodes: int = 100
    """Candidates come from this many most recent episodes (`policy-aligned`: `aligned_episodes`)."""
    aligned_episodes: int = 30
    """Recent episodes the `policy-aligned` selector and `hybrid_replay` draw from (QPA's MetaWorld
    setting)."""
    hybrid_replay: float = 0.0
    """Share of each SAC batch drawn from the last `aligned_episodes` episodes while the label
    budget lasts, the rest from the whole buffer (QPA: 0.5); 0: the whole buffer, uniformly."""
    augment: Literal["none", "crop"] = "none"
    """Reward-learning augmentation: `crop` trains each labelled pair, every batch, on a random
    temporal crop of both segments with the label kept (SURF's temporal cropping)."""
    crop_steps: int = 10
    """`crop`: most steps a crop leaves out of a segment (its length is uniform in [H - this, H])."""
    pseudo_labels: bool = False
    """Also train the reward model on unlabelled pairs it is confident about, with its own hard
    labels (SURF's semi-supervised learning). Pseudo-labels never reach the store or an export."""
    pseudo_threshold: float = 0.99
    """Confidence a member needs, max(P, 1 - P), for a pseudo-label (SURF's MetaWorld tau)."""
    pseudo_ratio: int = 4
    """Unlabelled pairs per labelled pair in each reward-training batch (SURF's mu)."""
    pseudo_pool: int = 10
    """Unlabelled pairs drawn into the pool per pair asked (SURF's inv_label_ratio)."""
    pseudo_weight: float = 1.0
    """Weight of the pseudo-label loss (SURF's lambda_u)."""
    reset_updates: int = 100
    """SAC gradient steps on the learned reward right after PEBBLE's critic reset, before the next
    environment step (B-Pref's `reset_update`)."""
    reward_epochs: int = 10
    """Most epochs of reward-model training per session (SAC; `--algo ppo` reads
    `--ppo.reward-epochs`; `continuous` runs `retrain_every / session_size` of them per retraining)."""
    reward_accuracy_stop: float = 0.97
    """Stop reward training early once the members' mean training accuracy reaches this (B-Pref: 0.97)."""
    refit_epochs: int = 0
    """Once the label budget is spent, refit the reward model cold: fresh weights, every label, up
    to this many epochs (stopping at `reward_accuracy_stop`), and relabel the buffer with it; 0:
    the model trained on as the labels arrived stays (`continuous` trains it warm, a few epochs
    every `retrain_every` labels)."""
    reward_batch_size: int = 128
    """Minibatch size of reward-model training."""
    beta0: float = 0.05
    """Initial weight of the intrinsic reward (SAC; `--algo ppo` reads `--ppo.beta0`)."""
    rho: float = 1e-5
    """Decay rate of the intrinsic weight: beta_t = beta0 * (1 - rho)^t (SAC; `--algo ppo` reads
    `--ppo.rho`)."""
    knn_k: int = 5
    """k of the k-NN state-entropy reward (pre-training and the statent baseline)."""
    entropy_dims: tuple[int, ...] = ()
    """Observation entries pre-training's state entropy is measured over (default: all of them).
    MetaWorld's first object's position is entries 4 5 6; an entropy over it rewards moving the
    object rather than the arm."""
    eval_every: int = 10_000
    """Environment steps between evaluations."""
    eval_episodes: int = 10
    """Deterministic episodes per evaluation."""
    show_eval: bool = False
    """Keep each evaluation's first episode in the store, for the app's "what the robot does now"
    clip (`rune serve` turns it on)."""
    epic_samples: int = 2000
    """Random-policy transitions on which the EPIC distance to the true reward is measured; 0: off."""
    checkpoint_every: int = 10_000
    """Environment steps between checkpoints (also written at every feedback session)."""
    checkpoint_minutes: float = 5.0
    """Minutes of wall time after which a checkpoint is written even between `checkpoint_every`
    steps, so a killed run loses at most this much work."""
    max_episode_steps: int = 500
    """Episode time limit, or the task's own where that is shorter: MetaWorld's is 500; gymnasium's
    locomotion tasks and the DeepMind Control Suite's have 1000 (give 1000 for their full episodes)."""
    label_timeout: float = 0.0
    """Seconds a session waits for labels before training on what it has; 0 waits for all."""
    device: str = "cpu"
    """Torch device for the agent and the reward models."""
    threads: int = 0
    """Torch CPU threads; 0 keeps torch's default."""
    threads_when_spent: int = 0
    """Torch CPU threads once the label budget is spent and no clip needs rendering any more (the
    app's renderer gives its core back); 0 keeps `threads`."""
    progress: bool = True
    """Show a progress bar."""
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)
    """SAC hyperparameters."""
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    """PPO hyperparameters (with `--algo ppo`)."""

    def first_session_step(self) -> int:
        """Environment step of the first feedback session: the end of pre-training."""
        if self.algo == "ppo":
            return self.ppo.unsup_steps
        return self.seed_steps + self.unsup_steps

    def query_episodes(self) -> int:
        """Recent episodes query candidates come from: the `policy-aligned` window or `candidate_episodes`."""
        return self.aligned_episodes if self.selector == "policy-aligned" else self.candidate_episodes

    def reward_update_epochs(self) -> int:
        """Most epochs of reward training per session (or retraining) for this run's algorithm.

        `continuous` retrains warm every `retrain_every` labels rather than every `session_size`,
        so it runs that fraction of a session's epochs (at least one): the same training per label
        as the paper's schedule, and SAC stops for a fraction of the time.
        """
        if self.algo == "ppo":
            return self.ppo.reward_epochs
        if self.schedule == "continuous":
            return max(1, math.ceil(self.reward_epochs * self.retrain_every / self.session_size))
        return self.reward_epochs

    def bonus_weight(self) -> tuple[float, float]:
        """(beta0, rho) of the intrinsic reward's weight for this run's algorithm."""
        return (self.ppo.beta0, self.ppo.rho) if self.algo == "ppo" else (self.beta0, self.rho)

    def resolved_run_dir(self) -> Path:
        """The run directory, defaulted from task, method and seed."""
        return self.run_dir or Path("runs") / f"{task_folder(self.task)}-{self.method}-s{self.seed}"


def task_folder(task: str) -> str:
    """`task` as a folder name: `gym:Hopper-v5` is `gym-Hopper-v5` (a colon is no part of a file
    name on Windows, and a slash would make a folder of its own)."""
    return task.replace(":", "-").replace("/", "-")


def one_line(error: BaseException) -> str:
    """An error's type and the first line of its message (Ray's errors carry a remote traceback)."""
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0]}" if lines else type(error).__name__


class ConfigError(ValueError):
    """A run configuration that cannot work; the message names the option and a fix."""


def _numbers(config: object, prefix: str = "") -> Iterator[tuple[str, float]]:
    """Every float option of `config` and of its nested configs, by flag name."""
    for field in dataclasses.fields(config):  # type: ignore[arg-type]
        value = getattr(config, field.name)
        flag = prefix + field.name.replace("_", "-")
        if dataclasses.is_dataclass(value):
            yield from _numbers(value, flag + ".")
        elif isinstance(value, float):
            yield flag, value


def check_observation_entries(config: TrainConfig, obs_dim: int) -> None:
    """Raise ConfigError if `--entropy-dims` names an entry past the task's `obs_dim` entries."""
    if any(d >= obs_dim for d in config.entropy_dims):
        raise ConfigError(
            f"--entropy-dims {' '.join(map(str, config.entropy_dims))}: {config.task}'s observations "
            f"have {obs_dim} entries, numbered 0-{obs_dim - 1}"
        )


def validate_for_task(config: TrainConfig) -> None:
    """The checks that need the task itself; it is opened only when an option depends on it."""
    if config.entropy_dims:
        from rune.families import open_task  # the families import the tasks' libraries

        check_observation_entries(config, open_task(config.task, config.seed, goals=config.goals).obs_dim)


def validate(config: TrainConfig) -> None:
    """Reject option values that would fail later or silently do nothing."""
    for flag, value in _numbers(config):
        if not math.isfinite(value):
            raise ConfigError(f"--{flag} must be a finite number, got {value}")
    if config.checkpoint_minutes <= 0:
        raise ConfigError(f"--checkpoint-minutes must be positive, got {config.checkpoint_minutes}")
    positive = {
        "steps": config.steps, "session-interval": config.session_interval,
        "session-size": config.session_size, "segment-length": config.segment_length,
        "ensemble-size": config.ensemble_size, "candidate-factor": config.candidate_factor,
        "eval-every": config.eval_every, "checkpoint-every": config.checkpoint_every,
        "candidate-episodes": config.candidate_episodes, "knn-k": config.knn_k,
        "queue-max": config.queue_max, "retrain-every": config.retrain_every,
        "aligned-episodes": config.aligned_episodes, "pseudo-ratio": config.pseudo_ratio,
        "pseudo-pool": config.pseudo_pool,
    }  # fmt: skip
    for name, value in positive.items():
        if value <= 0:
            raise ConfigError(f"--{name} must be positive, got {value}")
    counts = {
        "feedback": config.feedback, "seed-steps": config.seed_steps, "unsup-steps": config.unsup_steps,
        "eval-episodes": config.eval_episodes, "reset-updates": config.reset_updates,
        "threads": config.threads, "threads-when-spent": config.threads_when_spent,
        "refit-epochs": config.refit_epochs,
    }  # fmt: skip
    for name, value in counts.items():
        if value < 0:
            raise ConfigError(f"--{name} must not be negative, got {value}")
    dims = config.entropy_dims
    if any(d < 0 for d in dims) or len(set(dims)) < len(dims):
        shown = " ".join(map(str, dims))
        raise ConfigError(f"--entropy-dims must be distinct entries, each 0 or more, got {shown}")
    if config.schedule == "continuous":
        _validate_continuous(config)
    elif config.ask_ahead:
        raise ConfigError(
            "--ask-ahead holds pairs back from the pace of --schedule continuous: add that, or leave it out"
        )
    if config.task_reward_pretrain and (config.method != "task-reward" or config.algo != "sac"):
        raise ConfigError(
            "--task-reward-pretrain pre-trains SAC before its task reward: it needs --method task-reward "
            "and --algo sac (the other methods pre-train already)"
        )
    _validate_fewer_labels(config)
    _validate_checks(config)
    if config.algo == "sac" and config.seed_steps < config.sac.sizes.batch_size:
        raise ConfigError(f"--seed-steps must be at least the SAC batch size ({config.sac.sizes.batch_size})")
    if config.algo == "ppo":
        _validate_ppo(config)
    _validate_sac(config)
    if config.segment_length > config.max_episode_steps:
        raise ConfigError(
            f"--segment-length {config.segment_length} exceeds the episode length {config.max_episode_steps}"
        )
    beta0, rho = config.bonus_weight()
    flag = "--ppo." if config.algo == "ppo" else "--"
    if not 0 <= rho < 1 or not beta0 >= 0:  # NaN fails both
        raise ConfigError(f"{flag}rho must lie in [0, 1) and {flag}beta0 must not be negative")
    from rune.selectors import SELECTORS

    if config.selector not in SELECTORS:
        raise ConfigError(f"unknown --selector {config.selector!r}: choose one of {', '.join(SELECTORS)}")


def _validate_sac(config: TrainConfig) -> None:
    """The checks of the learner's own options."""
    sac = config.sac
    for name, value in {"updates-per-step": sac.updates_per_step, "policy-delay": sac.policy_delay}.items():
        if value < 1:
            raise ConfigError(f"--sac.{name} must be at least 1, got {value}")
    if sac.hidden_dtype != "float32" and sac.critic != "mlp":
        raise ConfigError(
            f"--sac.hidden-dtype {sac.hidden_dtype} applies to the mlp critic only, "
            f"not to --sac.critic {sac.critic}"
        )


def _validate_fewer_labels(config: TrainConfig) -> None:
    """The checks of QPA's and SURF's options."""
    if not 0 <= config.hybrid_replay <= 1:
        raise ConfigError(f"--hybrid-replay must lie in [0, 1], got {config.hybrid_replay}")
    if config.hybrid_replay > 0 and config.algo != "sac":
        raise ConfigError("--hybrid-replay mixes SAC's batches: it needs --algo sac")
    if config.augment == "crop" and not 0 <= config.crop_steps < config.segment_length:
        raise ConfigError(
            f"--crop-steps must lie in [0, --segment-length), got {config.crop_steps} "
            f"(segments of {config.segment_length})"
        )
    if not 0.5 < config.pseudo_threshold <= 1:
        raise ConfigError(f"--pseudo-threshold must lie in (0.5, 1], got {config.pseudo_threshold}")
    if config.pseudo_weight < 0:
        raise ConfigError(f"--pseudo-weight must not be negative, got {config.pseudo_weight}")


def _validate_checks(config: TrainConfig) -> None:
    """The checks of the several-labeller options."""
    for name, share in {"overlap": config.overlap, "repeat": config.repeat}.items():
        if not 0 <= share <= 1:
            raise ConfigError(f"--{name} must lie in [0, 1], got {share}")
    if config.overlap + config.repeat > 1:
        raise ConfigError(
            f"--overlap {config.overlap} and --repeat {config.repeat} add up to more than 1: a pair is "
            "checked once at most"
        )
    if config.gold < 0:
        raise ConfigError(f"--gold must not be negative, got {config.gold}")
    if any(not name.strip() for name in config.exclude):
        raise ConfigError("--exclude names labellers: give their names, none of them empty")
    if config.crowd and config.teacher.human:
        raise ConfigError("--crowd names scripted labellers: leave out --teacher human, or --crowd")


def _validate_continuous(config: TrainConfig) -> None:
    """The checks `--schedule continuous` adds."""
    if config.algo != "sac":
        raise ConfigError("--schedule continuous needs --algo sac: PrefPPO learns in sessions")
    if not 0 < config.queue_min <= config.queue_max:
        raise ConfigError(
            f"--queue-min must lie in [1, --queue-max], got {config.queue_min} "
            f"(--queue-max {config.queue_max})"
        )
    if not 0 < config.spend_by <= 1:
        raise ConfigError(f"--spend-by must lie in (0, 1], got {config.spend_by}")
    if config.hold_behind < 0:
        raise ConfigError(f"--hold-behind counts pairs: give 0 (never) or more, not {config.hold_behind}")
    if config.hold_limit < 0:
        raise ConfigError(f"--hold-limit is in seconds: give 0 or more, not {config.hold_limit}")
    if config.ask_ahead < 0:
        raise ConfigError(f"--ask-ahead counts pairs: give 0 (none) or more, not {config.ask_ahead}")
    if config.ask_ahead and (config.overlap or config.repeat or config.gold):
        raise ConfigError(
            "--ask-ahead holds pairs back, and --overlap, --repeat and --gold plan checks of pairs as "
            "they are asked: leave out --ask-ahead, or the checks"
        )
    if round(config.spend_by * config.steps) <= config.seed_steps:
        raise ConfigError(
            f"--spend-by {config.spend_by} of {config.steps} steps ends before the {config.seed_steps} seed "
            "steps do: raise --spend-by or --steps"
        )


def _validate_ppo(config: TrainConfig) -> None:
    """The checks `--algo ppo` adds."""
    if config.method not in PPO_METHODS:
        raise ConfigError(
            f"--algo ppo runs --method {' or '.join(PPO_METHODS)} (PrefPPO + RUNE, PrefPPO); "
            f"--method {config.method} needs --algo sac"
        )
    p = config.ppo
    positive = {
        "rollout-steps": p.rollout_steps, "minibatch-size": p.minibatch_size, "epochs": p.epochs,
        "unsup-epochs": p.unsup_epochs, "lr": p.lr, "reward-epochs": p.reward_epochs,
    }  # fmt: skip
    for name, value in positive.items():
        if value <= 0:
            raise ConfigError(f"--ppo.{name} must be positive, got {value}")
    if p.unsup_steps <= config.knn_k:
        raise ConfigError(f"--ppo.unsup-steps must exceed --knn-k ({config.knn_k})")
