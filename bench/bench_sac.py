"""SAC speed at the paper's MetaWorld size, side by side with Stable-Baselines3 in one run.

    .venv/bin/python bench/bench_sac.py [--updates 200] [--loop-steps 1000] [--processes 3] [--bfloat16]

Rows: the arithmetic floor (FLOPs of one update at the measured large-matmul rate), one update of
ours and of SB3 on a fixed replay buffer, and env steps per second of a training loop with one
update per step on door-open-v3 (ours: `Collector` + `SAC`; SB3: `SAC.learn` on the same env).

The update is timed in several fresh processes, alternating ours and SB3's: on some machines a
process's speed depends on where its memory happens to be mapped (10-15% between processes here).
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from rune.buffer import BufferSpec, ReplayBuffer
from rune.collect import Collector
from rune.envs import MetaWorldEnv
from rune.runtime import retain_freed_memory
from rune.sac import SAC, SACConfig

OBS, ACT, BATCH, HIDDEN = 39, 4, 512, 256


def matmul_gflops() -> float:
    """Measured float32 GFLOP/s of a large matmul: the machine's practical ceiling."""
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    for _ in range(3):
        a @ b
    best = float("inf")
    for _ in range(5):  # the fastest round: the ceiling, not the machine's noise
        n, start = 10, time.perf_counter()
        for _ in range(n):
            a @ b
        best = min(best, (time.perf_counter() - start) / n)
    return 2 * 2048**3 / best / 1e9


def update_gflop(critic_weight_grads_in_actor_step: bool) -> float:
    """FLOPs of one SAC update: target (actor + 2 critics forward), critic fwd+bwd, actor fwd+bwd.

    The actor's step needs the critics' gradient with respect to the action only; a plain
    implementation also computes their weight gradients there (the issue's 2.6 GFLOP).
    """

    def mlp(inp: int, out: int) -> float:
        return 2 * BATCH * (inp * HIDDEN + 2 * HIDDEN * HIDDEN + HIDDEN * out)

    actor, critic = mlp(OBS, 2 * ACT), mlp(OBS + ACT, 1)
    target = actor + 2 * critic
    critic_step = 3 * 2 * critic  # forward + backward (inputs and weights)
    critic_backward_in_actor_step = (2 if critic_weight_grads_in_actor_step else 1) * 2 * critic
    actor_step = 3 * actor + 2 * critic + critic_backward_in_actor_step
    return (target + critic_step + actor_step) / 1e9


def filled_buffer(n: int) -> ReplayBuffer:
    rng = np.random.default_rng(0)
    buffer = ReplayBuffer(BufferSpec(n, OBS, ACT, 21))
    for t in range(n):
        obs = rng.normal(size=OBS).astype(np.float32)
        buffer.add(obs, rng.uniform(-1, 1, ACT), obs, rng.normal(), False, False, np.zeros(21), 0, t)
    return buffer


def ours_update_ms(updates: int, config: SACConfig | None = None) -> float:
    torch.set_num_threads(2)
    retain_freed_memory()  # as `rune train` does; SB3 gets it too, so the code is what differs
    agent = SAC(OBS, ACT, config or SACConfig(), torch.device("cpu"), seed=0)
    buffer, rng = filled_buffer(10_000), np.random.default_rng(0)
    for _ in range(10):
        agent.update(buffer.sample(BATCH, rng, agent.device), beta=0.05)
    start = time.perf_counter()
    for _ in range(updates):
        agent.update(buffer.sample(BATCH, rng, agent.device), beta=0.05)
    return (time.perf_counter() - start) / updates * 1e3


def ours_bf16_update_ms(updates: int) -> float:
    """`ours_update_ms` with `--sac.hidden-dtype bfloat16`."""
    return ours_update_ms(updates, SACConfig(hidden_dtype="bfloat16"))


def sb3_model(env: object) -> object:
    from stable_baselines3 import SAC as SB3SAC

    return SB3SAC(
        "MlpPolicy", env, batch_size=BATCH, learning_rate=3e-4, tau=0.005, gamma=0.99,
        ent_coef="auto_0.1", target_update_interval=2, learning_starts=0, train_freq=1, gradient_steps=1,
        policy_kwargs={"net_arch": [HIDDEN] * 3}, device="cpu", seed=0, verbose=0,
    )  # fmt: skip


def sb3_update_ms(updates: int) -> float:
    torch.set_num_threads(2)
    retain_freed_memory()
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers the Meta-World environments)

    env = gym.make("Meta-World/MT1", env_name="door-open-v3", seed=0)
    model = sb3_model(env)
    model.learn(total_timesteps=BATCH + 10)  # type: ignore[attr-defined]
    start = time.perf_counter()
    model.train(gradient_steps=updates, batch_size=BATCH)  # type: ignore[attr-defined]
    return (time.perf_counter() - start) / updates * 1e3


def ours_loop_steps_per_s(steps: int) -> float:
    env = MetaWorldEnv("door-open-v3", seed=0)
    buffer = ReplayBuffer(BufferSpec(steps + BATCH, env.obs_dim, env.act_dim, env.physics_dim))
    agent = SAC(env.obs_dim, env.act_dim, SACConfig(), torch.device("cpu"), seed=0)
    collector, rng = Collector(env, buffer, episode=0), np.random.default_rng(0)
    for _ in range(BATCH):
        collector.step(collector.act(None, rng))
    start = time.perf_counter()
    for _ in range(steps):
        collector.step(collector.act(agent, rng))
        agent.update(buffer.sample(BATCH, rng, agent.device))
    return steps / (time.perf_counter() - start)


def sb3_loop_steps_per_s(steps: int) -> float:
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers the Meta-World environments)

    env = gym.make("Meta-World/MT1", env_name="door-open-v3", seed=0)
    model = sb3_model(env)
    model.learn(total_timesteps=BATCH)  # type: ignore[attr-defined]
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)  # type: ignore[attr-defined]
    return steps / (time.perf_counter() - start)


def in_fresh_process(fn: Callable[[int], float], arg: int) -> float:
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(fn, (arg,))


def spread(values: list[float]) -> str:
    return f"{statistics.median(values):.1f} (runs {min(values):.1f}-{max(values):.1f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=200)
    parser.add_argument("--loop-steps", type=int, default=1000)
    parser.add_argument("--processes", type=int, default=3, help="fresh processes timing the update")
    parser.add_argument("--bfloat16", action="store_true", help="also time --sac.hidden-dtype bfloat16")
    args = parser.parse_args()
    torch.set_num_threads(2)
    gflops = matmul_gflops()
    ours, sb3, bf16 = [], [], []
    for _ in range(args.processes):
        ours.append(in_fresh_process(ours_update_ms, args.updates))
        sb3.append(in_fresh_process(sb3_update_ms, args.updates))
        if args.bfloat16:
            bf16.append(in_fresh_process(ours_bf16_update_ms, args.updates))
    retain_freed_memory()
    loop_ours, loop_sb3 = ours_loop_steps_per_s(args.loop_steps), sb3_loop_steps_per_s(args.loop_steps)
    needed, plain = update_gflop(False), update_gflop(True)
    print(f"large matmul: {gflops:.0f} GFLOP/s; one update: {needed:.2f} GFLOP ({plain:.2f} done plainly)")
    print("| measure | ours | SB3 | ratio |")
    print("| --- | --- | --- | --- |")
    for name, gflop in (("needed", needed), ("plain", plain)):
        floor_ms = gflop / gflops * 1e3
        ratio = statistics.median(ours) / floor_ms
        print(f"| arithmetic floor ({name}, {gflop:.2f} GFLOP), ms | {floor_ms:.1f} | | ours {ratio:.2f}x |")
    if bf16:
        ratio = statistics.median(bf16) / (plain / gflops * 1e3)
        print(f"| SAC update, bfloat16 hidden layers, ms | {spread(bf16)} | | {ratio:.2f}x the plain floor |")
    faster = statistics.median(sb3) / statistics.median(ours)
    print(f"| SAC update, ms, median of {args.processes} | {spread(ours)} | {spread(sb3)} | {faster:.2f}x |")
    print(f"| training loop, env steps/s | {loop_ours:.1f} | {loop_sb3:.1f} | {loop_ours / loop_sb3:.2f}x |")


if __name__ == "__main__":
    main()
