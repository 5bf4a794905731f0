"""The run the app serves, and the checks behind the new-run form and `rune serve`'s options."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import get_args

from rune.config import ConfigError, Method, TrainConfig, validate, validate_for_task
from rune.families import FAMILIES, check_task, family_of
from rune.render.views import task_view
from rune.store import Store
from rune.tasks import UnknownTaskError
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


@dataclasses.dataclass(frozen=True)
class FormFamily:
    """A task family as the new-run form offers it."""

    title: str
    """Its name in the form's dropdown."""
    example: str
    """The task the form fills in when the family is picked."""
    names: str
    """The names it has, as a line under the task box (or how to name one's own)."""


LISTED_NAMES = 12
"""Names of a family the form's note shows before it says how many more there are."""


def form_families() -> list[FormFamily]:
    """Every task family (`rune.families.FAMILIES`) for the new-run form, MetaWorld first."""
    families = []
    for family in FAMILIES.values():
        names = family.names()
        if names:
            more = f" and {len(names) - LISTED_NAMES} more" if len(names) > LISTED_NAMES else ""
            line = f"For example {', '.join(names[:LISTED_NAMES])}{more}."
        elif family.prefix == "module":
            line = "Your gymnasium environment over a MuJoCo model: module:PACKAGE.MODULE:FACTORY."
        else:
            line = f"Not installed here: {family.example} would need its package (see the README)."
        families.append(FormFamily(family.title, family.example, line))
    return families


def family_title(task: str) -> str:
    """The form's family title of `task` (MetaWorld's for a name it cannot place)."""
    try:
        return family_of(task).title
    except UnknownTaskError:
        return FAMILIES[""].title


def check_config(config: TrainConfig) -> None:
    """Raise FormError unless `config` names a task of a known family and valid options."""
    try:
        check_task(config.task)
        validate(config)
        validate_for_task(config)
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
