"""Clip rendering speed: our fast path beside gymnasium's own `env.render()`, in one run.

    .venv/bin/python bench/bench_render.py [--task gym:HalfCheetah-v5] [--frames 100] [--repeats 3]

Rows: frames per second re-rendering a stored rollout of `--task` (door-close-v3 from corner2 by
default; any family's task from its own camera) at 224x224 (fast path, and with the model's full
visual quality), gymnasium's `render_mode="rgb_array"` path on the same task and size (MetaWorld's
MT1 and `gym:` ids; the other families have no gymnasium render path), then the seconds from two
stored 50-step segments to a finished side-by-side MP4: rendered first and encoded after, or
streamed into ffmpeg as frames are ready.
Each figure is the fastest of `repeats` runs (the machine may be shared); the load average
before and after is printed with the table.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable

from rune.render import select_backend

LAUNCH_ENV = dict(os.environ)
"""The environment before `select_backend` picks rune's Mesa settings."""

select_backend()  # before gymnasium or MetaWorld import mujoco

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402

from rune.families import open_task  # noqa: E402
from rune.render import SegmentRenderer, encode_frames, encode_pair, render_pair_clip, task_view  # noqa: E402
from rune.types import Segment  # noqa: E402

TASK, CAMERA, SIZE = "door-close-v3", "corner2", 224
"""The default task and camera (MetaWorld's door, the figures BENCHMARKS.md has tracked), and the size."""


@dataclasses.dataclass(frozen=True)
class Args:
    """Benchmark settings."""

    task: str = TASK
    """The task whose rollout is rendered, of any family (`gym:HalfCheetah-v5`, `dmc:walker-walk`)."""
    camera: str | None = None
    """Its camera; None: corner2 for the default task, else the task's own (`rune.render.task_view`)."""
    frames: int = 100
    """Frames per frames-per-second measurement."""
    pair_length: int = 50
    """Steps in each segment of a pair."""
    slow_frames: int = 30
    """Frames per measurement of the slow paths (quality=True, gymnasium)."""
    repeats: int = 5
    """Runs per figure (the fastest is reported)."""
    threads: int = 2
    """Render threads of the SegmentRenderer under test."""
    slow_paths_only: bool = False
    """Measure only the slow paths and print them as JSON (the benchmark runs this in a child)."""


def camera_of(args: Args) -> str:
    """The camera the benchmark renders from."""
    return args.camera or (CAMERA if args.task == TASK else task_view(args.task).camera)


def stored_rollout(task: str, steps: int, seed: int = 0) -> Segment:
    """A random-action rollout with its physics states, as the store would hold it.

    It steps on past a termination (a fallen hopper lies on, and still renders), and no time limit
    cuts it short, so that every task gives `steps` frames.
    """
    rng = np.random.default_rng(seed)
    with open_task(task, seed, max_episode_steps=10**9) as env:
        obs, physics, actions = [env.reset()], [], []
        for _ in range(steps):
            physics.append(env.physics_state())
            actions.append(rng.uniform(-1, 1, env.act_dim).astype(np.float32))
            obs.append(env.step(actions[-1]).obs)
        assert env.task_state is not None
        return Segment(
            obs=np.stack(obs[:-1]),
            act=np.stack(actions),
            true_reward=np.zeros(steps, np.float32),
            physics=np.stack(physics),
            task_state=env.task_state,
            episode=seed,
            start=0,
        )


def window(segment: Segment, start: int, stop: int) -> Segment:
    """Steps `start` to `stop` of a segment."""
    cut = slice(start, stop)
    return dataclasses.replace(
        segment,
        obs=segment.obs[cut],
        act=segment.act[cut],
        true_reward=segment.true_reward[cut],
        physics=segment.physics[cut],
        start=segment.start + start,
    )


Row = tuple[str, str, str]
"""A table row: what was measured, its wall-clock figure, its CPU figure."""


@dataclasses.dataclass(frozen=True)
class Timing:
    """One measured run."""

    wall: float
    """Wall-clock seconds."""
    cpu: float
    """CPU seconds of this process's threads and of its finished children (ffmpeg)."""


def cpu_seconds() -> float:
    """CPU time used so far by this process and its waited-for children."""
    times = os.times()
    return times.user + times.system + times.children_user + times.children_system


def fastest(run: Callable[[], object], repeats: int) -> Timing:
    """The fastest of `repeats` timed calls of `run()`, after one warm-up call.

    The fastest, not the median: on a shared machine the slower runs measure the neighbours.
    """
    run()
    timings = []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), cpu_seconds()
        run()
        timings.append(Timing(time.perf_counter() - wall, cpu_seconds() - cpu))
    return min(timings, key=lambda timing: timing.wall)


def per_frame(timing: Timing, frames: int, label: str) -> tuple[str, str, str]:
    """A table row: frames per second, and CPU milliseconds per frame."""
    return label, f"{frames / timing.wall:.1f} frames/s", f"{timing.cpu / frames * 1e3:.1f} ms/frame"


def seconds(timing: Timing, label: str, note: str = "") -> tuple[str, str, str]:
    """A table row: wall seconds, and CPU seconds."""
    return label, f"{timing.wall:.2f} s{note}", f"{timing.cpu:.2f} s"


def gymnasium_render(task: str, camera: str, frames: int, repeats: int) -> Timing | None:
    """The fastest of `repeats` runs of `frames` calls of gymnasium's own render path (steps not
    timed); None for a family gymnasium does not render (the suite's, one's own)."""
    if task.startswith("gym:"):
        named = {} if camera in ("free", "default") else {"camera_name": camera}
        env = gym.make(task.removeprefix("gym:"), render_mode="rgb_array", width=SIZE, height=SIZE, **named)
    elif ":" in task:
        return None
    else:
        # corner2 through gymnasium comes out upside down; only its speed matters here.
        env = gym.make(
            "Meta-World/MT1",
            env_name=task,
            render_mode="rgb_array",
            camera_name=camera,
            width=SIZE,
            height=SIZE,
        )
    env.reset(seed=0)
    timings = []
    for _ in range(repeats + 1):
        wall = cpu = 0.0
        for _ in range(frames):
            env.step(env.action_space.sample())
            start_wall, start_cpu = time.perf_counter(), cpu_seconds()
            env.render()
            wall, cpu = wall + time.perf_counter() - start_wall, cpu + cpu_seconds() - start_cpu
        timings.append(Timing(wall, cpu))
    env.close()
    return min(timings[1:], key=lambda timing: timing.wall)


def bench_ours(args: Args, rollout: Segment) -> tuple[list[Row], float]:
    """Rows for our renderer and encoder; also our fast-path frames per second."""
    task, camera = args.task, camera_of(args)
    n = args.pair_length
    segment, first, second = window(rollout, 0, args.frames), window(rollout, 0, n), window(rollout, n, 2 * n)
    start = time.perf_counter()
    with SegmentRenderer(task, SIZE, SIZE, camera=camera, threads=args.threads) as renderer:
        rows = [
            ("open SegmentRenderer: first render thread ready", f"{time.perf_counter() - start:.2f} s", "")
        ]
        serving = renderer.wait_ready()
        rows.append(
            (
                f"  all {args.threads} threads ready ({serving} serving)",
                f"{time.perf_counter() - start:.2f} s",
                "",
            )
        )
        # The figures that matter first, while the machine is as quiet as it will be.
        fast = fastest(lambda: renderer.render_segment(segment), args.repeats)
        streamed = fastest(lambda: render_pair_clip(renderer, first, second), args.repeats)
        frames0, frames1 = renderer.render_segment(first), renderer.render_segment(second)
        encode = fastest(lambda: encode_pair(frames0, frames1), args.repeats)
        kib = len(encode_pair(frames0, frames1)) / 1024
        serial = fastest(
            lambda: encode_pair(renderer.render_segment(first), renderer.render_segment(second)), args.repeats
        )
        gif = fastest(lambda: encode_frames(list(np.concatenate([frames0, frames1], 2)), fmt="gif"), 1)
    with SegmentRenderer(task, SIZE, SIZE, camera=camera, threads=1) as renderer:
        one = fastest(lambda: renderer.render_segment(segment), args.repeats)
    pair = f"{n}+{n} pair"
    rows += [
        per_frame(
            fast,
            args.frames,
            f"ours, fast path, {args.threads} render threads, {SIZE}x{SIZE} {task} {camera}",
        ),
        per_frame(one, args.frames, "ours, fast path, 1 render thread"),
        seconds(encode, f"encode one {pair} ({2 * SIZE + 4}x{SIZE} H.264), frames ready", f", {kib:.0f} KiB"),
        seconds(serial, f"{pair}: render_segment x2, then encode_pair"),
        seconds(streamed, f"{pair}: render_pair_clip (streamed into ffmpeg)"),
        seconds(gif, f"{pair}: GIF fallback encode, frames ready"),
    ]
    return rows, args.frames / fast.wall


def slow_path_rows(args: Args, rollout: Segment) -> list[Row]:
    """Rows for gymnasium's path, and ours with full quality or with Mesa's threads, in this process."""
    task, camera = args.task, camera_of(args)
    slow = window(rollout, 0, args.slow_frames)
    with SegmentRenderer(task, SIZE, SIZE, camera=camera, threads=1) as renderer:
        mesa_threads = fastest(lambda: renderer.render_segment(window(rollout, 0, args.frames)), args.repeats)
    with SegmentRenderer(task, SIZE, SIZE, camera=camera, quality=True, threads=1) as renderer:
        quality = fastest(lambda: renderer.render_segment(slow), args.repeats)
    reference = gymnasium_render(task, camera, args.slow_frames, args.repeats)
    mesa = f"Mesa's {os.environ['LP_NUM_THREADS']} llvmpipe threads"
    rows = [
        per_frame(mesa_threads, args.frames, f"ours, fast path, 1 render thread, {mesa}"),
        per_frame(
            quality, args.slow_frames, f"ours, quality=True (shadows, reflections, skybox, MSAA), {mesa}"
        ),
    ]
    if reference is not None:
        path = "gym.make, rgb_array" if task.startswith("gym:") else "MT1, rgb_array"
        rows.append(per_frame(reference, args.slow_frames, f"gymnasium env.render() ({path}), {mesa}"))
    return rows


def slow_paths_in_child(args: Args) -> list[Row]:
    """`slow_path_rows` in a fresh process with Mesa's default threads, as gymnasium users get them.

    Mesa reads LP_NUM_THREADS once per process, and rune sets it to 0 for its own render threads.
    """
    env = {"LP_NUM_THREADS": str(os.cpu_count() or 1), **LAUNCH_ENV}
    command = [
        sys.executable,
        __file__,
        "--slow-paths-only",
        "--frames",
        str(args.frames),
        "--task",
        args.task,
    ]
    command += ["--camera", camera_of(args)]
    command += ["--slow-frames", str(args.slow_frames), "--repeats", str(args.repeats)]
    result = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    return [(name, wall, cpu) for name, wall, cpu in json.loads(result.stdout.splitlines()[-1])]


def print_table(rows: list[Row]) -> None:
    """The rows, aligned, under a header."""
    header: Row = ("measure", "wall", "CPU (all threads + ffmpeg)")
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(2)]
    for name, wall, cpu in [header, *rows]:
        print(f"{name:<{widths[0]}}  {wall:<{widths[1]}}  {cpu}")


def main(args: Args) -> None:
    """Measure and print the table."""
    rollout = stored_rollout(args.task, max(args.frames, 2 * args.pair_length))
    if args.slow_paths_only:
        print(json.dumps(slow_path_rows(args, rollout)))
        return
    load = os.getloadavg()[0]
    ours, fast_fps = bench_ours(args, rollout)
    slow = slow_paths_in_child(args)
    rows = [*ours, *slow]
    if slow[-1][0].startswith("gymnasium"):
        gym_fps = float(slow[-1][1].split()[0])
        rows.append(("fast path / gymnasium, frames/s", f"{fast_fps / gym_fps:.1f}x", ""))
    rows.append(("load average (1 min) before / after", f"{load:.1f} / {os.getloadavg()[0]:.1f}", ""))
    print_table(rows)


if __name__ == "__main__":
    main(tyro.cli(Args))
