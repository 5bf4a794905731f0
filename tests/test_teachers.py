"""Scripted teachers: each B-Pref model's statistics, thresholds, presets, and labelling a real store."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rune.store import NewQuery, Store
from rune.types import Choice, Segment, TaskState
from teachers import (
    RETURN_METRIC,
    TEACHERS,
    TeacherModel,
    make_teacher,
    myopic_return,
    run_labeller,
    threshold_margin,
)

DRAWS = 20_000


def rewards(*values: float) -> np.ndarray:
    return np.array(values, np.float32)


def draw(
    model: TeacherModel, r0: np.ndarray, r1: np.ndarray, seed: int = 0, margin: float = 0.0
) -> list[Choice]:
    rng = np.random.default_rng(seed)
    return [model.choose(r0, r1, rng, margin) for _ in range(DRAWS)]


def rate(choices: list[Choice], choice: Choice) -> float:
    return choices.count(choice) / len(choices)


def test_oracle_prefers_the_higher_true_return_and_ties_are_equal() -> None:
    oracle, rng = TEACHERS["oracle"], np.random.default_rng(0)
    assert oracle.choose(rewards(1, 2), rewards(2, 2), rng) == "right"
    assert oracle.choose(rewards(3, 0), rewards(1, 1), rng) == "left"
    assert oracle.choose(rewards(1, 1), rewards(2, 0), rng) == "equal"


@pytest.mark.parametrize("difference", [0.5, 2.0, -1.0])
def test_stochastic_teacher_prefers_right_with_the_bradley_terry_probability(difference: float) -> None:
    choices = draw(TeacherModel(beta=1.0), rewards(1, 1), rewards(1, 1 + difference))
    expected = 1 / (1 + math.exp(-difference))
    assert rate(choices, "right") == pytest.approx(expected, abs=0.015)  # about 4.5 standard errors
    assert rate(choices, "left") == pytest.approx(1 - expected, abs=0.015)


def test_stochastic_teacher_is_a_coin_on_a_tie_and_survives_huge_differences() -> None:
    assert rate(draw(TeacherModel(beta=1.0), rewards(2), rewards(2)), "right") == pytest.approx(
        0.5, abs=0.015
    )
    rng = np.random.default_rng(0)
    assert TeacherModel(beta=10.0).choose(rewards(0), rewards(1e6), rng) == "right"
    assert TeacherModel(beta=10.0).choose(rewards(1e6), rewards(0), rng) == "left"


def test_mistake_rate_is_eps() -> None:
    choices = draw(TeacherModel(eps_mistake=0.1), rewards(0, 1), rewards(1, 1))
    assert rate(choices, "left") == pytest.approx(0.1, abs=0.01)
    assert rate(choices, "right") + rate(choices, "left") == 1


def test_myopic_teacher_weighs_recent_steps_more() -> None:
    early, late = rewards(3, 0, 0, 0), rewards(0, 0, 0, 2.5)  # early has the higher plain return
    assert TEACHERS["oracle"].choose(early, late, np.random.default_rng(0)) == "left"
    assert TEACHERS["myopic"].choose(early, late, np.random.default_rng(0)) == "right"  # 3 * 0.9^3 < 2.5
    assert myopic_return(rewards(1, 2, 4), 0.5) == pytest.approx(1 * 0.25 + 2 * 0.5 + 4)


def test_skip_threshold_is_eps_skip_times_the_margin() -> None:
    skip, rng = TEACHERS["skip"], np.random.default_rng(0)
    assert skip.choose(rewards(4, 5), rewards(3, 6), rng, margin=100.0) == "skip"  # both returns <= 10
    assert skip.choose(rewards(4, 5), rewards(5, 5.5), rng, margin=100.0) == "right"  # one is above
    assert skip.choose(rewards(0), rewards(0), rng, margin=0.0) == "equal"  # no margin: never skips


def test_equal_threshold_is_eps_equal_times_the_margin_once() -> None:
    equal, rng = TEACHERS["equal"], np.random.default_rng(0)
    # margin 100 and eps 0.1 give a threshold of 10; B-Pref's eps-squared bug would give 1.
    assert equal.choose(rewards(20), rewards(29.9), rng, margin=100.0) == "equal"
    assert equal.choose(rewards(20), rewards(30.1), rng, margin=100.0) == "right"
    assert equal.choose(rewards(20), rewards(20.5), rng, margin=0.0) == "right"


def test_margin_is_the_recent_mean_return_per_segment() -> None:
    returns = [1000.0, 1000.0] + [100.0 * i for i in range(1, 11)]  # only the last 10 count
    assert threshold_margin(returns, segment_length=50, episode_length=500) == pytest.approx(55.0)
    assert threshold_margin([], 50, 500) == 0.0


def test_one_seed_gives_one_sequence_of_answers() -> None:
    noisy = TEACHERS["noisy"]
    pairs = [(rewards(0, 1), rewards(1, 0.5)), (rewards(2), rewards(1)), (rewards(0.1), rewards(0))] * 50
    answers = [[noisy.choose(a, b, rng) for a, b in pairs] for rng in map(np.random.default_rng, (3, 3, 4))]
    assert answers[0] == answers[1]
    assert answers[0] != answers[2]


def test_presets_and_overrides() -> None:
    assert set(TEACHERS) == {"oracle", "noisy", "myopic", "mistake", "skip", "equal"}
    assert TEACHERS["noisy"].beta == 1.0 and TEACHERS["myopic"].gamma == 0.9
    assert TEACHERS["mistake"].eps_mistake == TEACHERS["skip"].eps_skip == TEACHERS["equal"].eps_equal == 0.1
    teacher = make_teacher("noisy", rng=np.random.default_rng(0), episode_length=500, beta=2.0, eps=0.2)
    assert teacher.model == TeacherModel(beta=2.0, eps_mistake=0.2)
    assert teacher.name == "noisy"
    with pytest.raises(ValueError, match="oracle"):
        make_teacher("human", rng=np.random.default_rng(0), episode_length=500)


@pytest.mark.parametrize(
    "params",
    [{"beta": 0.0}, {"beta": -1.0}, {"gamma": 0.0}, {"gamma": 1.5}, {"eps_mistake": 2.0}, {"eps_skip": -1}],
)
def test_invalid_parameters_are_refused(params: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        TeacherModel(**params)


def segment(true_reward: np.ndarray, episode: int) -> Segment:
    n = len(true_reward)
    state = TaskState("door-close-v3", 0, np.zeros((2, 3)), np.zeros((2, 4)), np.zeros((1, 3)), np.zeros(3))
    return Segment(
        obs=np.zeros((n, 39), np.float32),
        act=np.zeros((n, 4), np.float32),
        true_reward=true_reward.astype(np.float32),
        physics=np.zeros((n, 3)),
        task_state=state,
        episode=episode,
        start=0,
    )


def test_run_labeller_answers_every_waiting_query_through_the_store(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    with Store.open(tmp_path / "run") as store:
        store.create_run("run", {})
        # Recent returns 100 over 10-step segments of 100-step episodes: margin 10, skip threshold 1.
        store.add_metrics("run", 0, {RETURN_METRIC: 100.0})
        returns = [0.5, 0.8, 3.0, 1.0, 2.0]
        ids = [store.add_segment("run", segment(np.full(10, r / 10), i)) for i, r in enumerate(returns)]
        pairs = [(0, 1), (2, 3), (4, 2), (3, 4)]
        store.add_queries("run", 0, [NewQuery(ids[a], ids[b], float(-i)) for i, (a, b) in enumerate(pairs)])
        teacher = make_teacher("skip", rng=rng, episode_length=100)
        assert run_labeller(store, "run", teacher, holder="teacher:skip", max_labels=1) == 1
        assert run_labeller(store, "run", teacher, holder="teacher:skip") == 3
        labels = store.labels_for_session("run", 0)
    assert [label.choice for label in labels] == ["skip", "left", "right", "right"]
    assert {(label.annotator, label.source) for label in labels} == {("skip", "scripted")}
