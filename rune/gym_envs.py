"""Gymnasium environments over a MuJoCo model as `rune.tasks.Task`s: `gym:ID` and `module:Factory`.

`gym:HalfCheetah-v5` is any id gymnasium registers (its MuJoCo locomotion and manipulation tasks
above all); `module:package.module:Factory` is a user's own environment: a class or a function that
takes no arguments and returns a gymnasium `Env` whose unwrapped object has MuJoCo `model` and
`data` attributes, as every `gymnasium.envs.mujoco.MujocoEnv` does.

Such an environment's reset draws only `qpos` and `qvel` (from the generator gymnasium seeds), so
the physics state replays any step; model fields a reset moves are kept in the `TaskState` as for
every family. Actions in [-1, 1] are mapped onto the action space's bounds. The environment's own
reward is the oracle's truth, its `terminated` ends an episode without bootstrapping and its time
limit (or `--max-episode-steps`, the shorter) truncates. An environment whose class `metadata` sets
`rune_success: True` reports success as `info["success"]` or `info["is_success"]`; gymnasium's
MuJoCo tasks have none, and the app shows their return instead.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from rune.tasks import MujocoState, Step, StoredPhysics, TaskView, UnknownTaskError, scale_action
from rune.types import TaskState

SUCCESS_KEYS = ("success", "is_success")
"""`info` keys read as the success flag, MetaWorld's and gymnasium's conventions."""

UNLIMITED = 2**62
"""The episode limit of an environment with no time limit of its own when none is given (a
renderer's, which never steps): its episodes end only when it terminates."""

GYM_MUJOCO_IDS = (
    "HalfCheetah-v5", "Hopper-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5", "HumanoidStandup-v5",
    "Swimmer-v5", "Reacher-v5", "Pusher-v5", "InvertedPendulum-v5", "InvertedDoublePendulum-v5",
)  # fmt: skip
"""Gymnasium's MuJoCo tasks (v5): the ones the new-run form lists; any other registered id works too."""


class GymMujocoEnv(StoredPhysics):
    """A gymnasium environment over a MuJoCo model, stepped, stored and replayed as a `Task`.

    Each reset seeds gymnasium from this object's own generator (seeded once), so the same seed
    gives the same episodes, and an episode is fixed by its first physics state alone.
    """

    def __init__(self, task: str, env: Any, seed: int, max_episode_steps: int | None, view: TaskView) -> None:
        import mujoco

        self.task, self.view, self._env = task, view, env
        self._sim = _check_mujoco_env(task, env)
        self._mujoco = mujoco
        self._state = MujocoState(task, self._sim.model, self._sim.data)
        self._low, self._high = _action_bounds(task, env.action_space)
        self._rng = np.random.default_rng(seed)
        limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
        limits = [n for n in (limit, max_episode_steps) if n]
        self.max_episode_steps = int(min(limits, default=UNLIMITED))
        self.obs_dim = _flat_size(task, env.observation_space)
        self.act_dim = len(self._low)
        self.physics_dim = self._state.physics_dim
        self.has_success = _reports_success(env)
        self.task_state: TaskState | None = None
        self._steps = 0

    @property
    def model(self) -> Any:
        """The MuJoCo model (read-only use: rendering)."""
        return self._sim.model

    @property
    def data(self) -> Any:
        """The MuJoCo data (read-only use: rendering)."""
        return self._sim.data

    def reset(self) -> np.ndarray:
        """Start an episode from a seed drawn from this object's generator; return its first observation."""
        obs, _ = self._env.reset(seed=int(self._rng.integers(2**31)))
        self.task_state = self._state.task_state()
        self._steps = 0
        return _flat(obs)

    def step(self, action: np.ndarray) -> Step:
        """Apply `action` (clipped to [-1, 1], then scaled to the action space) for one control step."""
        obs, reward, terminated, truncated, info = self._env.step(self._scaled(action))
        self._steps += 1
        return Step(
            obs=_flat(obs),
            reward=float(reward),
            success=_success(info),
            terminated=bool(terminated),
            truncated=not terminated and (bool(truncated) or self._steps >= self.max_episode_steps),
        )

    def observation_at(
        self, task_state: TaskState, physics: np.ndarray, previous_physics: np.ndarray | None
    ) -> np.ndarray:
        """The observation at a stored step, from the environment's own `_get_obs` after a restore.

        Exact for observations of `qpos` and `qvel` (HalfCheetah, Hopper, Walker2d, Swimmer,
        InvertedPendulum). Where an observation reads positions or contact forces that MuJoCo
        leaves one substep behind during a step (Reacher's fingertip, Ant's `cfrc_ext`), the
        restored state's fresh values come back instead. `previous_physics` is not needed.
        """
        get_obs = getattr(self._sim, "_get_obs", None)
        if get_obs is None:
            raise NotImplementedError(f"{self.task} has no _get_obs: its observations cannot be recomputed")
        self.restore(task_state, physics)
        self._mujoco.mj_rnePostConstraint(self._sim.model, self._sim.data)
        return _flat(get_obs())

    def rewards_of_actions(self, actions: np.ndarray) -> np.ndarray:
        """The environment's reward for taking each of `actions` (n, act_dim) from the current state.

        The environment is left exactly as it was: MuJoCo's integration state and every wrapper's
        and the environment's attributes are put back after each trial step.
        """
        state = self._state.integration_state()
        layers = list(_layers(self._env))
        attributes = [dict(vars(layer)) for layer in layers]
        rewards = np.empty(len(actions), np.float64)
        try:
            for i, action in enumerate(np.asarray(actions, np.float32)):
                rewards[i] = float(self._env.step(self._scaled(action))[1])
                self._state.set_integration_state(state)
                _put_back(layers, attributes)
        finally:
            self._state.set_integration_state(state)
            _put_back(layers, attributes)
        return rewards

    def close(self) -> None:
        """Release the simulation."""
        self._env.close()

    def __enter__(self) -> GymMujocoEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _scaled(self, action: np.ndarray) -> np.ndarray:
        return scale_action(action, self._low, self._high).astype(self._env.action_space.dtype)


def open_gym(name: str, seed: int, max_episode_steps: int | None, view: TaskView) -> GymMujocoEnv:
    """`gym:NAME`: a registered gymnasium id, made with its defaults."""
    import gymnasium

    check_gym_id(name)
    return _adopt(f"gym:{name}", gymnasium.make(name), seed, max_episode_steps, view)


def _adopt(task: str, env: Any, seed: int, max_episode_steps: int | None, view: TaskView) -> GymMujocoEnv:
    """`env` as the task `task`, closed if it cannot be one."""
    try:
        return GymMujocoEnv(task, env, seed, max_episode_steps, view)
    except BaseException:
        env.close()
        raise


def check_gym_id(name: str) -> str:
    """`name` if gymnasium registers it; otherwise raise with the closest ids."""
    import difflib

    import gymnasium

    if name in gymnasium.registry:
        return name
    close = difflib.get_close_matches(name, list(gymnasium.registry), n=3, cutoff=0.5)
    hint = f" Did you mean {', '.join('gym:' + c for c in close)}?" if close else ""
    raise UnknownTaskError(f"gymnasium has no environment {name!r}.{hint} For example gym:HalfCheetah-v5.")


def open_module(name: str, seed: int, max_episode_steps: int | None, view: TaskView) -> GymMujocoEnv:
    """`module:PACKAGE.MODULE:FACTORY`: the user's factory called with no arguments."""
    factory = load_factory(name)
    try:
        env = factory()
    except Exception as error:
        raise UnknownTaskError(
            f"module:{name} failed to build its environment: {type(error).__name__}: {error}"
        ) from None
    return _adopt(f"module:{name}", env, seed, max_episode_steps, view)


def check_module(name: str) -> str:
    """`name` if its factory builds an environment rune can run (built once and closed, so that a
    form or a command line hears what is wrong before a trainer starts); raises `UnknownTaskError`."""
    open_module(name, 0, None, TaskView("default", "")).close()
    return name


def load_factory(name: str) -> Callable[[], Any]:
    """The class or function `module:NAME` names, imported (the working directory is importable, as
    for `python -m`); raises `UnknownTaskError` saying what is wrong."""
    module_name, _, attribute = name.partition(":")
    if not module_name or not attribute:
        raise UnknownTaskError(
            f"module:{name} must name a module and a factory in it, as module:my_robot.envs:MyRobotEnv"
        )
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise UnknownTaskError(
            f"module:{name}: cannot import {module_name} ({error}); run from the directory that holds it "
            "or install it"
        ) from None
    factory = getattr(module, attribute, None)
    if not callable(factory):
        raise UnknownTaskError(f"module:{name}: {module_name} has no class or function {attribute!r}")
    return factory


def module_metadata(name: str) -> dict[str, Any]:
    """The factory's class-level `metadata` dict (a gymnasium `Env` subclass has one), where the user
    may set `rune_camera` and `rune_question`; empty for a plain function."""
    metadata = getattr(load_factory(name), "metadata", None)
    return metadata if isinstance(metadata, dict) else {}


def _check_mujoco_env(task: str, env: Any) -> Any:
    """The unwrapped environment, once it is known to hold a MuJoCo model and data."""
    import mujoco

    sim = getattr(env, "unwrapped", None)
    model, data = getattr(sim, "model", None), getattr(sim, "data", None)
    if not (isinstance(model, mujoco.MjModel) and isinstance(data, mujoco.MjData)):
        raise UnknownTaskError(
            f"{task} is not a MuJoCo environment: its unwrapped object needs `model` (mujoco.MjModel) "
            "and `data` (mujoco.MjData) attributes"
        )
    return sim


def _action_bounds(task: str, space: Any) -> tuple[np.ndarray, np.ndarray]:
    low = np.asarray(getattr(space, "low", np.nan), np.float64).ravel()
    high = np.asarray(getattr(space, "high", np.nan), np.float64).ravel()
    if low.ndim != 1 or not (np.isfinite(low).all() and np.isfinite(high).all()) or not (low < high).all():
        raise UnknownTaskError(f"{task} needs a Box action space with finite bounds, got {space}")
    return low, high


def _flat_size(task: str, space: Any) -> int:
    shape = getattr(space, "shape", None)
    if shape is None or getattr(space, "dtype", None) is None or not np.issubdtype(space.dtype, np.number):
        raise UnknownTaskError(f"{task} needs a Box observation space (flatten a Dict one), got {space}")
    return int(np.prod(shape))


def _flat(obs: Any) -> np.ndarray:
    return np.asarray(obs, np.float32).ravel()


def _success(info: dict[str, Any]) -> bool:
    return any(bool(info.get(key, False)) for key in SUCCESS_KEYS)


def _reports_success(env: Any) -> bool:
    """Whether the environment declares a success flag (`metadata["rune_success"]`): known before
    the first step, so that every evaluation of a run reports the same statistics."""
    return bool(getattr(env.unwrapped, "metadata", {}).get("rune_success", False))


def _layers(env: Any) -> Iterator[Any]:
    """The environment and each wrapper around it, outermost first."""
    while env is not None:
        yield env
        env = getattr(env, "env", None)


def _put_back(layers: list[Any], attributes: list[dict[str, Any]]) -> None:
    for layer, saved in zip(layers, attributes, strict=True):
        vars(layer).clear()
        vars(layer).update(saved)
