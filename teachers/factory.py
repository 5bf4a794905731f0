"""The scripted labeller of a run configuration, as the launcher hands it to the training loop."""

from __future__ import annotations

import dataclasses

import numpy as np

from rune.config import TEACHER_OPTIONS, ConfigError, TrainConfig
from rune.store import Store
from rune.train import Labeller
from teachers.scripted import TEACHERS, Teacher, make_teacher, run_crowd, run_labeller


def check_teacher(config: TrainConfig) -> None:
    """Refuse a `--teacher` name that is neither a scripted teacher nor `human`, and a `--crowd`
    that does not parse."""
    name = config.teacher.name
    if name != "human" and name not in TEACHERS:
        raise ConfigError(f"unknown --teacher {name!r}: choose one of {', '.join([*TEACHERS, 'human'])}")
    for spec in config.crowd:
        parse_crowd_member(spec)


def parse_crowd_member(spec: str) -> tuple[str, dict[str, float]]:
    """A `--crowd` entry, `PRESET` or `PRESET:PARAM=VALUE,...`, as (preset, parameters).

    Raises:
        ConfigError: An unknown preset or parameter, or a value that is not a number.
    """
    preset, _, rest = spec.partition(":")
    if preset not in TEACHERS:
        raise ConfigError(
            f"unknown --crowd labeller {preset!r} in {spec!r}: choose one of {', '.join(TEACHERS)}"
        )
    params: dict[str, float] = {}
    for item in filter(None, rest.split(",")):
        key, equals, value = item.partition("=")
        if key not in TEACHER_OPTIONS or not equals:
            raise ConfigError(
                f"--crowd {spec!r}: write PARAM=VALUE with PARAM one of {', '.join(TEACHER_OPTIONS)}"
            )
        try:
            params[key] = float(value)
        except ValueError:
            raise ConfigError(f"--crowd {spec!r}: {key} must be a number, got {value!r}") from None
    return preset, params


def crowd_teachers(config: TrainConfig) -> list[Teacher]:
    """The `--crowd` labellers, named after preset and place (`oracle-1`), each with its own stream."""
    teachers = []
    for place, spec in enumerate(config.crowd, 1):
        preset, params = parse_crowd_member(spec)
        try:
            teacher = make_teacher(
                preset,
                rng=np.random.default_rng([config.seed + 4, place]),
                episode_length=config.max_episode_steps,
                **params,
            )
        except ValueError as error:
            raise ConfigError(f"--crowd {spec!r}: {error}") from None
        teachers.append(dataclasses.replace(teacher, name=f"{preset}-{place}"))
    return teachers


def labeller_for(config: TrainConfig, store: Store, run_id: str, most: int | None = None) -> Labeller | None:
    """A labeller answering every pending query of the run with the configured teacher (at most
    `most` of them a call, if given), or the `--crowd` sharing them (None: people)."""
    if config.teacher.human:
        return None
    check_teacher(config)
    if config.crowd and most is not None:
        raise ConfigError("answering a few pending queries a call is for one teacher: leave out --crowd")
    if config.crowd:
        teachers = crowd_teachers(config)
        order = np.random.default_rng([config.seed + 4, 0])
        return lambda: run_crowd(store, run_id, teachers, order)
    name = config.teacher.name
    teacher = make_teacher(
        name,
        rng=np.random.default_rng(config.seed + 4),
        episode_length=config.max_episode_steps,
        **config.teacher.overrides(),
    )
    return lambda: run_labeller(store, run_id, teacher, holder=f"teacher:{name}", max_labels=most)
