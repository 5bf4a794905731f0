"""Relabelling a replay buffer with the reward ensemble, and one session's query selection.

    .venv/bin/python bench/bench_relabel.py [--transitions 1000000] [--threads 2]

After every feedback session RUNE gives each stored transition r_ext = ensemble mean and
r_int = ensemble std (`RewardEnsemble.predict`); with 1M transitions, obs 39, act 4 and 3 members
of 256x3 that is 0.85 TFLOP. Rows: the arithmetic floor at the machine's measured large-matmul
rate (and at the 238 GFLOP/s the project notes give for its machines), `predict` at several chunk
sizes (on a slice, best of `--repeats`), `predict` on the whole buffer, the same maths as a Python
loop over per-member `nn.Linear` stacks, and the query selection of one session (10x oversampling
of 50 queries of 50-step segments: 500 pairs, 50k steps through the ensemble). Times are the best
of the repeats: on a shared machine the minimum is the least noisy estimate.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable

import numpy as np
import torch
import tyro
from torch import nn

from rune.reward_model import PREDICT_CHUNK, RewardEnsemble
from rune.selectors import CandidatePairs, make_selector, sample_candidates

NOMINAL_GFLOPS = 238.0
"""Large float32 matmul rate in /work/shared/reference/machine-notes.md (2 cores)."""


@dataclasses.dataclass(frozen=True)
class Args:
    """Benchmark sizes."""

    transitions: int = 1_000_000
    """Replay buffer size to relabel."""
    obs_dim: int = 39
    """Observation size (MetaWorld)."""
    act_dim: int = 4
    """Action size (MetaWorld)."""
    members: int = 3
    """Ensemble members."""
    threads: int = 2
    """torch CPU threads."""
    chunks: tuple[int, ...] = (1024, 2048, 4096, 8192, 16384, 65536)
    """`predict` chunk sizes to compare."""
    sweep_transitions: int = 200_000
    """Transitions per run of the chunk-size sweep."""
    repeats: int = 3
    """Runs per measurement; the best is reported."""
    queries: int = 50
    """Queries per feedback session."""
    oversampling: int = 10
    """Candidate pairs per query."""
    segment_length: int = 50
    """Steps per segment."""


def best_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Fastest of `repeats` timed calls, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def matmul_gflops(repeats: int) -> float:
    """Measured float32 GFLOP/s of a 2048^3 matmul: the machine's practical ceiling right now."""
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    return 2 * 2048**3 / best_seconds(lambda: a @ b, 5 * repeats) / 1e9


def tflop_per_transition_pass(args: Args, hidden: int = 256) -> float:
    """FLOPs of one transition through every member, in TFLOP."""
    in_dim = args.obs_dim + args.act_dim
    return 2 * args.members * (in_dim * hidden + 2 * hidden * hidden + hidden) / 1e12


def per_member_loop(ensemble: RewardEnsemble) -> Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, ...]]:
    """The same ensemble as a Python loop over plain nn.Linear stacks: what batching replaces."""
    members = []
    for m in range(ensemble.n_members):
        layers: list[nn.Module] = []
        for w, b in zip(ensemble.net.weights, ensemble.net.biases, strict=True):
            linear = nn.Linear(w.shape[1], w.shape[2])
            linear.weight.data.copy_(w.data[m].T)
            linear.bias.data.copy_(b.data[m, 0])
            layers += [linear, nn.LeakyReLU()]
        members.append(nn.Sequential(*layers[:-1], nn.Tanh()))

    @torch.inference_mode()
    def predict(obs: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, ...]:
        outs = []
        for start in range(0, len(obs), PREDICT_CHUNK):
            x = torch.cat([torch.from_numpy(obs[start : start + PREDICT_CHUNK]),
                           torch.from_numpy(act[start : start + PREDICT_CHUNK])], -1)  # fmt: skip
            rewards = torch.stack([member(x).squeeze(-1) for member in members])
            outs.append(torch.std_mean(rewards, dim=0, correction=0)[1])
        return (torch.cat(outs).numpy(),)

    return predict


def selection_seconds(
    args: Args, ensemble: RewardEnsemble, obs: np.ndarray, act: np.ndarray
) -> dict[str, float]:
    """One session's candidate sampling and disagreement selection: each phase, and the whole."""
    rng = np.random.default_rng(0)
    starts = np.arange(len(obs) - args.segment_length, dtype=np.int64)
    n_pairs = args.queries * args.oversampling
    selector = make_selector("disagreement")

    def sample() -> CandidatePairs:
        return sample_candidates(obs, act, starts, args.segment_length, n_pairs, rng)

    def score(pool: CandidatePairs) -> np.ndarray:
        return ensemble.preference_probs(pool.obs0, pool.act0, pool.obs1, pool.act1)

    pool = sample()
    return {
        "sample and gather candidates": best_seconds(sample, args.repeats),
        "ensemble preferences": best_seconds(lambda: score(pool), args.repeats),
        "whole selection": best_seconds(
            lambda: selector.select(sample(), args.queries, ensemble, rng), args.repeats
        ),
    }


def row(name: str, seconds: float, tflop: float, gflops: float) -> str:
    """A table row: time, achieved rate, and the ratios to the floor at the measured and nominal rates."""
    rate = tflop * 1e3 / seconds
    return f"| {name} | {seconds:.3f} | {rate:.0f} | {gflops / rate:.2f}x | {NOMINAL_GFLOPS / rate:.2f}x |"


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((args.transitions, args.obs_dim), dtype=np.float32)
    act = rng.uniform(-1, 1, (args.transitions, args.act_dim)).astype(np.float32)
    ensemble = RewardEnsemble(args.obs_dim, args.act_dim, n_members=args.members)
    gflops = matmul_gflops(args.repeats)
    per_step = tflop_per_transition_pass(args)
    full, sweep = per_step * args.transitions, per_step * args.sweep_transitions
    head = obs[: args.sweep_transitions], act[: args.sweep_transitions]

    print(f"torch {torch.__version__}, {args.threads} threads; large matmul {gflops:.0f} GFLOP/s measured")
    print(f"relabel {args.transitions:,} transitions: {full:.3f} TFLOP\n")
    print("| what | seconds | GFLOP/s | vs floor at measured rate | vs floor at 238 GFLOP/s |")
    print("| --- | --- | --- | --- | --- |")
    print(row(f"floor, {args.transitions:,} at {gflops:.0f} GFLOP/s", full * 1e3 / gflops, full, gflops))
    for chunk in args.chunks:
        seconds = best_seconds(functools.partial(ensemble.predict, *head, chunk_size=chunk), args.repeats)
        print(row(f"predict, {args.sweep_transitions:,}, chunk {chunk}", seconds, sweep, gflops))
    loop = per_member_loop(ensemble)
    seconds = best_seconds(lambda: loop(*head), args.repeats)
    print(row(f"per-member nn.Linear loop, {args.sweep_transitions:,}", seconds, sweep, gflops))
    seconds = best_seconds(lambda: ensemble.predict(obs, act), max(1, args.repeats - 1))
    print(row(f"predict, {args.transitions:,}, chunk {PREDICT_CHUNK} (default)", seconds, full, gflops))

    steps = 2 * args.queries * args.oversampling * args.segment_length
    times = selection_seconds(args, ensemble, obs, act)
    print(f"\nquery selection: {args.queries * args.oversampling} candidate pairs, {steps:,} steps")
    print("| phase | seconds |\n| --- | --- |")
    print(f"| floor: {steps:,} steps at {gflops:.0f} GFLOP/s | {per_step * steps * 1e3 / gflops:.3f} |")
    for phase, value in times.items():
        print(f"| {phase} | {value:.3f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
