"""The scripted labeller of a run configuration, as the launcher hands it to the training loop."""

from __future__ import annotations

import numpy as np

from rune.config import ConfigError, TrainConfig
from rune.store import Store
from rune.train import Labeller
from teachers.scripted import TEACHERS, make_teacher, run_labeller


def check_teacher(config: TrainConfig) -> None:
    """Refuse a `--teacher` name that is neither a scripted teacher nor `human`."""
    name = config.teacher.name
    if name != "human" and name not in TEACHERS:
        raise ConfigError(f"unknown --teacher {name!r}: choose one of {', '.join([*TEACHERS, 'human'])}")


def labeller_for(config: TrainConfig, store: Store, run_id: str) -> Labeller | None:
    """A labeller answering every pending query of the run with the configured teacher (None: people)."""
    if config.teacher.human:
        return None
    check_teacher(config)
    name = config.teacher.name
    teacher = make_teacher(
        name,
        rng=np.random.default_rng(config.seed + 4),
        episode_length=config.max_episode_steps,
        **config.teacher.overrides(),
    )
    return lambda: run_labeller(store, run_id, teacher, holder=f"teacher:{name}")
