"""Data that crosses module boundaries: episodes' task state, segments, queries and labels."""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

import numpy as np

Choice = Literal["left", "right", "equal", "skip"]
"""A labeller's answer to a query: `left` prefers segment 0, `right` segment 1."""

CHOICES: tuple[Choice, ...] = get_args(Choice)

Source = Literal["human", "scripted"]
"""Who gave a label: a person in the browser or a scripted teacher."""

CHOICE_TO_LABEL: dict[Choice, float | None] = {"left": 0.0, "right": 1.0, "equal": 0.5, "skip": None}
"""A choice as the probability that segment 1 is preferred; `skip` has none."""


def check_array(
    name: str, array: object, ndim: int, dtype: type, shape: tuple[int, ...] | None = None
) -> None:
    """Raise `ValueError` unless `array` is an `ndim`-d numpy array of `dtype` whose shape starts with
    `shape` (all of it when `shape` has `ndim` entries); the message names the field and what it got.

    Every frozen record that carries arrays checks them with this in `__post_init__`.
    """
    if (
        isinstance(array, np.ndarray)
        and array.ndim == ndim
        and array.dtype == dtype
        and (shape is None or array.shape[: len(shape)] == shape)
    ):
        return
    leading = f" of shape ({', '.join(map(str, shape))}, ...)" if shape else ""
    got = f"{type(array).__name__} {getattr(array, 'shape', '')} {getattr(array, 'dtype', '')}"
    raise ValueError(f"{name} must be a {ndim}-d {np.dtype(dtype).name}{leading} array, got {got}")


MODEL_FIELD_PREFIX = "model/"
"""The prefix of `TaskState.model_fields`' keys in its stored arrays."""


@dataclasses.dataclass(frozen=True)
class TaskState:
    """What an episode's reset chose: enough, with a physics state, to reproduce any of its steps.

    The model fields a reset may move, whatever the task's family (`rune.tasks`): MetaWorld places
    objects and markers in the model; a DeepMind Control reacher moves its target's geom. Most
    gymnasium tasks draw only `qpos` and `qvel`, which the physics state holds.
    """

    task: str
    """Task name with its family prefix, as `--task` takes it: `door-close-v3`, `gym:Hopper-v5`."""
    task_index: int
    """Index of the goal variation among the task's MT1 training tasks; -1 where the placement was
    drawn fresh (the `paper` protocol) or is unknown."""
    body_pos: np.ndarray
    """`model.body_pos` after reset, (nbody, 3) float64: objects placed per episode."""
    body_quat: np.ndarray
    """`model.body_quat` after reset, (nbody, 4) float64."""
    site_pos: np.ndarray
    """`model.site_pos` after reset, (nsite, 3) float64: goal and target markers."""
    target_pos: np.ndarray
    """The goal position a MetaWorld observation reports, (3,) float64; (0,) for other families."""
    model_fields: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    """Other `model` arrays the reset set, by field name, float64 (`geom_pos` where a DeepMind
    Control reacher places its target, `light_pos` where a swimmer's light follows it); empty for
    MetaWorld and for states stored before they were kept."""

    def __post_init__(self) -> None:
        check_array("body_pos", self.body_pos, 2, np.float64)
        check_array("body_quat", self.body_quat, 2, np.float64)
        check_array("site_pos", self.site_pos, 2, np.float64)
        check_array("target_pos", self.target_pos, 1, np.float64)
        for name, array in self.model_fields.items():
            check_array(f"model_fields[{name!r}]", array, 2, np.float64)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The state as named arrays, for storage in an `.npz` blob."""
        return {
            "task": np.array(self.task),
            "task_index": np.array(self.task_index),
            "body_pos": self.body_pos,
            "body_quat": self.body_quat,
            "site_pos": self.site_pos,
            "target_pos": self.target_pos,
            **{MODEL_FIELD_PREFIX + name: array for name, array in self.model_fields.items()},
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> TaskState:
        """Inverse of `to_arrays`."""
        return cls(
            task=str(arrays["task"]),
            task_index=int(arrays["task_index"]),
            body_pos=np.asarray(arrays["body_pos"], np.float64),
            body_quat=np.asarray(arrays["body_quat"], np.float64),
            site_pos=np.asarray(arrays["site_pos"], np.float64),
            target_pos=np.asarray(arrays["target_pos"], np.float64),
            model_fields={
                key.removeprefix(MODEL_FIELD_PREFIX): np.asarray(array, np.float64)
                for key, array in arrays.items()
                if key.startswith(MODEL_FIELD_PREFIX)
            },
        )


@dataclasses.dataclass(frozen=True)
class Segment:
    """A stretch of H consecutive steps of one episode, as shown to a labeller."""

    obs: np.ndarray
    """Observations before each action, (H, obs_dim) float32."""
    act: np.ndarray
    """Actions taken, (H, act_dim) float32."""
    true_reward: np.ndarray
    """Ground-truth environment reward of each step, (H,) float32."""
    physics: np.ndarray
    """Full physics state (`mj_getState`, FULLPHYSICS) before each action, (H, nstate) float64."""
    task_state: TaskState
    """The episode's task state, needed with `physics` to re-render the steps."""
    episode: int
    """Global episode id in the run."""
    start: int
    """Index within the episode of the segment's first step."""

    def __post_init__(self) -> None:
        check_array("obs", self.obs, 2, np.float32)
        check_array("act", self.act, 2, np.float32)
        check_array("true_reward", self.true_reward, 1, np.float32)
        check_array("physics", self.physics, 2, np.float64)
        lengths = {len(self.obs), len(self.act), len(self.true_reward), len(self.physics)}
        if len(lengths) != 1:
            raise ValueError(f"segment arrays disagree on length: {sorted(lengths)}")

    @property
    def length(self) -> int:
        """Number of steps H."""
        return len(self.obs)

    @property
    def true_return(self) -> float:
        """Sum of the ground-truth rewards."""
        return float(self.true_reward.sum())


@dataclasses.dataclass(frozen=True)
class Query:
    """A pair of stored segments put to labellers."""

    id: int
    """Row id in the store."""
    run_id: str
    """The run that asked it."""
    session: int
    """Feedback session number, from 0."""
    segment0_id: int
    """Left segment's row id."""
    segment1_id: int
    """Right segment's row id."""
    score: float
    """The selector's score (higher was preferred for asking)."""
    mean_pref: float
    """Ensemble mean of P[segment 1 preferred] when asked (0.5 before any reward model)."""
    disagreement: float
    """Std over ensemble members of P[segment 1 preferred] when asked."""
    status: str
    """`pending`, `leased` or `answered`; or `ahead`: chosen before the pace opens it, and handed
    to nobody until it does (`--ask-ahead`)."""


@dataclasses.dataclass(frozen=True)
class Label:
    """One labeller's answer to one query."""

    query_id: int
    """The query answered."""
    choice: Choice
    """What the labeller chose."""
    annotator: str
    """Name of the person or teacher."""
    source: Source
    """`human` or `scripted`."""
    created_at: str
    """ISO 8601 time the label was given (UTC)."""
    seconds: float
    """Seconds between the query being shown (leased) and answered."""

    def __post_init__(self) -> None:
        if self.choice not in CHOICES:
            raise ValueError(f"choice must be one of {', '.join(CHOICES)}, got {self.choice!r}")
        if self.source not in ("human", "scripted"):
            raise ValueError(f"source must be 'human' or 'scripted', got {self.source!r}")

    @property
    def value(self) -> float | None:
        """The label as P[segment 1 preferred]; None for a skip."""
        return CHOICE_TO_LABEL[self.choice]
