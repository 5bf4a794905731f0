"""MetaWorld v3 tasks whose every step can be replayed: seeded, float32, with captured physics.

`MetaWorldEnv` is the MetaWorld family of `rune.tasks.Task` (names with no prefix). An episode's
reset fixes a `TaskState` (which goal variation, where the objects and markers sit); each step's
full physics state comes from `mujoco.mj_getState`. Together they restore any stored step in a
fresh environment, with the same observation and the same rendered frame.
"""

from __future__ import annotations

import difflib
import os
from typing import Any, Literal

import numpy as np

from rune.tasks import Step, TaskView, UnknownTaskError
from rune.types import TaskState

__all__ = [
    "GOALS",
    "Goals",
    "MetaWorldEnv",
    "Step",
    "UnknownTaskError",
    "check_task",
    "default_gl_backend",
    "task_names",
]


def task_names() -> list[str]:
    """All MetaWorld v3 task names."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return sorted(ALL_V3_ENVIRONMENTS)


def check_task(name: str) -> str:
    """Return `name` if MetaWorld v3 has it; otherwise raise with the closest valid names."""
    names = task_names()
    if name in names:
        return name
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.4)
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    raise UnknownTaskError(
        f"unknown MetaWorld task {name!r}.{hint} Valid names end in -v3, for example door-close-v3."
    )


Goals = Literal["paper", "mt1"]
"""How each episode's goal and object placement are drawn, and whether the policy sees the goal.

- `paper`: as B-Pref and the RUNE paper run MetaWorld (the task class built directly with
  `_freeze_rand_vec = False`, goal hidden): a fresh placement drawn uniformly from the task's
  random-reset space at every reset, and the observation's last three entries (the goal) zero.
- `mt1`: MetaWorld's MT1 benchmark: one of its 50 fixed variations per episode, goal observable.
"""

GOALS: tuple[Goals, ...] = ("paper", "mt1")
"""Every environment protocol, the default first."""


class MetaWorldEnv:
    """One MetaWorld v3 task, each episode's goal placement drawn by `goals` from a seeded generator.

    Uses MetaWorld's environment classes directly rather than gymnasium's wrapper stack, so
    episodes end only at the time limit (no auto-termination on success), and seeds every reset
    from the generator this object owns, never from numpy's global one as B-Pref does: under `mt1`
    the variation is chosen here; under `paper` MetaWorld draws the placement from this generator,
    redrawing it as the task's own code does until its constraints hold.
    """

    def __init__(
        self, task: str, seed: int, max_episode_steps: int | None = None, goals: Goals = "paper"
    ) -> None:
        import metaworld
        import mujoco

        self.task = check_task(task)
        if goals not in GOALS:
            raise ValueError(f"unknown goals protocol {goals!r}: choose one of {', '.join(GOALS)}")
        self.goals: Goals = goals
        if goals == "mt1":
            benchmark = metaworld.MT1(self.task, seed=seed)
            self._tasks = benchmark.train_tasks
            self._env = benchmark.train_classes[self.task]()
        else:
            from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_HIDDEN

            self._tasks = []
            # The goal-hidden classes take a seed, which their base class's signature does not show.
            self._env = ALL_V3_ENVIRONMENTS_GOAL_HIDDEN[f"{self.task}-goal-hidden"](seed=seed)  # type: ignore[call-arg]
        self._rng = np.random.default_rng(seed)
        self._mujoco = mujoco
        self._state_spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.max_episode_steps = min(
            max_episode_steps or self._env.max_path_length, self._env.max_path_length
        )
        self.obs_dim = int(np.prod(self._env.observation_space.shape or (0,)))
        self.act_dim = int(np.prod(self._env.action_space.shape or (0,)))
        self.physics_dim = int(mujoco.mj_stateSize(self._env.model, self._state_spec))
        self.task_state: TaskState | None = None
        self.has_success = True
        self.view: TaskView = _view(self.task)
        self._steps = 0

    @property
    def model(self) -> Any:
        """The MuJoCo model (read-only use: rendering)."""
        return self._env.model

    @property
    def data(self) -> Any:
        """The MuJoCo data (read-only use: rendering)."""
        return self._env.data

    def reset(self) -> np.ndarray:
        """Start an episode on a freshly drawn goal placement; return the first observation."""
        if self.goals == "mt1":
            index = int(self._rng.integers(len(self._tasks)))
            self._env.set_task(self._tasks[index])
        else:
            index = -1
            # MetaWorld draws the placement itself, from the generator it is handed: many tasks
            # redraw it in a loop until a constraint holds (goal and object apart, say), and a
            # placement frozen for them would be redrawn as the same rejected one forever.
            self._env._freeze_rand_vec = False
            self._env.seeded_rand_vec = True
            self._env.np_random = self._rng
        self._env.reset()
        model = self._env.model
        # Seven tasks (dial-turn, door-lock, drawer-open, faucet-open, lever-pull, window-close,
        # window-open) move a body after the hand's reset steps without recomputing positions, so
        # MetaWorld's first observation describes a state the physics is not in. Computed afresh,
        # the first observation is what a replay of the stored step returns.
        self._mujoco.mj_forward(model, self._env.data)
        current = self._env._get_curr_obs_combined_no_goal()
        self._env._prev_obs = current.copy()
        self.task_state = TaskState(
            task=self.task,
            task_index=index,
            body_pos=model.body_pos.copy(),
            body_quat=model.body_quat.copy(),
            site_pos=model.site_pos.copy(),
            target_pos=np.asarray(self._env._target_pos, np.float64).copy(),
        )
        self._steps = 0
        return self._observation(current, current, self.task_state)

    def step(self, action: np.ndarray) -> Step:
        """Apply `action` (clipped to [-1, 1]) for one control step."""
        action = np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        obs, reward, _, truncated, info = self._env.step(action)
        self._steps += 1
        return Step(
            obs=obs.astype(np.float32),
            reward=float(reward),
            success=bool(info["success"]),
            terminated=False,
            truncated=bool(truncated) or self._steps >= self.max_episode_steps,
        )

    def physics_state(self) -> np.ndarray:
        """The current full physics state, (physics_dim,) float64."""
        state = np.empty(self.physics_dim, np.float64)
        self._mujoco.mj_getState(self._env.model, self._env.data, state, self._state_spec)
        return state

    def restore(self, task_state: TaskState, physics: np.ndarray) -> None:
        """Put the simulation exactly where a stored step was (for rendering or observing it)."""
        if task_state.task != self.task:
            raise ValueError(f"a {task_state.task} state cannot be restored in a {self.task} environment")
        model, data = self._env.model, self._env.data
        model.body_pos[:] = task_state.body_pos
        model.body_quat[:] = task_state.body_quat
        model.site_pos[:] = task_state.site_pos
        self._mujoco.mj_setState(model, data, np.asarray(physics, np.float64), self._state_spec)
        self._mujoco.mj_forward(model, data)

    def observation_at(
        self, task_state: TaskState, physics: np.ndarray, previous_physics: np.ndarray | None
    ) -> np.ndarray:
        """The observation MetaWorld reports at a stored step.

        MetaWorld stacks the current and the previous frame's features and appends the goal, so
        the previous step's physics is needed too (None at an episode's first step, where
        MetaWorld repeats the current frame).
        """
        # MetaWorld exposes the per-frame features only through this private method.
        features = self._env._get_curr_obs_combined_no_goal
        self.restore(task_state, physics)
        current = features()
        if previous_physics is not None:
            self.restore(task_state, previous_physics)
            previous = features()
            self.restore(task_state, physics)
        else:
            previous = current
        return self._observation(current, previous, task_state)

    def _observation(self, current: np.ndarray, previous: np.ndarray, task_state: TaskState) -> np.ndarray:
        """MetaWorld's observation from two frames' features: the goal is hidden under `paper`."""
        goal = np.zeros(3) if self.goals == "paper" else task_state.target_pos
        return np.hstack((current, previous, goal)).astype(np.float32)

    def rewards_of_actions(self, actions: np.ndarray) -> np.ndarray:
        """MetaWorld's reward for taking each of `actions` (n, act_dim) from the current state, (n,).

        The environment is left exactly as it was: the next real step returns the same observation
        and reward as without this call. `restore` cannot serve here: FULLPHYSICS leaves out the
        mocap target and controls a step starts from, so this snapshots `mjSTATE_INTEGRATION`
        (everything `mj_step` reads) and MetaWorld's per-step attributes (path length, previous
        frame of the stacked observation), and puts both back after every trial step.
        """
        mujoco, sim = self._mujoco, self._env
        model, data = sim.model, sim.data
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(model, spec), np.float64)
        mujoco.mj_getState(model, data, physics, spec)
        attributes = dict(vars(sim))
        rewards = np.empty(len(actions), np.float64)
        try:
            for i, action in enumerate(np.clip(np.asarray(actions, np.float32), -1.0, 1.0)):
                rewards[i] = float(sim.step(action)[1])
                mujoco.mj_setState(model, data, physics, spec)
                vars(sim).clear()
                vars(sim).update(attributes)
        finally:
            # mj_forward refreshes derived quantities (site positions) that readers between steps
            # see, but also overwrites the solver's warm start: set the state once more after it.
            mujoco.mj_setState(model, data, physics, spec)
            mujoco.mj_forward(model, data)
            mujoco.mj_setState(model, data, physics, spec)
            vars(sim).clear()
            vars(sim).update(attributes)
        return rewards

    def close(self) -> None:
        """Release the simulation."""
        self._env.close()

    def __enter__(self) -> MetaWorldEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _view(task: str) -> TaskView:
    from rune.render.views import task_view  # the render package imports this module

    return task_view(task)


def default_gl_backend() -> None:
    """Choose EGL for MuJoCo's off-screen rendering unless the user already picked a backend."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
