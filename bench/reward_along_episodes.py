"""Each run's learned reward along each run's own policy: does a run's reward rank the episodes its
policy plays against the episodes another run's policy plays as the task's reward does?

Every policy plays the same placements (the first run's evaluation environment, reseeded for each
policy), deterministically as rune's evaluations do; each episode's true return, its success and
each run's learned reward summed over the episode are printed as a markdown table.

    python bench/reward_along_episodes.py RUN_DIR RUN_DIR [...] --episodes 3
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import numpy as np

from rune.families import open_task
from rune.offline import ensemble_of_run
from rune.policy import policy_of_run
from rune.render.play import EVAL_SEED_OFFSET
from rune.tasks import Task
from rune.trained import read_trained_run


def play_episode(
    policy: Callable[[np.ndarray], np.ndarray], env: Task
) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """One episode of `policy` until the environment ends it: its observations and actions, each
    (T, dim) float32, its true return and whether it succeeded."""
    obs, true_return, success, done = env.reset(), 0.0, False, False
    observations, actions = [], []
    while not done:
        action = policy(obs)
        observations.append(obs)
        actions.append(action)
        step = env.step(action)
        obs, true_return, success = step.obs, true_return + step.reward, success or step.success
        done = step.terminated or step.truncated
    return np.asarray(observations, np.float32), np.asarray(actions, np.float32), true_return, success


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="run directories of one task")
    parser.add_argument("--episodes", type=int, default=3)
    args = parser.parse_args()
    runs = [read_trained_run(run_dir) for run_dir in args.runs]
    rewards = [ensemble_of_run(run, run_dir) for run, run_dir in zip(runs, args.runs, strict=True)]
    first = runs[0].config
    seed = first.seed + EVAL_SEED_OFFSET
    names = [run_dir.name for run_dir in args.runs]
    print(f"Placements: {first.task}'s evaluation environment of seed {first.seed} ({first.goals} goals).\n")
    columns = " | ".join(f"reward of {n}" for n in names)
    print(f"| policy | episode | true return | success | {columns} |")
    print("| --- | ---: | ---: | --- | " + " | ".join("---:" for _ in names) + " |")
    for name, run in zip(names, runs, strict=True):
        policy = policy_of_run(run)
        with open_task(first.task, seed, first.max_episode_steps, first.goals) as env:
            for episode in range(args.episodes):
                o, a, true_return, success = play_episode(policy, env)
                sums = [float(np.sum(reward.predict(o, a)[0])) for reward in rewards]
                cells = " | ".join(f"{s:.1f}" for s in sums)
                print(f"| {name} | {episode} | {true_return:.0f} | {'yes' if success else 'no'} | {cells} |")


if __name__ == "__main__":
    main()
