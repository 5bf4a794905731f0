"""Task families by name prefix: which `rune.tasks.Task` a `--task` string opens.

`FAMILIES` is the registry: adding a family is adding one `Family` and one line. A name with no
known prefix is MetaWorld's, so every MetaWorld name keeps meaning what it did.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from rune.tasks import Task, TaskView, UnknownTaskError


@dataclasses.dataclass(frozen=True)
class Family:
    """One kind of task: how its names look, how they are checked and opened."""

    prefix: str
    """What precedes the colon in `--task` (empty for MetaWorld)."""
    title: str
    """What the new-run form calls it."""
    example: str
    """A name to show as an example, prefix included."""
    check: Callable[[str], object]
    """Raises `UnknownTaskError` (naming the fix) unless the name, prefix removed, is valid."""
    open: Callable[[str, int, int | None, str, TaskView], Task]
    """(name without prefix, seed, episode limit or None for the task's own, MetaWorld's goals
    protocol (other families have one and ignore it), view) -> the task."""
    names: Callable[[], list[str]]
    """Names the form lists, prefix included (a user's module cannot be listed: empty)."""


def _metaworld_check(name: str) -> object:
    from rune.envs import check_task as check_metaworld

    return check_metaworld(name)


def _metaworld_open(name: str, seed: int, limit: int | None, goals: str, view: TaskView) -> Task:
    from rune.envs import GOALS, MetaWorldEnv

    if goals not in GOALS:
        raise ValueError(f"unknown goals protocol {goals!r}: choose one of {', '.join(GOALS)}")
    return MetaWorldEnv(name, seed, limit, goals)


def _metaworld_names() -> list[str]:
    from rune.envs import task_names

    return task_names()


def _gym_check(name: str) -> object:
    from rune.gym_envs import check_gym_id

    return check_gym_id(name)


def _gym_open(name: str, seed: int, limit: int | None, goals: str, view: TaskView) -> Task:
    from rune.gym_envs import open_gym

    return open_gym(name, seed, limit, view)


def _gym_names() -> list[str]:
    from rune.gym_envs import GYM_MUJOCO_IDS

    return [f"gym:{name}" for name in GYM_MUJOCO_IDS]


def _dmc_check(name: str) -> object:
    from rune.dmc_envs import check_dmc_name

    return check_dmc_name(name)


def _dmc_open(name: str, seed: int, limit: int | None, goals: str, view: TaskView) -> Task:
    from rune.dmc_envs import open_dmc

    return open_dmc(name, seed, limit, view)


def _dmc_names() -> list[str]:
    from rune.dmc_envs import task_names as dmc_names

    return [f"dmc:{name}" for name in dmc_names()]


def _module_check(name: str) -> object:
    from rune.gym_envs import check_module

    return check_module(name)


def _module_open(name: str, seed: int, limit: int | None, goals: str, view: TaskView) -> Task:
    from rune.gym_envs import open_module

    return open_module(name, seed, limit, view)


FAMILIES: dict[str, Family] = {
    "": Family("", "MetaWorld v3", "door-close-v3", _metaworld_check, _metaworld_open, _metaworld_names),
    "gym": Family("gym", "Gymnasium MuJoCo", "gym:HalfCheetah-v5", _gym_check, _gym_open, _gym_names),
    "dmc": Family("dmc", "DeepMind Control Suite", "dmc:walker-walk", _dmc_check, _dmc_open, _dmc_names),
    "module": Family("module", "Your own MuJoCo environment", "module:my_robot.envs:MyRobotEnv",
                     _module_check, _module_open, lambda: []),
}  # fmt: skip
"""Every task family by its prefix."""


def split_task(task: str) -> tuple[Family, str]:
    """The family of `task` and its name without the prefix."""
    prefix, colon, rest = task.partition(":")
    if colon and prefix in FAMILIES and prefix:
        return FAMILIES[prefix], rest
    if colon:
        known = ", ".join(f"{p}:" for p in FAMILIES if p)
        raise UnknownTaskError(
            f"unknown task family {prefix!r} in {task!r}: use one of {known} or a MetaWorld name"
        )
    return FAMILIES[""], task


def check_task(task: str) -> str:
    """Return `task` if its family has it; otherwise raise `UnknownTaskError` saying what to give."""
    family, name = split_task(task)
    if not name:
        raise UnknownTaskError(f"--task {task!r} names no task: for example {family.example}")
    family.check(name)
    return task


def open_task(task: str, seed: int, max_episode_steps: int | None = None, goals: str = "paper") -> Task:
    """The task `task` names, seeded with `seed`, episodes truncated at `max_episode_steps` (None:
    the task's own limit). `goals` is MetaWorld's goal protocol (`rune.envs.Goals`); other families
    have one protocol and ignore it."""
    from rune.render.views import task_view  # the render package imports this module

    family, name = split_task(task)
    return family.open(name, seed, max_episode_steps, goals, task_view(task))


def family_of(task: str) -> Family:
    """The family `task` belongs to (MetaWorld for an unprefixed name)."""
    return split_task(task)[0]
