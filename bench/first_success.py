"""When a run's training episodes first solved the task, beside how the run ended.

    .venv/bin/python bench/first_success.py FOLDER... [--steps 30000] [--pretrained-by 5000]
      [--feedback 200]

Each FOLDER is searched for `metrics.csv` files: a `rune experiment` grid
(`TASK/METHOD-fF-sS/metrics.csv`), a study folder holding several, or a browser benchmark's
(`seed-N/metrics.csv`). A run counts once it has evaluated at `--steps`; `--feedback` keeps the
grid cells of that label budget (browser seeds always count). Per run: the final success (mean of
the last 3 evaluations), the end step of the first training episode that solved the task
(`train/success`), and whether one did by `--pretrained-by` (the end of pre-training). Then the
runs split by that last column, with how many of each end at >= 0.9, and the share of training
episodes that solved the task, by the step their episode ended.

The split is read from runs already made: it describes them and tests nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections import Counter
from pathlib import Path

from default_run_study import CELL, SOLVED  # bench/ is on the path of a bench script

from rune import metrics
from rune.experiment import FinalResult, read_metrics


@dataclasses.dataclass(frozen=True)
class Run:
    """One finished run's figures."""

    name: str
    final: float
    first_solved: int | None
    """End step of the first training episode that solved the task, or None."""
    episodes: dict[int, bool]
    """Each training episode's end step: whether it solved the task."""

    def solved_by(self, step: int) -> bool:
        """Whether a training episode ending at or before `step` solved the task."""
        return self.first_solved is not None and self.first_solved <= step


def find_runs(folders: list[Path], steps: int, feedback: int) -> list[Run]:
    """The finished runs under `folders`, by path."""
    runs = []
    for folder in folders:
        for path in sorted(folder.rglob("metrics.csv")):
            cell = CELL.fullmatch(path.parent.name)
            if cell is not None and int(cell["feedback"]) != feedback:
                continue
            if cell is None and not path.parent.name.startswith("seed-"):
                continue
            if (run := read_run(path, steps)) is not None:
                runs.append(run)
    return runs


def read_run(path: Path, steps: int) -> Run | None:
    """One run's figures up to `steps`, or None while it has not evaluated there."""
    logged = {
        name: {s: v for s, v in series.items() if s <= steps} for name, series in read_metrics(path).items()
    }
    result = FinalResult.of(logged)
    if steps not in logged.get(metrics.EVAL_SUCCESS, {}) or result is None:
        return None
    episodes = {s: v > 0 for s, v in sorted(logged.get(metrics.TRAIN_SUCCESS, {}).items())}
    first = next((s for s, solved in episodes.items() if solved), None)
    return Run(str(path.parent), result.success, first, episodes)


def summary(runs: list[Run], pretrained_by: int) -> str:
    """The markdown tables: each run, the split, the solved share by episode end."""
    lines = [
        f"| run | final success | first training episode solved (end step) | solved one by {pretrained_by} |",
        "| --- | ---: | ---: | --- |",
    ]
    for r in runs:
        first = "never" if r.first_solved is None else str(r.first_solved)
        by_then = "yes" if r.solved_by(pretrained_by) else "no"
        lines.append(f"| {r.name} | {r.final:.2f} | {first} | {by_then} |")
    lines += ["", f"| a training episode solved the task by {pretrained_by} | runs | ended at >= 0.9 |"]
    lines.append("| --- | ---: | ---: |")
    for early in (True, False):
        group = [r for r in runs if r.solved_by(pretrained_by) == early]
        lines.append(
            f"| {'yes' if early else 'no'} | {len(group)} | {sum(r.final >= SOLVED for r in group)} |"
        )
    ended, solved = Counter[int](), Counter[int]()
    for r in runs:
        for step, ok in r.episodes.items():
            ended[step] += 1
            solved[step] += ok
    lines += ["", "| training episodes ending at | episodes | solved | share |"]
    lines.append("| ---: | ---: | ---: | ---: |")
    lines += [
        f"| {step} | {ended[step]} | {solved[step]} | {solved[step] / ended[step]:.2f} |"
        for step in sorted(ended)
        if step <= 2 * pretrained_by
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="folders holding runs' metrics.csv")
    parser.add_argument("--steps", type=int, default=30_000, help="the runs' length in env steps")
    parser.add_argument("--pretrained-by", type=int, default=5_000, help="the end of pre-training")
    parser.add_argument("--feedback", type=int, default=200, help="the grid cells' label budget")
    args = parser.parse_args()
    missing = [f for f in args.folders if not f.is_dir()]
    if missing:
        raise SystemExit(f"first_success: no folder {missing[0]}")
    runs = find_runs(args.folders, args.steps, args.feedback)
    if not runs:
        where = ", ".join(map(str, args.folders))
        raise SystemExit(f"first_success: no run under {where} has evaluated at {args.steps} steps")
    print(summary(runs, args.pretrained_by), end="")


if __name__ == "__main__":
    main()
