"""Named presets: settings chosen from a run's task and label budget, and named learners.

`--preset paper` sets what the RUNE paper's run scripts (rll-research/rune, `scripts/TASK/BUDGET/`)
set for the task, from the script of the nearest label budget: steps, the feedback sessions'
size and interval, pre-training steps and the bonus's decay rate, on the paper's schedule
(`sessions`). The budget stays the run's own. An option the command line gives a value other than
its default keeps that value (a note says where it differs from the script). Tasks the paper did
not run keep the defaults, and a note says so.

`--learner crossq` and `--learner crossq-sb3` set the `--sac.*` options of CrossQ (`LEARNERS`) by
the same rule.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Literal

from rune.config import Learner, Preset, TrainConfig


@dataclasses.dataclass(frozen=True)
class PaperScript:
    """The settings of one of the paper's run scripts that a `paper` preset sets."""

    task: str
    """MetaWorld v3 task (the scripts ran its v2)."""
    algo: Literal["sac", "ppo"]
    """`sac`: a `train_PEBBLE*.py` script; `ppo`: a `train_PrefPPO*.py` one."""
    feedback: int
    """The script's label budget (`max_feedback`, `--re-max-feed`)."""
    steps: int
    """`num_train_steps` (`--total-timesteps`)."""
    session_size: int
    """`reward_batch` (`--re-batch`): pairs asked per feedback session."""
    session_interval: int = 10_000
    """`num_interact` (`--re-num-interaction`): steps between feedback sessions."""
    unsup_steps: int = 9000
    """`num_unsup_steps` (`--unsuper-step`): steps of state-entropy pre-training."""
    rho: float | None = 1e-5
    """`agent.params.beta_decay`, the config's 1e-5 unless the script sets it; None for PrefPPO,
    whose script sets no bonus options (the run keeps `--ppo.rho`)."""

    @property
    def script(self) -> str:
        """The RUNE script the row is read from, in rll-research/rune."""
        name = self.task.removesuffix("-v3").replace("-", "_")
        trainer = "PEBBLE" if self.algo == "sac" else "PrefPPO"
        return f"scripts/{name}/{self.feedback}/run_{trainer}_rune.sh"


PAPER_SCRIPTS: tuple[PaperScript, ...] = (
    PaperScript("door-close-v3", "sac", 500, 500_000, 50),
    PaperScript("door-close-v3", "sac", 1000, 500_000, 50),
    PaperScript("door-open-v3", "sac", 2000, 1_000_000, 50),
    PaperScript("door-open-v3", "sac", 4000, 1_000_000, 50),
    PaperScript("door-unlock-v3", "sac", 2500, 1_000_000, 25),
    PaperScript("door-unlock-v3", "sac", 5000, 1_000_000, 50),
    PaperScript("drawer-open-v3", "sac", 5000, 1_000_000, 100, rho=1e-3),
    PaperScript("drawer-open-v3", "sac", 10000, 1_000_000, 100),
    PaperScript("sweep-into-v3", "sac", 5000, 2_000_000, 50),
    # The PEBBLE script of this budget runs 1M steps; the RUNE one, read here, 2M.
    PaperScript("sweep-into-v3", "sac", 10000, 2_000_000, 50),
    PaperScript("window-close-v3", "sac", 500, 1_000_000, 10),
    PaperScript("window-close-v3", "sac", 1000, 500_000, 10),
    PaperScript("button-press-v3", "ppo", 10000, 4_000_000, 100, unsup_steps=32_000, rho=None),
    PaperScript("button-press-v3", "ppo", 20000, 4_000_000, 100, unsup_steps=32_000, rho=None),
)
"""Every RUNE script of the paper, one row each (the PEBBLE scripts of the same budget agree
except where a comment says)."""


def paper_script(task: str, algo: str, feedback: int) -> PaperScript | None:
    """The paper's script for `task` and `algo` whose budget is nearest `feedback` (the smaller on a
    tie); None where the paper did not run the task with that algorithm."""
    rows = [row for row in PAPER_SCRIPTS if row.task == task and row.algo == algo]
    return min(rows, key=lambda row: (abs(row.feedback - feedback), row.feedback), default=None)


def paper_settings(row: PaperScript) -> dict[str, object]:
    """What a run takes from `row`, by `TrainConfig` field (PrefPPO's in its `ppo.` section)."""
    settings: dict[str, object] = {
        "schedule": "sessions",
        "steps": row.steps,
        "session_size": row.session_size,
        "session_interval": row.session_interval,
    }
    if row.algo == "ppo":
        settings["ppo.unsup_steps"] = row.unsup_steps
    else:
        settings["unsup_steps"] = row.unsup_steps
    if row.rho is not None:
        settings["rho"] = row.rho
    return settings


def _get(config: object, name: str) -> object:
    for part in name.split("."):
        config = getattr(config, part)
    return config


def _replace(config: TrainConfig, name: str, value: object) -> TrainConfig:
    section, _, field = name.rpartition(".")
    if not section:
        return dataclasses.replace(config, **{field: value})  # type: ignore[arg-type]
    nested = dataclasses.replace(getattr(config, section), **{field: value})
    return dataclasses.replace(config, **{section: nested})


def _paper(config: TrainConfig, defaults: TrainConfig) -> tuple[TrainConfig, list[str]]:
    row = paper_script(config.task, config.algo, config.feedback)
    if row is None:
        ran = sorted({f"{r.task} (--algo {r.algo})" for r in PAPER_SCRIPTS})
        return config, [
            f"--preset paper: the paper ran no {config.task} with --algo {config.algo}, so its settings "
            f"stay as given (it ran {', '.join(ran)})"
        ]
    return _take(config, defaults, paper_settings(row), "--preset paper", row.script)


def _take(
    config: TrainConfig, defaults: TrainConfig, settings: dict[str, object], option: str, source: str
) -> tuple[TrainConfig, list[str]]:
    """`config` with each of `settings` where it left that option at `defaults`; a note for each
    option given another value than `source` sets."""
    notes = []
    for name, value in settings.items():
        given = _get(config, name)
        if given == _get(defaults, name):
            config = _replace(config, name, value)
        elif given != value:
            flag = "--" + name.replace("_", "-")
            notes.append(f"{option}: {flag} {given} as given; {source} sets {value}")
    return config, notes


PRESETS: dict[Preset, Callable[[TrainConfig, TrainConfig], tuple[TrainConfig, list[str]]]] = {
    "none": lambda config, defaults: (config, []),
    "paper": _paper,
}
"""Each preset's rule: (the run's config, the command's defaults) -> (the config, notes to print)."""


_CROSSQ: dict[str, object] = {
    "sac.critic": "crossq",
    "sac.batch_size": 256,
    "sac.critic_lr": 1e-3,
    "sac.actor_lr": 1e-3,
    "sac.adam_betas": (0.5, 0.999),
    "sac.policy_delay": 3,
}

LEARNERS: dict[Learner, dict[str, object]] = {
    "paper": {},
    "crossq": _CROSSQ,
    "crossq-sb3": {
        **_CROSSQ,
        "sac.actor_norm": "batch-renorm",
        "sac.init_temperature": 1.0,
        "sac.alpha_lr": 1e-3,
        "sac.alpha_betas": (0.9, 0.999),
        "sac.alpha_loss": "log-alpha",
        "sac.log_std_bound": "clip",
        "sac.log_std_min": -20.0,
        "sac.init": "linear",
    },
}
"""Each learner's `--sac.*` settings. `crossq` is sb3-contrib's CrossQ (Bhatt et al. 2024) at its
learning rates, Adam betas and policy delay, with the paper SAC's 256x3 critics (the paper's are 2048
units wide and sb3-contrib's 1024), where each of its steps costs about what the paper SAC's does on
a CPU. `crossq-sb3` is sb3-contrib's CrossQ in every choice but the critic's sizes and the random
steps before learning (the run's own): `crossq` with its batch-renormalised actor, its temperature
(starting at 1, learning rate 1e-3, Adam betas (0.9, 0.999), the loss on the log temperature), its
log std clipped to [-20, 2] and `nn.Linear`'s initialisation."""


def apply_preset(config: TrainConfig, defaults: TrainConfig | None = None) -> tuple[TrainConfig, list[str]]:
    """`config` with its `preset`'s and its `learner`'s settings where it left an option at
    `defaults` (the command's own defaults: `TrainConfig()` for `rune train`); and a line for each
    note to print."""
    defaults = TrainConfig() if defaults is None else defaults
    config, notes = PRESETS[config.preset](config, defaults)
    learner = f"--learner {config.learner}"
    config, more = _take(
        config, defaults, LEARNERS[config.learner], learner, f"{learner} (rune.presets.LEARNERS)"
    )
    return config, notes + more
