"""DeepMind Control Suite tasks as `rune.tasks.Task`s: `dmc:walker-walk`, `dmc:cheetah-run`, ...

Run as B-Pref runs them (its `utils.make_env` through dmc2gym): the suite's task with
`task_kwargs={"random": seed}`, the observation dict flattened in its key order, actions in
[-1, 1], 1000-step episodes and an action repeat of 1 (B-Pref's configs pass dmc2gym no frame
skip), so that returns compare with B-Pref's. The suite's reward is the oracle's truth; a task's
termination (a zero discount) ends an episode without bootstrapping; the time limit truncates. The
suite reports no success flag.

dm_control is an optional dependency (`pip install 'rune-hitl[dmc]'`); version 1.0.28 is the one
built against MuJoCo 3.3.0, which MetaWorld 3.1.1 pins.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rune.envs import default_gl_backend
from rune.tasks import MujocoState, Step, StoredPhysics, TaskView, UnknownTaskError, scale_action
from rune.types import TaskState

ACTION_REPEAT = 1
"""Physics control steps per action, as B-Pref's DMC runs (dmc2gym's default `frame_skip`)."""

EPISODE_STEPS = 1000
"""The suite's episode length at an action repeat of 1 (its 1000 control steps)."""

REPLAY_UNSUPPORTED = frozenset({"quadruped-escape", "quadruped-fetch"})
"""Tasks whose reset redraws the model's height field (the terrain), which a `TaskState` does not
keep: their segments could not be re-rendered as they were, so they are refused."""


B_PREF_TASKS = ("walker-walk", "cheetah-run", "quadruped-walk")
"""The suite's tasks in B-Pref's benchmark, listed first."""


def _suite() -> Any:
    """dm_control's suite; dm_control picks its GL backend when first imported (GLFW, which warns
    without a display), so the project's default (EGL) is set first."""
    default_gl_backend()
    from dm_control import suite

    return suite


def task_names() -> list[str]:
    """Every suite task as `domain-task`, B-Pref's first, then the rest in order; empty without
    dm_control."""
    try:
        suite = _suite()
    except ImportError:
        return []
    names = sorted(f"{d}-{t}" for d, t in suite.ALL_TASKS if f"{d}-{t}" not in REPLAY_UNSUPPORTED)
    return [*B_PREF_TASKS, *(name for name in names if name not in B_PREF_TASKS)]


def check_dmc_name(name: str) -> tuple[str, str]:
    """(domain, task) of `walker-walk`; raises `UnknownTaskError` naming the fix."""
    import difflib

    try:
        _suite()
    except ImportError:
        raise UnknownTaskError(
            f"dmc:{name} needs dm_control: pip install 'rune-hitl[dmc]' (dm_control 1.0.28 for MuJoCo 3.3.0)"
        ) from None
    if name in REPLAY_UNSUPPORTED:
        raise UnknownTaskError(f"dmc:{name} redraws its terrain at every reset, which cannot be replayed")
    names = task_names()
    if name not in names:
        close = difflib.get_close_matches(name.replace("_", "-"), names, n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join('dmc:' + c for c in close)}?" if close else ""
        raise UnknownTaskError(
            f"the DeepMind Control Suite has no task {name!r}.{hint} For example dmc:walker-walk."
        )
    domain, _, task = name.partition("-")
    return domain, task


class DmcEnv(StoredPhysics):
    """One DeepMind Control Suite task, stepped, stored and replayed as a `Task`.

    The suite draws each episode's initial state from the `RandomState` it was seeded with, so the
    same seed gives the same episodes; what a reset moves in the model (a reacher's target) is in
    the `TaskState`.
    """

    def __init__(self, name: str, seed: int, max_episode_steps: int | None, view: TaskView) -> None:
        suite = _suite()
        domain, task = check_dmc_name(name)
        _numpy_in1d_for(domain)
        self.task, self.view = f"dmc:{name}", view
        self._env = suite.load(domain, task, task_kwargs={"random": seed})
        physics = self._env.physics
        self._model, self._data = physics.model.ptr, physics.data.ptr
        self._state = MujocoState(self.task, self._model, self._data)
        spec = self._env.action_spec()
        self._low, self._high = np.asarray(spec.minimum, np.float64), np.asarray(spec.maximum, np.float64)
        self._keys = list(self._env.observation_spec())
        self.obs_dim = int(sum(np.prod(s.shape) for s in self._env.observation_spec().values()))
        self.act_dim = int(np.prod(spec.shape))
        self.physics_dim = self._state.physics_dim
        self.max_episode_steps = min(max_episode_steps or EPISODE_STEPS, EPISODE_STEPS)
        self.has_success = False
        self.task_state: TaskState | None = None
        self._steps = 0

    @property
    def model(self) -> Any:
        """The MuJoCo model (read-only use: rendering)."""
        return self._model

    @property
    def data(self) -> Any:
        """The MuJoCo data (read-only use: rendering)."""
        return self._data

    def reset(self) -> np.ndarray:
        """Start an episode drawn from the suite's seeded generator; return its first observation."""
        time_step = self._env.reset()
        self.task_state = self._state.task_state()
        self._steps = 0
        return self._flat(time_step.observation)

    def step(self, action: np.ndarray) -> Step:
        """Apply `action` (clipped to [-1, 1], scaled to the task's bounds), `ACTION_REPEAT` times."""
        action = scale_action(action, self._low, self._high)
        reward = 0.0
        for _ in range(ACTION_REPEAT):
            time_step = self._env.step(action)
            reward += float(time_step.reward or 0.0)
            if time_step.last():
                break
        self._steps += 1
        terminated = time_step.last() and time_step.discount == 0.0
        return Step(
            obs=self._flat(time_step.observation),
            reward=reward,
            success=False,
            terminated=bool(terminated),
            truncated=not terminated and (time_step.last() or self._steps >= self.max_episode_steps),
        )

    def observation_at(
        self, task_state: TaskState, physics: np.ndarray, previous_physics: np.ndarray | None
    ) -> np.ndarray:
        """The suite's observation at a stored step (it reads the current state only)."""
        self.restore(task_state, physics)
        return self._flat(self._env.task.get_observation(self._env.physics))

    def rewards_of_actions(self, actions: np.ndarray) -> np.ndarray:
        """The suite's reward for taking each of `actions` (n, act_dim) from the current state, (n,);
        the task is left exactly as it was (integration state and step count put back)."""
        state = self._state.integration_state()
        attributes = dict(vars(self._env))
        rewards = np.empty(len(actions), np.float64)
        try:
            for i, action in enumerate(np.asarray(actions, np.float32)):
                rewards[i] = float(self._env.step(scale_action(action, self._low, self._high)).reward or 0.0)
                self._state.set_integration_state(state)
                vars(self._env).update(attributes)
        finally:
            self._state.set_integration_state(state)
            vars(self._env).update(attributes)
        return rewards

    def close(self) -> None:
        """Release the simulation."""
        self._env.close()

    def __enter__(self) -> DmcEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _flat(self, observation: Any) -> np.ndarray:
        parts = [np.asarray(observation[key], np.float64).ravel() for key in self._keys]
        return np.concatenate(parts).astype(np.float32)


class _NumpyWithIn1d:
    """numpy as dm_control 1.0.28's quadruped expects it: numpy 2.4 removed `in1d`, which that
    domain still calls, and `isin` is its replacement (dm_control's later releases call `isin`,
    but they need a newer MuJoCo than MetaWorld allows)."""

    in1d = staticmethod(np.isin)

    def __getattr__(self, name: str) -> Any:
        return getattr(np, name)


def _numpy_in1d_for(domain: str) -> None:
    """Give the quadruped domain's module a numpy with `in1d`; numpy itself is left alone."""
    if domain != "quadruped" or hasattr(np, "in1d"):
        return
    from dm_control.suite import quadruped

    if not isinstance(quadruped.np, _NumpyWithIn1d):
        quadruped.np = _NumpyWithIn1d()


def open_dmc(name: str, seed: int, max_episode_steps: int | None, view: TaskView) -> DmcEnv:
    """`dmc:DOMAIN-TASK`."""
    return DmcEnv(name, seed, max_episode_steps, view)
