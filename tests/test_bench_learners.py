"""The learner study's cost benchmark (`bench/bench_learners.py`) at a tiny size: every arm and peer
it names builds and steps, so a renamed option or wrapper breaks here and not in the study's run."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_learners
from learner_peers import ALGOS

from rune.config import TrainConfig
from rune.presets import apply_preset


def test_every_arm_takes_a_gradient_step() -> None:
    for config in bench_learners.ARMS.values():
        small = dataclasses.replace(config, hidden=16, n_hidden_layers=2, batch_size=16)
        assert bench_learners.update_ms(small, updates=1) > 0


def test_the_named_learners_are_the_benchmarks_arms() -> None:
    for learner in ("crossq", "crossq-sb3"):
        assert bench_learners.ARMS[learner] == apply_preset(TrainConfig(learner=learner))[0].sac  # type: ignore[arg-type]


@pytest.mark.parametrize("algo", ALGOS)
def test_every_peer_learns_on_the_projects_task(algo: str) -> None:
    assert bench_learners.peer_loop_ms(algo, steps=5, warmup=10) > 0
