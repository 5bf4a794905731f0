"""What the loop, the store, the renderer and the teachers need of a task: one small protocol.

A task is named by a string with a family prefix (`rune.families` has the registry):

- `door-close-v3` (no prefix): a MetaWorld v3 task (`rune.envs.MetaWorldEnv`);
- `gym:HalfCheetah-v5`: a gymnasium MuJoCo environment by its registered id;
- `dmc:walker-walk`: a DeepMind Control Suite task, as B-Pref runs them;
- `module:package.module:Factory`: a user's own gymnasium environment over a MuJoCo model.

Every family answers the same questions, so a segment of any task is stored, re-rendered and
labelled the same way: a reset drawn from a generator the task owns (seeded once), a step in the
project's dtypes with actions in [-1, 1], the full MuJoCo physics state (`mj_getState`) before each
step, and a `TaskState` that fixes what the reset chose beyond that state (MetaWorld's goal
placement; for most other tasks nothing, as their reset draws only `qpos`/`qvel`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, Self

import numpy as np

from rune.types import TaskState


class UnknownTaskError(ValueError):
    """A task name that no family has, or that its family cannot open; the message says the fix."""


@dataclasses.dataclass(frozen=True)
class Step:
    """What one environment step returned, in the project's dtypes."""

    obs: np.ndarray
    """Observation after the step, (obs_dim,) float32."""
    reward: float
    """Ground-truth reward (the oracle's truth)."""
    success: bool
    """The task's success flag for this step; always False for a task without one."""
    terminated: bool
    """True at a terminal state: the buffer does not bootstrap past it (MetaWorld never terminates;
    a gymnasium locomotion robot that falls does)."""
    truncated: bool
    """True when the episode hit its time limit (the buffer bootstraps past it)."""


@dataclasses.dataclass(frozen=True)
class TaskView:
    """What a labeller sees of one task."""

    camera: str
    """Camera name in the task's MuJoCo model (for example MetaWorld's `corner3` or gymnasium's
    `track`); `free` is MuJoCo's default free camera framing the whole model, and `default` the
    model's first camera, or the free one where it has none."""
    instruction: str
    """The question shown above the pair, for example `Which robot closes the door better?`."""


class Task(Protocol):
    """One task whose every step can be stored and replayed: what the project needs of it.

    Actions are float32 in [-1, 1] (a family rescales them to its own bounds), observations flat
    float32. `physics_state` before each step, with the episode's `task_state`, restores that step
    in a fresh task of the same name (`restore`), for rendering it and re-observing it.
    """

    task: str
    """The task's name with its family prefix, as `--task` takes it."""
    obs_dim: int
    """Length of an observation."""
    act_dim: int
    """Length of an action."""
    physics_dim: int
    """Length of a physics state."""
    max_episode_steps: int
    """Steps after which an episode is truncated."""
    has_success: bool
    """Whether the task reports success; without it the app and the summaries show return instead."""
    task_state: TaskState | None
    """What the last reset fixed (None before the first reset)."""
    view: TaskView
    """The camera to render and the question to ask."""

    @property
    def model(self) -> Any:
        """The MuJoCo `MjModel` (read-only use: rendering)."""
        ...

    @property
    def data(self) -> Any:
        """The MuJoCo `MjData` (read-only use: rendering)."""
        ...

    def reset(self) -> np.ndarray:
        """Start an episode drawn from the task's own seeded generator; return its first observation."""
        ...

    def step(self, action: np.ndarray) -> Step:
        """Apply `action` (clipped to [-1, 1]) for one control step."""
        ...

    def physics_state(self) -> np.ndarray:
        """The current full physics state (`mjSTATE_FULLPHYSICS`), (physics_dim,) float64."""
        ...

    def restore(self, task_state: TaskState, physics: np.ndarray) -> None:
        """Put the simulation exactly where a stored step was."""
        ...

    def observation_at(
        self, task_state: TaskState, physics: np.ndarray, previous_physics: np.ndarray | None
    ) -> np.ndarray:
        """The observation the task reports at a stored step (`previous_physics`: the step before,
        None at an episode's first step; tasks whose observation stacks frames need it)."""
        ...

    def rewards_of_actions(self, actions: np.ndarray) -> np.ndarray:
        """The true reward of each of `actions` (n, act_dim) from the current state, (n,), leaving
        the task exactly as it was (EPIC's canonical reward needs it)."""
        ...

    def close(self) -> None:
        """Release the simulation."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(self, *exc: object) -> None: ...


FULLPHYSICS_NAME = "mjSTATE_FULLPHYSICS"
"""The `mujoco.mjtState` every family stores: time, qpos, qvel, act, warm start, mocap, userdata."""


MODEL_FIELDS = ("geom_pos", "geom_quat", "geom_size", "light_pos", "light_dir")
"""`model` arrays beyond bodies and sites that tasks set at reset (the suite's reacher and swimmer
move their targets' geoms and lights), kept in `TaskState.model_fields`."""


class MujocoState:
    """Stores and restores a MuJoCo simulation's physics and the model fields a reset may move.

    The shared part of every family but MetaWorld (whose restore is its own): `TaskState` keeps
    `body_pos`, `body_quat`, `site_pos` and the `MODEL_FIELDS` as the reset left them, so a task
    whose reset moves a body, a marker, a geom or a light in the model (rather than in `qpos`)
    replays too.
    """

    def __init__(self, task: str, model: Any, data: Any) -> None:
        import mujoco

        self._mujoco, self._task = mujoco, task
        self._model, self._data = model, data
        self._spec = getattr(mujoco.mjtState, FULLPHYSICS_NAME)
        self.physics_dim = int(mujoco.mj_stateSize(model, self._spec))

    def task_state(self) -> TaskState:
        """What the reset fixed in the model, as a `TaskState` (no goal variation: index -1)."""
        model = self._model
        return TaskState(
            task=self._task,
            task_index=-1,
            body_pos=model.body_pos.copy(),
            body_quat=model.body_quat.copy(),
            site_pos=model.site_pos.copy(),
            target_pos=np.zeros(0),
            model_fields={name: np.array(getattr(model, name), np.float64) for name in MODEL_FIELDS},
        )

    def physics_state(self) -> np.ndarray:
        """The current full physics state, (physics_dim,) float64."""
        state = np.empty(self.physics_dim, np.float64)
        self._mujoco.mj_getState(self._model, self._data, state, self._spec)
        return state

    def restore(self, task_state: TaskState, physics: np.ndarray) -> None:
        """Model fields, then physics, then `mj_forward` so positions and sensors agree with them."""
        if task_state.task != self._task:
            raise ValueError(f"a {task_state.task} state cannot be restored in a {self._task} environment")
        model, data = self._model, self._data
        if task_state.body_pos.shape == model.body_pos.shape:
            model.body_pos[:] = task_state.body_pos
            model.body_quat[:] = task_state.body_quat
        if task_state.site_pos.shape == model.site_pos.shape:
            model.site_pos[:] = task_state.site_pos
        for name, array in task_state.model_fields.items():
            if name in MODEL_FIELDS and array.shape == getattr(model, name).shape:
                getattr(model, name)[:] = array
        physics = np.asarray(physics, np.float64)
        if physics.shape != (self.physics_dim,):
            raise ValueError(
                f"a physics state of {self._task} has {self.physics_dim} floats, got {physics.shape}"
            )
        self._mujoco.mj_setState(model, data, physics, self._spec)
        self._mujoco.mj_forward(model, data)

    def integration_state(self) -> np.ndarray:
        """Everything `mj_step` reads (`mjSTATE_INTEGRATION`: FULLPHYSICS plus controls and applied
        forces), for trying actions from one state and putting it back exactly."""
        spec = self._mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(self._mujoco.mj_stateSize(self._model, spec), np.float64)
        self._mujoco.mj_getState(self._model, self._data, state, spec)
        return state

    def set_integration_state(self, state: np.ndarray) -> None:
        """Inverse of `integration_state`, with derived quantities recomputed for readers between
        steps; the state is set once more after `mj_forward`, which overwrites the warm start."""
        mujoco, spec = self._mujoco, self._mujoco.mjtState.mjSTATE_INTEGRATION
        mujoco.mj_setState(self._model, self._data, state, spec)
        mujoco.mj_forward(self._model, self._data)
        mujoco.mj_setState(self._model, self._data, state, spec)


def scale_action(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """An action in [-1, 1] (clipped there first) mapped affinely onto [low, high], float64."""
    unit = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    return low + (unit + 1.0) * 0.5 * (high - low)


class StoredPhysics:
    """`physics_state` and `restore` through the task's `MujocoState` (`_state`), for the families
    over a plain MuJoCo simulation (gymnasium's, the suite's, one's own)."""

    _state: MujocoState

    def physics_state(self) -> np.ndarray:
        """The current full physics state, (physics_dim,) float64."""
        return self._state.physics_state()

    def restore(self, task_state: TaskState, physics: np.ndarray) -> None:
        """Put the simulation exactly where a stored step was (for rendering or observing it)."""
        self._state.restore(task_state, physics)
