"""Relabelling a replay buffer with the reward ensemble, and one session's query selection.

    .venv/bin/python bench/bench_relabel.py [--transitions 1000000] [--threads 2] [--rounds 5]

After every feedback session RUNE gives each stored transition r_ext = ensemble mean and
r_int = ensemble std (`RewardEnsemble.predict`); with 1M transitions, obs 39, act 4 and 3 members
of 256x3 that is 0.85 TFLOP. Rows: the arithmetic floor at the machine's measured large-matmul
rate and at the 238 GFLOP/s the project's machine notes give; `predict` at several chunk sizes (on
a slice of the buffer); the same maths as a Python loop over per-member `nn.Linear` stacks;
`predict` on the whole buffer; then one session's query selection (10x oversampling of 50 queries
of 50-step segments: 500 pairs, 50k steps through the ensemble).

Every measurement, the matmul ceiling included, runs once per round, round-robin, and the fastest
of its rounds is reported: on a shared machine, load from other processes then hits every row
alike instead of whichever happened to run at a bad moment.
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
"""Large float32 matmul rate given in /work/shared/reference/machine-notes.md (2 cores)."""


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
    rounds: int = 5
    """Runs of every measurement; the fastest is reported."""
    queries: int = 50
    """Queries per feedback session."""
    oversampling: int = 10
    """Candidate pairs per query."""
    segment_length: int = 50
    """Steps per segment."""


def best_of_rounds(measurements: dict[str, Callable[[], object]], rounds: int) -> dict[str, float]:
    """Seconds of the fastest of `rounds` calls of each measurement, run round-robin after a warm-up."""
    best = {}
    for name, fn in measurements.items():
        fn()
        best[name] = float("inf")
    for _ in range(rounds):
        for name, fn in measurements.items():
            start = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def gflop_per_transition(args: Args, hidden: int = 256) -> float:
    """FLOPs of one transition through every member (multiply-adds count 2), in GFLOP."""
    in_dim = args.obs_dim + args.act_dim
    return 2 * args.members * (in_dim * hidden + 2 * hidden * hidden + hidden) / 1e9


def per_member_loop(ensemble: RewardEnsemble) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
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
    def predict_mean(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        means = []
        for start in range(0, len(obs), PREDICT_CHUNK):
            chunk = slice(start, start + PREDICT_CHUNK)
            x = torch.cat([torch.from_numpy(obs[chunk]), torch.from_numpy(act[chunk])], -1)
            rewards = torch.stack([member(x).squeeze(-1) for member in members])
            means.append(rewards.mean(0))
        return torch.cat(means).numpy()

    return predict_mean


def selection_measurements(
    args: Args, ensemble: RewardEnsemble, obs: np.ndarray, act: np.ndarray
) -> dict[str, Callable[[], object]]:
    """One session's candidate sampling, the ensemble's preferences, and the whole selection."""
    rng = np.random.default_rng(0)
    starts = np.arange(len(obs) - args.segment_length, dtype=np.int64)
    n_pairs = args.queries * args.oversampling
    selector = make_selector("disagreement")

    def sample() -> CandidatePairs:
        return sample_candidates(obs, act, starts, args.segment_length, n_pairs, rng)

    pool = sample()
    return {
        "sample and gather candidates": sample,
        "ensemble preferences": lambda: ensemble.preference_probs(pool.obs0, pool.act0, pool.obs1, pool.act1),
        "whole selection": lambda: selector.select(sample(), args.queries, ensemble, rng),
    }


def row(name: str, seconds: float, gflop: float, gflops: float) -> str:
    """A table row: time, achieved rate, and the ratios to the floor at the measured and nominal rates."""
    rate = gflop / seconds
    return f"| {name} | {seconds:.3f} | {rate:.0f} | {gflops / rate:.2f}x | {NOMINAL_GFLOPS / rate:.2f}x |"


def main(args: Args) -> None:
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((args.transitions, args.obs_dim), dtype=np.float32)
    act = rng.uniform(-1, 1, (args.transitions, args.act_dim)).astype(np.float32)
    ensemble = RewardEnsemble(args.obs_dim, args.act_dim, n_members=args.members)
    head = obs[: args.sweep_transitions], act[: args.sweep_transitions]
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    sweep = {
        f"predict, chunk {c}": functools.partial(ensemble.predict, *head, chunk_size=c) for c in args.chunks
    }
    loop = per_member_loop(ensemble)
    selection = selection_measurements(args, ensemble, obs, act)
    measurements: dict[str, Callable[[], object]] = {
        "matmul": lambda: a @ b,
        **sweep,
        "per-member nn.Linear loop": lambda: loop(*head),
        "predict, whole buffer": lambda: ensemble.predict(obs, act),
        **selection,
    }
    seconds = best_of_rounds(measurements, args.rounds)

    gflops = 2 * 2048**3 / seconds["matmul"] / 1e9
    per_step = gflop_per_transition(args)
    full, part = per_step * args.transitions, per_step * args.sweep_transitions
    print(f"torch {torch.__version__}, {args.threads} threads, best of {args.rounds} rounds")
    print(
        f"large matmul: {gflops:.0f} GFLOP/s measured; relabel {args.transitions:,}: {full / 1e3:.3f} TFLOP\n"
    )
    print("| what | seconds | GFLOP/s | vs floor at measured rate | vs floor at 238 GFLOP/s |")
    print("| --- | --- | --- | --- | --- |")
    print(row(f"floor, {args.transitions:,} transitions", full / gflops, full, gflops))
    for name in [*sweep, "per-member nn.Linear loop"]:
        print(row(f"{name}, {args.sweep_transitions:,}", seconds[name], part, gflops))
    name = f"predict, {args.transitions:,}, chunk {PREDICT_CHUNK} (default)"
    print(row(name, seconds["predict, whole buffer"], full, gflops))

    steps = 2 * args.queries * args.oversampling * args.segment_length
    print(f"\nquery selection: {args.queries * args.oversampling} candidate pairs, {steps:,} steps")
    print("| phase | seconds |\n| --- | --- |")
    print(f"| floor: {steps:,} steps at {gflops:.0f} GFLOP/s | {per_step * steps / gflops:.3f} |")
    for name in selection:
        print(f"| {name} | {seconds[name]:.3f} |")


if __name__ == "__main__":
    main(tyro.cli(Args))
