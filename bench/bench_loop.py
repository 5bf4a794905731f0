"""Where a training loop's time goes: the real `rune train` loop against the sum of its parts.

    .venv/bin/python bench/bench_loop.py [--steps 7500] [--profile paper] [--sizes 256,3,256]
        [--sb3-steps 1000]

Runs `run_training` in this process on door-close-v3, twice: `--method task-reward` (SAC on the
environment's reward, the loop Stable-Baselines3's `SAC.learn` also runs) and `--method rune` with
the oracle teacher on `rune serve`'s schedule (a feedback session and an evaluation of 10 episodes
every 2500 steps). Every part of a step is timed where it is called (the outermost timed call
counts, so the evaluation's env steps count as evaluation): the SAC update with its minibatch,
the env step, the actor's forward pass, the reward model's work (labelling new transitions,
training, relabelling the buffer, selecting queries), the scripted teacher, the pre-training
reward, evaluations and checkpoints. What is left of the loop's wall time is the loop's own
overhead. SB3's loop on the same task and sizes runs in the same process for reference.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

from rune import train
from rune.buffer import ReplayBuffer
from rune.config import TeacherConfig, TrainConfig
from rune.envs import MetaWorldEnv
from rune.feedback import FeedbackLoop
from rune.intrinsic import StateEntropyReward
from rune.runtime import retain_freed_memory
from rune.sac import SAC, SACConfig, SACSizes
from teachers import labeller_for

EVALUATION = "evaluation (10 episodes every 2500 steps)"
PARTS: dict[str, list[tuple[type, str]]] = {
    "SAC update (with its minibatch)": [(SAC, "update"), (ReplayBuffer, "sample")],
    "env step": [(MetaWorldEnv, "step")],
    "actor forward": [(SAC, "act")],
    "reward model: label new transitions": [(FeedbackLoop, "label_new")],
    "reward model: train": [(FeedbackLoop, "train_reward")],
    "reward model: relabel the buffer": [(FeedbackLoop, "relabel")],
    "query selection": [(FeedbackLoop, "ask")],
    "scripted teacher": [(FeedbackLoop, "wait")],
    "pre-training reward (k-NN state entropy)": [(StateEntropyReward, "__call__")],
    EVALUATION: [(train.RunLoop, "evaluate")],
    "checkpoints": [(train.RunLoop, "save_checkpoint")],
}
"""Each part of a loop step and the calls that make it up."""


class Timers:
    """Seconds per part, counting only the outermost timed call."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = collections.defaultdict(float)
        self.depth = 0
        self.counting = False
        """Whether the loop is running: calls before it (set-up, the first checkpoint) do not count."""

    @contextmanager
    def part(self, name: str) -> Iterator[None]:
        if not self.counting:
            yield
            return
        self.depth += 1
        start = time.perf_counter()
        try:
            yield
        finally:
            self.depth -= 1
            if self.depth == 0:
                self.seconds[name] += time.perf_counter() - start


def instrument(timers: Timers) -> Callable[[], None]:
    """Wrap every part's calls; returns the function that undoes it."""
    originals: list[tuple[type, str, Any]] = []
    for name, calls in PARTS.items():
        for owner, attribute in calls:
            original = getattr(owner, attribute)
            originals.append((owner, attribute, original))

            def timed(*args: Any, _original: Any = original, _name: str = name, **kwargs: Any) -> Any:
                with timers.part(_name):
                    return _original(*args, **kwargs)

            setattr(owner, attribute, functools.wraps(original)(timed))

    def undo() -> None:
        for owner, attribute, original in originals:
            setattr(owner, attribute, original)

    return undo


def timed_run(config: TrainConfig) -> tuple[float, dict[str, float]]:
    """Train `config` in this process; the loop's wall seconds and each part's."""
    timers, loop = Timers(), {"seconds": 0.0}
    run = train.RunLoop.run

    def timed_loop(self: train.RunLoop[Any], progress_bar: bool) -> None:
        timers.counting, start = True, time.perf_counter()
        run(self, progress_bar)
        loop["seconds"], timers.counting = time.perf_counter() - start, False

    undo = instrument(timers)
    train.RunLoop.run = timed_loop  # type: ignore[method-assign]
    try:
        train.run_training(config, labeller_for)
    finally:
        train.RunLoop.run = run  # type: ignore[method-assign]
        undo()
    return loop["seconds"], dict(timers.seconds)


def sb3_steps_per_s(steps: int, sizes: SACSizes) -> float:
    """Env steps per second of Stable-Baselines3's `SAC.learn` on door-close-v3, one update per step."""
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers the Meta-World environments)
    from stable_baselines3 import SAC as SB3SAC

    env = gym.make("Meta-World/MT1", env_name="door-close-v3", seed=0)
    model = SB3SAC(
        "MlpPolicy", env, batch_size=sizes.batch_size, learning_rate=3e-4, tau=0.005, gamma=0.99,
        ent_coef="auto_0.1", target_update_interval=2, learning_starts=0, train_freq=1, gradient_steps=1,
        policy_kwargs={"net_arch": [sizes.hidden] * sizes.n_hidden_layers}, device="cpu", seed=0, verbose=0,
    )  # fmt: skip
    model.learn(total_timesteps=sizes.batch_size)
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def report(title: str, steps: int, wall: float, parts: dict[str, float]) -> None:
    total = sum(parts.values())
    print(f"\n{title}: {steps} env steps in {wall:.1f} s, {wall / steps * 1e3:.2f} ms per step")
    print("| part | ms per step | share of the loop |")
    print("| --- | ---: | ---: |")
    for name in PARTS:
        if parts.get(name):
            print(f"| {name} | {parts[name] / steps * 1e3:.2f} | {parts[name] / wall:.1%} |")
    print(f"| sum of the parts | {total / steps * 1e3:.2f} | {total / wall:.1%} |")
    overhead = wall - total
    print(
        f"| the loop's own overhead (wall - parts) | {overhead / steps * 1e3:.2f} | {overhead / wall:.1%} |"
    )
    print(f"| **loop / parts** | **{wall / total:.3f}x** | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=7500, help="env steps of each run")
    parser.add_argument("--profile", default="paper", help="--sac.profile of both runs")
    parser.add_argument("--sb3-steps", type=int, default=1000, help="env steps of SB3's loop (0: skip it)")
    parser.add_argument("--sizes", default="", help="HIDDEN,LAYERS,BATCH instead of the profile's")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    retain_freed_memory()
    hidden, layers, batch = (int(n) for n in args.sizes.split(",")) if args.sizes else (0, 0, 0)
    sac = SACConfig(profile=args.profile, hidden=hidden, n_hidden_layers=layers, batch_size=batch)
    sizes = sac.sizes
    base = TrainConfig(
        task="door-close-v3", steps=args.steps, seed_steps=1000, unsup_steps=1500, session_interval=2500,
        session_size=50, feedback=500, eval_every=2500, eval_episodes=10, checkpoint_every=2500,
        teacher=TeacherConfig("oracle"), progress=False, threads=args.threads, sac=sac,
    )  # fmt: skip
    print(
        f"door-close-v3, --sac.profile {args.profile} ({sizes.hidden}x{sizes.n_hidden_layers}, batch "
        f"{sizes.batch_size}), {args.threads} torch threads"
    )
    ours = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for method in ("task-reward", "rune"):
            config = dataclasses.replace(base, method=method, run_dir=Path(tmp) / method)
            wall, parts = timed_run(config)
            report(f"rune train --method {method}", args.steps, wall, parts)
            if method == "task-reward":  # SB3's loop evaluates nothing: compare without evaluations
                ours = args.steps / (wall - parts.get(EVALUATION, 0.0))
    if args.sb3_steps:
        theirs = sb3_steps_per_s(args.sb3_steps, sizes)
        print(
            f"\ntask-reward loop without its evaluations: ours {ours:.1f} env steps/s, "
            f"SB3 {theirs:.1f} env steps/s: {ours / theirs:.2f}x"
        )


if __name__ == "__main__":
    main()
