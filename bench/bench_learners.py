"""Cost per step of the learner study's arms, side by side in one run with the machine's ceiling.

    .venv/bin/python bench/bench_learners.py [--updates 60] [--loop-steps 3000] [--threads 1] \
      [--arms paper crossq ...] [--peers sb3-sac sb3-crossq sb3-crossq-256]

Rows per arm (experiments/learners/README.md): one gradient step's milliseconds (all of an
environment step's updates: two for `cpu-utd2`) on a fixed batch, and the milliseconds per step of
the real training loop (`run_training`, `--method task-reward` on door-close-v3, after its random
seed steps, evaluations left out), each beside the paper SAC's measured in the same process, with
the large-matmul GFLOP/s of the machine at the top. The loop rows are what the study's wall seconds
are computed from. The peers' rows (`bench/learner_peers.py`'s models: at their libraries'
defaults, and sb3-contrib's CrossQ at our `crossq` arm's sizes) are the milliseconds per step of
their own `learn` on the same environment after their first 1000 steps; they have no update
column.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import torch
from bench_sac import matmul_gflops
from learner_peers import ALGOS

from rune.config import TrainConfig
from rune.presets import apply_preset
from rune.runtime import retain_freed_memory
from rune.sac import SAC, Batch, SACConfig
from rune.train import run_training
from teachers import labeller_for

CROSSQ = apply_preset(TrainConfig(learner="crossq"))[0].sac

ARMS = {
    "paper": SACConfig(),
    "crossq": CROSSQ,
    "crossq-reference": dataclasses.replace(
        CROSSQ, actor_norm="batch-renorm", init_temperature=1.0, alpha_lr=1e-3
    ),
    "crossq-sb3": apply_preset(TrainConfig(learner="crossq-sb3"))[0].sac,
    "simba": SACConfig(critic="simba", obs_norm=True, hidden=128, n_hidden_layers=2, batch_size=256),
    "layernorm": SACConfig(critic="layernorm"),
    "cpu-utd2": SACConfig(profile="cpu", updates_per_step=2),
}
"""The study's arms, as their `--base.sac.*` options set them."""


def _batch(size: int) -> Batch:
    g = torch.Generator().manual_seed(0)
    return Batch(
        obs=torch.randn(size, 39, generator=g),
        act=torch.rand(size, 4, generator=g) * 2 - 1,
        next_obs=torch.randn(size, 39, generator=g),
        ext_reward=torch.randn(size, generator=g),
        int_reward=torch.rand(size, generator=g),
        not_done=torch.ones(size),
    )


def update_ms(config: SACConfig, updates: int) -> float:
    """Milliseconds of one environment step's gradient steps on a fixed batch (the fastest of 3 rounds)."""
    agent, batch = SAC(39, 4, config, torch.device("cpu"), seed=0), _batch(config.sizes.batch_size)
    for _ in range(10):
        agent.update(batch, beta=0.05)
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(updates):
            for _ in range(config.updates_per_step):
                agent.update(batch, beta=0.05)
        best = min(best, (time.perf_counter() - start) / updates)
    return best * 1e3


def loop_ms(config: SACConfig, steps: int, threads: int) -> float:
    """Milliseconds per step of a task-reward run after its seed steps, its one evaluation left out."""
    seed_steps = config.sizes.batch_size
    base = TrainConfig(
        method="task-reward", steps=seed_steps + steps, seed_steps=seed_steps, eval_every=10**9,
        eval_episodes=1, checkpoint_every=10**9, checkpoint_minutes=10**6, epic_samples=0, progress=False,
        threads=threads, sac=config,
    )  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        short = dataclasses.replace(base, steps=seed_steps + 1, run_dir=Path(tmp) / "short")
        start = time.perf_counter()
        run_training(short, labeller_for)  # set-up, seed steps and the final evaluation
        fixed = time.perf_counter() - start
        start = time.perf_counter()
        run_training(dataclasses.replace(base, run_dir=Path(tmp) / "long"), labeller_for)
        return (time.perf_counter() - start - fixed) / steps * 1e3


def peer_loop_ms(algo: str, steps: int, warmup: int = 1000) -> float:
    """Milliseconds per step of a peer's `learn` on door-close-v3 after its first `warmup` steps."""
    from learner_peers import TaskGym, make_model

    model = make_model(algo, TaskGym("door-close-v3", 0, 500), 0)
    model.learn(total_timesteps=warmup)
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return (time.perf_counter() - start) / steps * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=60)
    parser.add_argument("--loop-steps", type=int, default=3000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--arms", nargs="*", default=list(ARMS))
    parser.add_argument("--peers", nargs="*", default=[], choices=ALGOS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    retain_freed_memory()
    print(f"large float32 matmul: {matmul_gflops():.0f} GFLOP/s on {args.threads} thread(s)")
    print("| arm | update ms per env step | x paper | loop ms per step | x paper |")
    print("| --- | ---: | ---: | ---: | ---: |")
    paper_update = update_ms(ARMS["paper"], args.updates)
    paper_loop = loop_ms(ARMS["paper"], args.loop_steps, args.threads) if args.loop_steps else float("nan")
    for arm in args.arms:
        u = paper_update if arm == "paper" else update_ms(ARMS[arm], args.updates)
        if not args.loop_steps:
            loop = float("nan")
        else:
            loop = paper_loop if arm == "paper" else loop_ms(ARMS[arm], args.loop_steps, args.threads)
        row = f"| {arm} | {u:.2f} | {u / paper_update:.2f} | {loop:.2f} | {loop / paper_loop:.2f} |"
        print(row, flush=True)
    for peer in args.peers:
        loop = peer_loop_ms(peer, args.loop_steps)
        print(f"| {peer} | - | - | {loop:.2f} | {loop / paper_loop:.2f} |", flush=True)


if __name__ == "__main__":
    main()
