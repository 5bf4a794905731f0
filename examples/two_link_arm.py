"""A robot of your own for rune: a two-link arm that reaches for a target, in a page of MJCF and Python.

rune takes any gymnasium environment whose unwrapped object has MuJoCo `model` and `data`
attributes. This one builds its model from the MJCF below, draws a new target at every reset (a
site the reset moves in the model, which rune stores with each episode so that clips replay it)
and pays the negative distance from the fingertip to the target, less a small cost for effort.

    rune train --task module:examples.two_link_arm:TwoLinkArm --max-episode-steps 100
    rune serve --task module:examples.two_link_arm:TwoLinkArm --max-episode-steps 100

(run from the repository's root, or name the module as it is importable from where you are).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import mujoco
import numpy as np

MJCF = """
<mujoco model="two-link-arm">
  <option timestep="0.01"/>
  <worldbody>
    <light pos="0 0 2"/>
    <camera name="above" pos="0 0 0.8"/>
    <geom name="floor" type="plane" size="0.6 0.6 0.01" rgba="0.85 0.85 0.8 1"/>
    <site name="target" pos="0.2 0.1 0.02" size="0.025" rgba="0.9 0.2 0.2 1"/>
    <body name="upper" pos="0 0 0.02">
      <joint name="shoulder" type="hinge" axis="0 0 1" damping="0.05"/>
      <geom type="capsule" fromto="0 0 0 0.15 0 0" size="0.015" rgba="0.2 0.4 0.8 1"/>
      <body name="fore" pos="0.15 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" range="-2.6 2.6" damping="0.05"/>
        <geom type="capsule" fromto="0 0 0 0.15 0 0" size="0.012" rgba="0.3 0.6 0.9 1"/>
        <site name="fingertip" pos="0.15 0 0" size="0.015" rgba="0.1 0.1 0.1 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" gear="0.3" ctrlrange="-1 1"/>
    <motor joint="elbow" gear="0.3" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""

REACHED = 0.03
"""Distance (m) from fingertip to target at which the step counts as a success."""


class TwoLinkArm(gymnasium.Env):
    """Reach a target drawn anew at each reset; observation: joint angles and speeds, target, gap."""

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": [],
        "rune_camera": "above",  # rune's camera and question for this task (else it picks its own)
        "rune_question": "Which arm reaches the red target better?",
        "rune_success": True,  # `info["success"]` is this task's success flag
    }

    def __init__(self) -> None:
        self.model = mujoco.MjModel.from_xml_string(MJCF)
        self.data = mujoco.MjData(self.model)
        self._target = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "target")
        self._tip = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "fingertip")
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (8,), np.float64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self.np_random.uniform(-0.3, 0.3, 2)
        radius, angle = self.np_random.uniform(0.08, 0.28), self.np_random.uniform(-np.pi, np.pi)
        self.model.site_pos[self._target, :2] = radius * np.cos(angle), radius * np.sin(angle)
        mujoco.mj_forward(self.model, self.data)
        return self._get_obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.data.ctrl[:] = np.clip(action, -1.0, 1.0)
        mujoco.mj_step(self.model, self.data, nstep=2)
        mujoco.mj_forward(self.model, self.data)  # sites where the new state has them
        distance = float(np.linalg.norm(self._gap()))
        reward = -distance - 0.01 * float(np.square(action).sum())
        return self._get_obs(), reward, False, False, {"success": distance < REACHED}

    def _gap(self) -> np.ndarray:
        return self.data.site_xpos[self._target, :2] - self.data.site_xpos[self._tip, :2]

    def _get_obs(self) -> np.ndarray:
        target = self.model.site_pos[self._target, :2]
        return np.concatenate([self.data.qpos, self.data.qvel, target, self._gap()])
