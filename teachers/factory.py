"""The scripted labeller of a run configuration, as the launcher hands it to the training loop."""

from __future__ import annotations

import numpy as np

from rune.config import ConfigError, TrainConfig
from rune.store import Store
from rune.train import Labeller
from teachers.scripted import TEACHERS, make_teacher, run_labeller


def check_teacher(config: TrainConfig) -> None:
    """Refuse a `--teacher` name that is neither a scripted teacher nor `human`."""
    if config.teacher != "human" and config.teacher not in TEACHERS:
        names = ", ".join([*TEACHERS, "human"])
        raise ConfigError(f"unknown --teacher {config.teacher!r}: choose one of {names}")


def labeller_for(config: TrainConfig, store: Store, run_id: str) -> Labeller | None:
    """A labeller answering every pending query of the run with the configured teacher (None: people)."""
    if config.teacher == "human":
        return None
    check_teacher(config)
    overrides = {
        "beta": config.teacher_beta, "gamma": config.teacher_gamma, "eps": config.teacher_eps,
        "skip": config.teacher_skip, "equal": config.teacher_equal,
    }  # fmt: skip
    teacher = make_teacher(
        config.teacher,
        rng=np.random.default_rng(config.seed + 4),
        episode_length=config.max_episode_steps,
        **{k: v for k, v in overrides.items() if v is not None},
    )
    return lambda: run_labeller(store, run_id, teacher, holder=f"teacher:{config.teacher}")
