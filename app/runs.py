"""The run the app serves, and the checks behind the new-run form and `rune serve`'s options."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import get_args

from rune.config import ConfigError, Method, TrainConfig, validate
from rune.envs import UnknownTaskError, check_task
from rune.render.views import task_view
from rune.store import Store
from teachers import check_teacher

METHODS: tuple[str, ...] = get_args(Method)
"""Method names the new-run form offers."""


class FormError(ValueError):
    """Input the app refuses; the message says what to change, in one line."""


@dataclasses.dataclass(frozen=True)
class ActiveRun:
    """The run the app shows, labels and trains now."""

    config: TrainConfig
    """Its configuration, `run_dir` set."""
    store: Store
    """Its store, opened by the app (one connection shared by the app's threads)."""

    @property
    def run_dir(self) -> Path:
        """The run directory."""
        return self.config.resolved_run_dir()

    @property
    def run_id(self) -> str:
        """The run's id in its store: the trainer names a run after its directory."""
        return self.run_dir.name

    @property
    def human(self) -> bool:
        """True when people label it (else a scripted teacher in the trainer does)."""
        return self.config.teacher.human


def fresh_run_dir(root: Path, name: str) -> Path:
    """`root/name`, or `root/name-2`, `-3`, ... : the first that does not exist yet."""
    candidate, n = root / name, 1
    while candidate.exists():
        n += 1
        candidate = root / f"{name}-{n}"
    return candidate


def check_config(config: TrainConfig) -> None:
    """Raise FormError unless `config` names a MetaWorld task and valid options."""
    try:
        check_task(config.task)
        validate(config)
        check_teacher(config)
    except (UnknownTaskError, ConfigError) as error:
        raise FormError(str(error)) from None


def new_run_config(
    base: TrainConfig, task: str, method: str, feedback: float, beta0: float, rho: float
) -> TrainConfig:
    """The new-run form's configuration: `base` with the form's values, in a fresh run directory.

    Raises:
        FormError: An unknown task or method, or values the trainer would refuse.
    """
    task = task.strip()
    if method not in METHODS:
        raise FormError(f"unknown method {method!r}: pick one of {', '.join(METHODS)}")
    if not math.isfinite(feedback) or feedback != int(feedback) or feedback < 1:
        raise FormError(f"the label budget must be a whole number of at least 1, got {feedback:g}")
    config = dataclasses.replace(
        base, task=task, method=method, feedback=int(feedback), beta0=float(beta0), rho=float(rho),  # type: ignore[arg-type]
        resume=False, run_dir=None,
    )  # fmt: skip
    check_config(config)
    root = base.resolved_run_dir().parent
    return dataclasses.replace(config, run_dir=fresh_run_dir(root, config.resolved_run_dir().name))


def instruction(task: str) -> str:
    """What to judge in a pair (assets/tasks.json, through the renderer's task views)."""
    return task_view(task).instruction
