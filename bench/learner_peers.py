"""Peers of the learner study: Stable-Baselines3's SAC and sb3-contrib's CrossQ on door-close-v3.

    .venv/bin/python bench/learner_peers.py --algo sb3-sac|sb3-crossq|sb3-crossq-256 --seeds 0 1 2 \\
      [--steps 30000] [--task door-close-v3] [--max-episode-steps 500] [--eval-every 2500] \\
      [--out experiments/learners/screen]

Each runs at its library's defaults (what a user would pick instead of ours; `sb3-crossq-256` at
our `crossq` arm's sizes instead) on the project's own task (`rune.families.open_task`: for
MetaWorld the paper's protocol, a fresh goal placement every reset, goal hidden, 500-step episodes
ending in truncation; any other family's task too), wrapped as a gymnasium environment, with one
torch thread. Every `--eval-every` steps it evaluates 10 deterministic episodes on a second
environment seeded as `rune train`'s evaluation environment is (seed + 10000), and writes
`eval/success_rate` (for a task with a success flag), `eval/return` and `time/seconds` rows to
OUT/ALGO/TASK/s{SEED}/metrics.csv in the format `rune experiment` writes, so `bench/sac_profiles.py`
and `bench/families_summary.py` summarise both side by side. A run that did not finish starts again.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from rune import metrics
from rune.config import task_folder
from rune.families import open_task
from rune.tasks import Task

EVAL_EPISODES = 10


class TaskGym(gym.Env):  # type: ignore[type-arg]
    """The project's `Task` as a gymnasium environment: float32 observations, actions in [-1, 1]."""

    def __init__(self, task: str, seed: int, max_episode_steps: int) -> None:
        self.env = open_task(task, seed, max_episode_steps)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.env.obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.env.act_dim,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        return self.env.reset(), {}

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict]:
        step = self.env.step(action)
        return step.obs, step.reward, step.terminated, step.truncated, {"success": step.success}


def evaluate(model: Any, env: Task) -> tuple[float, float]:
    """Success rate and mean return of `EVAL_EPISODES` deterministic episodes."""
    successes, returns = [], []
    for _ in range(EVAL_EPISODES):
        obs, total, success, done = env.reset(), 0.0, False, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            step = env.step(action)
            obs, total, success = step.obs, total + step.reward, success or step.success
            done = step.terminated or step.truncated
        successes.append(success)
        returns.append(total)
    return float(np.mean(successes)), float(np.mean(returns))


ALGOS = ("sb3-sac", "sb3-crossq", "sb3-crossq-256")
"""`sb3-sac` and `sb3-crossq` at their libraries' defaults; `sb3-crossq-256` is sb3-contrib's CrossQ
with this project's `crossq` arm's sizes (256x3 actor and critics, where its default critic is
1024x2), the same algorithm at about the same cost per step as ours."""


def make_model(algo: str, env: gym.Env, seed: int) -> Any:  # type: ignore[type-arg]
    """SB3's model for `algo` (one of `ALGOS`) on `env`, its logger writing nowhere (SB3's own
    makes a folder in the temporary directory at every `learn`)."""
    from stable_baselines3.common.logger import Logger

    if algo == "sb3-sac":
        from stable_baselines3 import SAC

        model = SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    else:
        from sb3_contrib import CrossQ

        sizes = {"net_arch": {"pi": [256] * 3, "qf": [256] * 3}} if algo == "sb3-crossq-256" else None
        model = CrossQ("MlpPolicy", env, policy_kwargs=sizes, seed=seed, device="cpu", verbose=0)
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def finished(run_dir: Path, steps: int) -> bool:
    """Whether the run in `run_dir` logged its evaluation at `steps`."""
    path = run_dir / "metrics.csv"
    return path.exists() and f"\n{steps},{metrics.EVAL_RETURN}," in path.read_text()


def learn_and_evaluate(model: Any, eval_env: Task, steps: int, eval_every: int, run_dir: Path) -> None:
    """Train `model` for `steps`, evaluating on `eval_env` every `eval_every` steps and at the end
    into `run_dir`/metrics.csv (started afresh)."""
    from stable_baselines3.common.callbacks import BaseCallback

    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "metrics.csv"
    path.write_text("step,name,value\n")
    start = time.perf_counter()

    class Evaluations(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every == 0 or self.num_timesteps == steps:
                success, mean_return = evaluate(self.model, eval_env)
                rows = {metrics.EVAL_SUCCESS: success} if eval_env.has_success else {}
                rows[metrics.EVAL_RETURN] = mean_return
                rows[metrics.SECONDS] = time.perf_counter() - start
                with path.open("a", newline="") as f:
                    csv.writer(f).writerows([self.num_timesteps, k, v] for k, v in rows.items())
                print(f"{run_dir} {self.num_timesteps}: return {mean_return:.1f}", flush=True)
            return True

    model.learn(total_timesteps=steps, callback=Evaluations())


def run(args: argparse.Namespace, seed: int) -> None:
    run_dir = args.out / args.algo / task_folder(args.task) / f"s{seed}"
    if finished(run_dir, args.steps):
        print(f"{run_dir}: finished")
        return
    model = make_model(args.algo, TaskGym(args.task, seed, args.max_episode_steps), seed)
    eval_env = open_task(args.task, seed + 10_000, args.max_episode_steps)
    learn_and_evaluate(model, eval_env, args.steps, args.eval_every, run_dir)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=ALGOS, required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--task", default="door-close-v3", help="a task of any family (`rune train --task`)")
    parser.add_argument("--max-episode-steps", type=int, default=500)
    parser.add_argument("--eval-every", type=int, default=2500)
    parser.add_argument("--out", type=Path, default=Path("experiments/learners/screen"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    for seed in args.seeds:
        run(args, seed)


if __name__ == "__main__":
    main()
