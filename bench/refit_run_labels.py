"""Refit each run's own labels offline, with and without the action as an input, and ask which
reward ranks a common set of episodes as the task's reward does.

The probe episodes are played by the final policies of the `--probe` runs (by default the runs
themselves), deterministically, on one set of placements (the first probe run's evaluation
environment), so they span what those runs learned: solved and stopped short. Each reward is
scored by the rank correlation of its episode sums with the episodes' true returns (Spearman) and
by the share of (solved, unsolved) episode pairs it sums the solved one higher in. The run's own
final reward was trained warm as its labels arrived; each refit starts cold on all of them, `fit-
reward`'s way (up to `--epochs`, stopping at 97% training accuracy), once per `--fits` seed.

    python bench/refit_run_labels.py RUN_DIR [...] --probe RUN_DIR [...] --episodes 3 --fits 3
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from reward_along_episodes import play_episode  # bench/ is on the path of a bench script

from rune.dataset import PreferenceDataset, export_dataset, load_dataset
from rune.families import open_task
from rune.offline import ensemble_of_run
from rune.policy import policy_of_run
from rune.render.play import EVAL_SEED_OFFSET
from rune.reward_model import RewardEnsemble
from rune.trained import read_trained_run

Reward = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""Per-step rewards of an episode's (T, obs_dim) observations and (T, act_dim) actions."""


@dataclass(frozen=True)
class Episode:
    obs: np.ndarray
    act: np.ndarray
    true_return: float
    success: bool


def probe_episodes(run_dirs: list[Path], episodes: int) -> list[Episode]:
    """Each run's final policy, `episodes` deterministic episodes on the first run's evaluation placements."""
    first = read_trained_run(run_dirs[0]).config
    played = []
    for run_dir in run_dirs:
        policy = policy_of_run(read_trained_run(run_dir))
        seed = first.seed + EVAL_SEED_OFFSET
        with open_task(first.task, seed, first.max_episode_steps, first.goals) as env:
            played += [Episode(*play_episode(policy, env)) for _ in range(episodes)]
    return played


def ranks(values: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1, ties given their mean rank."""
    order = np.argsort(values, kind="stable")
    ranked = np.empty(len(values))
    ranked[order] = np.arange(len(values))
    for value in np.unique(values):
        tied = values == value
        ranked[tied] = ranked[tied].mean()
    return ranked


def score(reward: Reward, episodes: list[Episode]) -> tuple[float, float]:
    """(Spearman correlation of learned and true episode returns, share of solved-unsolved pairs
    with the solved one summed higher; NaN where the probes hold no such pair)."""
    learned = np.array([float(np.sum(reward(e.obs, e.act))) for e in episodes])
    true = np.array([e.true_return for e in episodes])
    spearman = float(np.corrcoef(ranks(learned), ranks(true))[0, 1])
    solved = np.array([e.success for e in episodes])
    if solved.all() or not solved.any():
        return spearman, float("nan")
    return spearman, float(np.mean(learned[solved][:, None] > learned[~solved][None, :]))


def run_labels(run_dir: Path) -> PreferenceDataset:
    """The labels the run trained on, as `rune export` writes them and `fit-reward` reads them."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "labels.npz"
        export_dataset(run_dir, path)
        return load_dataset(path, drop_excluded=True)


def refit(data: PreferenceDataset, actions: bool, seed: int, epochs: int) -> RewardEnsemble:
    """A cold ensemble of the run's sizes fitted to all of `data`."""
    obs_dim, act_dim = data.obs0.shape[-1], data.act0.shape[-1]
    generator = torch.Generator().manual_seed(seed)
    ensemble = RewardEnsemble(obs_dim, act_dim, generator=generator, actions=actions)
    ensemble.train(data, epochs, rng=np.random.default_rng(seed))
    return ensemble


def mean_of(ensemble: RewardEnsemble) -> Reward:
    """The ensemble's mean reward of each step."""
    return lambda obs, act: ensemble.predict(obs, act)[0]


def mean_std(values: list[float]) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values):.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="run directories of one task")
    parser.add_argument("--probe", type=Path, nargs="*", help="runs whose policies play the probes")
    parser.add_argument("--episodes", type=int, default=3, help="probe episodes per policy")
    parser.add_argument("--fits", type=int, default=3, help="refits per run and input")
    parser.add_argument("--epochs", type=int, default=200, help="most epochs of each refit")
    args = parser.parse_args()
    probe_dirs = args.probe or args.runs
    episodes = probe_episodes(probe_dirs, args.episodes)
    first = read_trained_run(probe_dirs[0]).config
    solved = sum(e.success for e in episodes)
    print(
        f"Probes: {len(episodes)} episodes ({solved} solved) of {len(probe_dirs)} policies on "
        f"{first.task}'s evaluation placements of seed {first.seed}; refits: {args.fits} seeds, up to "
        f"{args.epochs} epochs.\n"
    )
    columns = ["run", "labels", "best labelled segment, true reward a step", "reward", "Spearman"]
    print(f"| {' | '.join(columns)} | solved above unsolved |")
    print("| --- | ---: | ---: | --- | ---: | ---: |")
    for run_dir in args.runs:
        data = run_labels(run_dir)
        best = float(np.nanmax(np.maximum(data.true_return0, data.true_return1))) / data.obs0.shape[1]
        name = f"{run_dir.parent.parent.name}/{run_dir.name}"
        lead = f"| {name} | {len(data)} | {best:.1f}"
        own = ensemble_of_run(read_trained_run(run_dir), run_dir)
        spearman, above = score(mean_of(own), episodes)
        inputs = "obs" if not own.actions else "obs, act"
        print(f"{lead} | the run's own ({inputs}) | {spearman:.2f} | {above:.2f} |", flush=True)
        for actions in (True, False):
            fits = [refit(data, actions, seed, args.epochs) for seed in range(args.fits)]
            results = [score(mean_of(fit), episodes) for fit in fits]
            inputs = "obs, act" if actions else "obs"
            spearmans, aboves = [r[0] for r in results], [r[1] for r in results]
            print(f"{lead} | refit ({inputs}) | {mean_std(spearmans)} | {mean_std(aboves)} |", flush=True)


if __name__ == "__main__":
    main()
