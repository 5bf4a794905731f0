"""Shared test setup: off-screen rendering through EGL, small torch thread pools."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import torch

torch.set_num_threads(2)
