"""A Stable-Baselines3 learner learning a task from a reward fitted to a run's labels, beside the same
learner on the task's own reward (issue 27's benchmark: the learned reward used outside rune).

    .venv/bin/rune export runs/door-close-v3-rune-s0 --out door-close.parquet
    .venv/bin/python bench/sb3_learned_reward.py --labels door-close.parquet --seeds 0 1 2 \\
      [--algo sb3-sac] [--steps 100000] [--task door-close-v3] \\
      [--out experiments/sb3-learned-reward] [--task-runs experiments/learners/screen/sb3-sac]

For each seed, `rune fit-reward`'s defaults (3 members, 10% of the pairs held out) fit a reward to
the labels with that seed (OUT/rewards/sSEED.safetensors), and two arms train `--algo` (SB3's SAC at
its defaults, or sb3-contrib's CrossQ: bench/learner_peers.py's `ALGOS`) for `--steps` on the
project's `MetaWorldEnv` in the paper's protocol (the gymnasium adapter of bench/learner_peers.py,
one torch thread): `learned` through `rune.wrappers.LearnedReward` on that reward, `task` on the
environment's reward. Every 2.5k steps each evaluates 10 deterministic episodes by the task's
success and return on a second environment seeded as `rune train`'s evaluation environment is
(seed + 10000), into OUT/ALGO/ARM/TASK/sSEED/metrics.csv in the format `rune experiment` writes.
`--task-runs DIR` reads the `task` arm from DIR/TASK/sSEED instead of training it: the learner
study's peer runs of the same algorithm (bench/learner_peers.py) are that arm, run the same way.
The summary gives each arm's final success rate and return in the results protocol (the mean of
the last 3 evaluations), mean ± std over its seeds. A run that did not finish starts again.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch
from learner_peers import ALGOS, TaskGym, finished, learn_and_evaluate, make_model

from rune.config import task_folder
from rune.experiment import FinalResult, read_metrics
from rune.families import open_task
from rune.offline import FitRewardConfig, fit_reward_main, read_reward
from rune.wrappers import LearnedReward

EVAL_EVERY = 2500
"""Env steps between evaluations (the learner study's)."""
EPISODE_STEPS = 500
"""MetaWorld's episode length in the paper's protocol."""

ARMS = ("learned", "task")
"""`learned`: SB3 on the fitted reward; `task`: SB3 on the environment's own reward."""


def fitted_reward(labels: Path, task: str, seed: int, out: Path) -> Path:
    """The reward fitted to `labels` with `seed`, fitted now unless an earlier call left it."""
    path = out / "rewards" / f"s{seed}.safetensors"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        if fit_reward_main(FitRewardConfig(labels, out=path, seed=seed)) != 0:
            raise SystemExit(1)
    fitted = read_reward(path)[1]
    if fitted.task != task:
        raise SystemExit(f"{labels} holds labels of {fitted.task}, not {task}: pass --task {fitted.task}")
    return path


def run(algo: str, arm: str, task: str, seed: int, steps: int, out: Path, reward: Path) -> None:
    """One arm and seed, evaluated every `EVAL_EVERY` steps into its metrics.csv."""
    run_dir = out / algo / arm / task_folder(task) / f"s{seed}"
    if finished(run_dir, steps):
        print(f"{run_dir}: finished")
        return
    env: Any = TaskGym(task, seed, EPISODE_STEPS)
    if arm == "learned":
        env = LearnedReward(env, reward)
    eval_env = open_task(task, seed + 10_000, EPISODE_STEPS)
    learn_and_evaluate(make_model(algo, env, seed), eval_env, steps, EVAL_EVERY, run_dir)


def mean_std(values: list[float], digits: int) -> str:
    """`mean ± sample std` (the value alone for one seed, `-` for none)."""
    if len(values) < 2:
        return f"{values[0]:.{digits}f}" if values else "-"
    return f"{np.mean(values):.{digits}f} ± {np.std(values, ddof=1):.{digits}f}"


def summary(out: Path, task: str, seeds: list[int], task_runs: Path) -> str:
    """Each arm's final success rate and return, mean ± std over its finished seeds."""
    lines = [
        "| arm | seeds | final success | final return | final success per seed |",
        "| --- | ---: | ---: | ---: | --- |",
    ]
    for arm in ARMS:
        folder = task_runs / task_folder(task) if arm == "task" else out / arm / task_folder(task)
        paths = [folder / f"s{seed}" / "metrics.csv" for seed in seeds]
        done = [r for p in paths if p.exists() and (r := FinalResult.of(read_metrics(p))) is not None]
        success = [r.success for r in done]
        lines.append(
            f"| {arm} | {len(done)} | {mean_std(success, 2)} | {mean_std([r.ret for r in done], 0)} | "
            f"{', '.join(f'{v:.2f}' for v in success)} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--labels", type=Path, required=True, help="a dataset written by rune export")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--task", default="door-close-v3")
    parser.add_argument("--algo", choices=ALGOS, default="sb3-sac")
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS))
    parser.add_argument("--out", type=Path, default=Path("experiments/sb3-learned-reward"))
    parser.add_argument(
        "--task-runs", type=Path, help="read the task arm from here (bench/learner_peers.py's runs)"
    )
    args = parser.parse_args()
    arms = [arm for arm in args.arms if not (arm == "task" and args.task_runs)]
    torch.set_num_threads(1)
    for seed in args.seeds:
        reward = fitted_reward(args.labels, args.task, seed, args.out)
        for arm in arms:
            run(args.algo, arm, args.task, seed, args.steps, args.out, reward)
    runs = args.out / args.algo
    print(summary(runs, args.task, args.seeds, args.task_runs or runs / "task"))


if __name__ == "__main__":
    main()
