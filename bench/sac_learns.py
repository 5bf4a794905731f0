"""Does our SAC learn from the true reward? gymnasium's Pendulum-v1, return against env steps.

    .venv/bin/python bench/sac_learns.py [--steps 8000] [--batch-size 128]

Pendulum's return lies in about [-1700, 0]; a policy that swings up and balances scores above
about -200. The agent is `rune.sac.SAC` with the paper's hyperparameters except the batch size
(smaller to fit the machine); the loop is one gradient step per env step after 1000 random steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import gymnasium as gym
import numpy as np
import torch

from rune.buffer import BufferSpec, ReplayBuffer
from rune.sac import SAC, SACConfig


def evaluate(agent: SAC, episodes: int, seed: int) -> float:
    env = gym.make("Pendulum-v1")
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, total = False, 0.0
        while not done:
            action = agent.act(torch.as_tensor(obs, dtype=torch.float32), deterministic=True).numpy()
            obs, reward, terminated, truncated, _ = env.step(2.0 * action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--eval-every", type=int, default=2000)
    args = parser.parse_args()
    torch.set_num_threads(2)
    env = gym.make("Pendulum-v1")
    config = dataclasses.replace(SACConfig(), batch_size=args.batch_size)
    agent = SAC(3, 1, config, torch.device("cpu"), seed=0)
    buffer = ReplayBuffer(BufferSpec(args.steps, 3, 1, physics_dim=1))
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    start = time.perf_counter()
    print("| env steps | eval return (5 episodes) | wall s |")
    print("| --- | --- | --- |")
    for step in range(1, args.steps + 1):
        if step <= 1000:
            action = rng.uniform(-1, 1, 1).astype(np.float32)
        else:
            action = agent.act(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        next_obs, reward, terminated, truncated, _ = env.step(2.0 * action)
        buffer.add(obs, action, next_obs, float(reward), terminated, truncated, np.zeros(1), 0, step)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
        if step > 1000:
            agent.update(buffer.sample(config.batch_size, rng, agent.device, task_reward=True))
        if step % args.eval_every == 0:
            print(
                f"| {step} | {evaluate(agent, 5, seed=100):.0f} | {time.perf_counter() - start:.0f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
