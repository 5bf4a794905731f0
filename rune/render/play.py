"""`rune play RUN`: evaluation episodes of a run's latest policy (or of a policy file) as one clip.

Each frame is captioned with the episode's number, its true return so far and, from the step the
task is first solved, `success` (for a task that reports success). The episodes are deterministic
(the policy's mode) unless `--sampled`, on an environment seeded as the run's evaluation
environment is, so they are the episodes of the run's evaluations (the placements of its first
one, in order).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from rune.envs import Goals
from rune.families import open_task
from rune.render.backend import RenderError, select_backend
from rune.render.captions import GLYPH_HEIGHT, caption_scale, draw_caption
from rune.render.clips import ClipFormat, EncodeError, encode_frames, write_atomic
from rune.render.frames import FrameRenderer
from rune.render.main import SUFFIX_FORMATS, UsageError
from rune.render.views import task_view
from rune.tasks import Task, UnknownTaskError

EVAL_SEED_OFFSET = 10_000
"""`rune train` seeds its evaluation environment with the run's seed plus this."""


@dataclasses.dataclass(frozen=True)
class PlaySettings:
    """What `rune play` shows and how it draws it."""

    episodes: int = 3
    """Evaluation episodes, one after another in the clip."""
    seed: int | None = None
    """Seed of the environment's placements; None: the run's evaluation seed."""
    sampled: bool = False
    """Sample actions (as in training) instead of the policy's mode (as in evaluations)."""
    width: int = 224
    """Frame width."""
    height: int = 224
    """Frame height."""
    fps: float = 20
    """Playback frames per second."""
    camera: str | None = None
    """Camera name in the task's model (`free`: MuJoCo's free camera); None: the task's camera from
    assets/tasks.json or its family's default."""


@dataclasses.dataclass(frozen=True)
class EpisodeResult:
    """How one played episode went, by the task's ground truth."""

    true_return: float
    """Sum of the task's rewards."""
    success: bool | None
    """Whether the task was ever solved; None for a task without a success flag."""
    steps: int
    """Steps taken."""


def play_frames(
    policy: Callable[[np.ndarray], np.ndarray],
    env: Task,
    frames: FrameRenderer,
    episodes: int,
    results: list[EpisodeResult],
) -> Iterator[np.ndarray]:
    """Captioned frames of `episodes` episodes of `policy` (`obs -> action`), the first before any
    step; each episode's result is appended to `results` as it ends."""
    for episode in range(episodes):
        obs, total, success, steps, done = env.reset(), 0.0, False, 0, False
        while True:
            frame = frames.render(env.data)
            lines = [f"episode {episode + 1}/{episodes}", f"return {total:.1f}"]
            caption(frame, lines + ["success"] * success)
            yield frame
            if done:
                break
            step = env.step(policy(obs))
            obs, total, success = step.obs, total + step.reward, success or step.success
            steps, done = steps + 1, step.terminated or step.truncated
        results.append(EpisodeResult(total, success if env.has_success else None, steps))


def caption(frame: np.ndarray, lines: list[str]) -> None:
    """Write `lines` one under another into the frame's top-left corner, in place."""
    scale = caption_scale(frame.shape[0])
    for row, text in enumerate(lines):
        draw_caption(frame, text, 2 * scale, 2 * scale + row * (GLYPH_HEIGHT + 3) * scale, scale)


def play_main(run_dir: Path | None, out: Path, policy_file: Path | None, settings: PlaySettings) -> int:
    """Write the clip; returns the exit status (bad input is one line on stderr, never a traceback)."""
    from rune.store import StoreError
    from rune.trained import TrainedRunError
    from rune.weights import WeightsFileError

    out = Path(out)
    try:
        fmt = _check_arguments(run_dir, out, policy_file, settings)
        results: list[EpisodeResult] = []
        write_atomic(out, _render(run_dir, policy_file, settings, fmt, results))
    except (
        UsageError, StoreError, TrainedRunError, WeightsFileError, RenderError, EncodeError, UnknownTaskError,
    ) as error:  # fmt: skip
        print(f"rune play: error: {error}", file=sys.stderr)
        return 2 if isinstance(error, UsageError) else 1
    except OSError as error:
        print(f"rune play: error: cannot write {out}: {error.strerror or error}", file=sys.stderr)
        return 1
    for number, result in enumerate(results, 1):
        outcome = {True: ", success", False: ", no success", None: ""}[result.success]
        print(f"episode {number}: return {result.true_return:.1f}{outcome} in {result.steps} steps")
    if results and results[0].success is None:
        mean = sum(result.true_return for result in results) / len(results)
        print(f"wrote {len(results)} episodes (mean return {mean:.1f}) to {out}")
    else:
        solved = sum(bool(result.success) for result in results)
        print(f"wrote {len(results)} episodes ({solved} solved) to {out}")
    return 0


def _check_arguments(
    run_dir: Path | None, out: Path, policy_file: Path | None, settings: PlaySettings
) -> ClipFormat:
    if (run_dir is None) == (policy_file is None):
        raise UsageError("give a run directory or --policy FILE, not both")
    if run_dir is not None and not Path(run_dir).is_dir():
        raise UsageError(f"no run directory at {run_dir}")
    if settings.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, not {settings.episodes}")
    fmt = SUFFIX_FORMATS.get(out.suffix.lower())
    if fmt is None:
        raise UsageError(f"cannot tell the video format of {out}: name it .mp4 or .gif")
    if not out.parent.is_dir() or not os.access(out.parent, os.W_OK):
        raise UsageError(f"cannot write {out}: {out.parent} is not a writable directory")
    return fmt


def _render(
    run_dir: Path | None,
    policy_file: Path | None,
    settings: PlaySettings,
    fmt: ClipFormat,
    results: list[EpisodeResult],
) -> bytes:
    """The encoded clip of the episodes; `results` gets each episode's outcome."""
    from rune.policy import load_policy, policy_of_run
    from rune.trained import read_trained_run

    select_backend()  # before any environment imports mujoco
    deterministic = not settings.sampled
    if run_dir is not None:
        run = read_trained_run(run_dir)
        seed = run.config.seed + EVAL_SEED_OFFSET if settings.seed is None else settings.seed
        policy = policy_of_run(run, deterministic, np.random.default_rng(seed))
    else:
        assert policy_file is not None
        seed = EVAL_SEED_OFFSET if settings.seed is None else settings.seed
        policy = load_policy(policy_file, deterministic, np.random.default_rng(seed))
    info = policy.info
    if info.task is None:
        raise UsageError(f"{policy_file} does not say which task it learned, so it cannot be played")
    goals: Goals = "mt1" if info.goals == "mt1" else "paper"
    with open_task(info.task, seed, info.max_episode_steps, goals) as env:
        camera = settings.camera or task_view(info.task).camera
        with FrameRenderer(env.model, settings.width, settings.height, camera) as frames:
            played = play_frames(policy, env, frames, settings.episodes, results)
            return encode_frames(played, settings.fps, fmt)
