"""The learner study's summary (experiments/learners/README.md): its declared statistic and rule.

    .venv/bin/python bench/learner_study.py --out experiments/learners/screen --steps 30000 \\
      --step-ms paper=30.29 crossq=27.39 ... [--by 25000] [--baseline paper] [--peers sb3-sac sb3-crossq]

OUT holds one folder per arm, each with `TASK/RUN/metrics.csv` (a `rune experiment` grid's layout,
and `bench/learner_peers.py`'s). A run counts once it has evaluated at `--steps`, and only its
evaluations up to `--steps` are read, so a longer run's first `--steps` can stand in a shorter
stage. Per run: the steps to the first three evaluations in a row averaging >= 0.9 success (the
criterion), those steps times the arm's idle-machine milliseconds per loop step (`--step-ms`, from
`bench/bench_learners.py`) and the seconds the run recorded to it, and the final success (mean of
the last 3 evaluations). Per arm: how many seeds met the criterion by `--by` steps, mean ± std of
the final success, and the per-seed values. Then the declared rule ranks the candidates (every arm
but the baseline and the peers): most seeds meeting the criterion, then the lower mean idle seconds
to it over the seeds that met it, then the higher mean final success. `curves.png` in OUT draws
success against steps and against idle-machine minutes, mean ± std over seeds.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
from pathlib import Path

from sac_profiles import first_solved, mean_std, plot

from rune import metrics
from rune.experiment import FinalResult, read_metrics

WINDOW = 3
"""Evaluations in a row whose mean must reach 0.9."""


@dataclasses.dataclass(frozen=True)
class Run:
    """One seed's run, cut at the stage's length."""

    name: str
    """The run's folder (its seed)."""
    metrics: dict[str, dict[int, float]]
    """Its metrics up to the stage's length."""

    @property
    def criterion(self) -> int | None:
        """Env steps to the first `WINDOW` evaluations in a row averaging >= 0.9, or None."""
        return first_solved(self.metrics.get(metrics.EVAL_SUCCESS, {}), window=WINDOW)

    @property
    def final(self) -> float:
        """Mean success of the last 3 evaluations."""
        result = FinalResult.of(self.metrics)
        return math.nan if result is None else result.success

    def recorded_seconds(self, step: int) -> float:
        """The wall seconds the run recorded at `step`."""
        return self.metrics.get(metrics.SECONDS, {}).get(step, math.nan)


def read_arm(folder: Path, steps: int) -> list[Run]:
    """The arm's runs that evaluated at `steps`, each cut there."""
    runs = []
    for path in sorted(folder.glob("*/*/metrics.csv")):
        series = read_metrics(path)
        if steps not in series.get(metrics.EVAL_SUCCESS, {}):
            continue
        cut = {name: {s: v for s, v in values.items() if s <= steps} for name, values in series.items()}
        runs.append(Run(path.parent.name, cut))
    return runs


def rank(arms: dict[str, list[Run]], step_ms: dict[str, float], by: int) -> list[str]:
    """The arms in the declared rule's order, best first."""

    def key(arm: str) -> tuple[float, float, float]:
        met = [r.criterion for r in arms[arm] if r.criterion is not None and r.criterion <= by]
        seconds = statistics.mean(s * step_ms.get(arm, math.nan) / 1e3 for s in met) if met else math.inf
        finals = [r.final for r in arms[arm]]
        return (-len(met), seconds, -statistics.mean(finals))

    return sorted(arms, key=key)


def table(arms: dict[str, list[Run]], step_ms: dict[str, float], by: int) -> list[str]:
    """The study's table as Markdown lines."""
    lines = [
        f"| arm | ms per loop step (idle) | seeds | criterion met by {by / 1000:g}k | final success | "
        "final success per seed | criterion: steps per seed | idle seconds per seed | "
        "recorded seconds per seed |",
        "| --- | ---: | ---: | ---: | ---: | --- | --- | --- | --- |",
    ]
    for arm, runs in arms.items():
        ms = step_ms.get(arm)
        steps = [r.criterion for r in runs]
        met = sum(s is not None and s <= by for s in steps)
        finals = [r.final for r in runs]
        steps_text = ", ".join("not met" if s is None else f"{s / 1000:g}k" for s in steps)
        idle = ", ".join("-" if s is None or ms is None else f"{s * ms / 1e3:.0f}" for s in steps)
        recorded = ", ".join(
            "-" if s is None else f"{r.recorded_seconds(s):.0f}" for r, s in zip(runs, steps, strict=True)
        )
        lines.append(
            f"| {arm} | {'-' if ms is None else f'{ms:.2f}'} | {len(runs)} | {met} of {len(runs)} | "
            f"{mean_std(finals)} | {', '.join(f'{f:.2f}' for f in finals)} | {steps_text} | {idle} | "
            f"{recorded} |"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps", type=int, required=True, help="the stage's run length")
    parser.add_argument(
        "--by", type=int, default=0, help="count the criterion met by this step (default --steps)"
    )
    parser.add_argument("--step-ms", nargs="*", default=[], help="ARM=MS: idle-machine ms per loop step")
    parser.add_argument("--baseline", default="paper")
    parser.add_argument("--peers", nargs="*", default=["sb3-sac", "sb3-crossq"])
    parser.add_argument("--task", default="door-close-v3", help="the task, for the plot's title")
    args = parser.parse_args()
    step_ms = {arm: float(ms) for arm, ms in (item.split("=") for item in args.step_ms)}
    by = args.by or args.steps
    arms = {
        p.name: runs for p in sorted(args.out.iterdir()) if p.is_dir() and (runs := read_arm(p, args.steps))
    }
    print("\n".join(table(arms, step_ms, by)))
    candidates = {a: r for a, r in arms.items() if a != args.baseline and a not in args.peers}
    print(f"\nThe rule's order of the candidates: {', '.join(rank(candidates, step_ms, by))}")
    title = f"{args.task}, task reward: success rate, mean ± std over seeds"
    series = {arm: [run.metrics for run in runs] for arm, runs in arms.items()}
    plot(series, step_ms, args.out / "curves.png", title, dashed=tuple(args.peers))


if __name__ == "__main__":
    main()
