"""The task-family learning rows' summary (experiments/families/README.md): its declared statistic.

    .venv/bin/python bench/families_summary.py --out experiments/families [--steps 30000]

OUT is a `rune experiment` grid with a `rune` and a `task-reward` cell per task and seed
(`OUT/TASK/METHOD-fF-sS/metrics.csv`). A run counts once it has evaluated at `--steps`, and only
its evaluations up to `--steps` are read. Per run: the final return (mean of the last 3
evaluations). Per task and method: mean ± std over seeds and the per-seed values; then B-Pref's
normalised return, each method's final return over the task-reward SAC's of the same seed, and
the ratio of the two means. Peer runs under OUT/peers (`bench/learner_peers.py --out OUT/peers`)
get rows of their own. Writes OUT/families.md and prints it.
"""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

from rune import metrics
from rune.experiment import FinalResult, mean_std, read_metrics

RUN_NAME = re.compile(r"(?:(?P<method>[a-z-]+)-f(?P<feedback>\d+)-)?s(?P<seed>\d+)")
"""A grid cell's folder, METHOD-fFEEDBACK-sSEED, or a peer's (`bench/learner_peers.py`), sSEED."""

LABELS = {"rune": "PEBBLE + RUNE", "task-reward": "SAC on the task reward"}
"""How the table names the grid's methods, in the table's order (peers after them)."""

PEERS = "peers"
"""OUT's folder of peer runs, `bench/learner_peers.py --out OUT/peers`: PEERS/ALGO/TASK/sSEED."""


def final_returns(task_dir: Path, steps: int, method: str | None = None) -> dict[str, dict[int, float]]:
    """{method: {seed: final return}} of the runs in `task_dir` that evaluated at `steps` (a peer's
    folder names no method: `method` names it)."""
    out: dict[str, dict[int, float]] = {}
    for run in sorted(task_dir.iterdir()):
        match = RUN_NAME.fullmatch(run.name)
        if match is None or not (run / "metrics.csv").exists():
            continue
        cut = {
            name: {s: v for s, v in series.items() if s <= steps}
            for name, series in read_metrics(run / "metrics.csv").items()
        }
        if steps not in cut.get(metrics.EVAL_RETURN, {}):
            continue
        result = FinalResult.of(cut)
        if result is not None:
            out.setdefault(match["method"] or str(method), {})[int(match["seed"])] = result.ret
    return out


def summary(out: Path, steps: int) -> str:
    """The markdown summary of every task folder under `out`."""
    lines = [
        f"Final return (mean of the last 3 evaluations, 10 episodes each), runs cut at {steps} steps.",
        "",
        "| task folder | method | final return | per seed | normalised (per seed) | normalised (of means) |",
        "| --- | --- | ---: | --- | --- | ---: |",
    ]
    for task_dir in sorted(p for p in out.iterdir() if p.is_dir() and p.name not in (PEERS, "curves")):
        runs = final_returns(task_dir, steps)
        for peer in sorted((out / PEERS).glob(f"*/{task_dir.name}")):
            runs |= final_returns(peer, steps, f"{peer.parent.name} (peer)")
        truth = runs.get("task-reward", {})
        truth_mean = mean_std(list(truth.values()))[0] if truth else math.nan
        order = list(LABELS)
        for method, by_seed in sorted(
            runs.items(), key=lambda kv: order.index(kv[0]) if kv[0] in LABELS else 2
        ):
            seeds = sorted(by_seed)
            mean, std = mean_std([by_seed[s] for s in seeds])
            per_seed = ", ".join(f"{by_seed[s]:.0f}" for s in seeds)
            ratios = [by_seed[s] / truth[s] for s in seeds if s in truth and truth[s] > 0]
            normalised = (", ".join(f"{r:.2f}" for r in ratios) or "-") if method != "task-reward" else "-"
            of_means = f"{mean / truth_mean:.2f}" if method != "task-reward" and truth_mean > 0 else "-"
            name = LABELS.get(method, method)
            count = f"{len(seeds)} seed{'s' if len(seeds) > 1 else ''}"
            lines.append(
                f"| {task_dir.name} | {name} ({count}) | {mean:.0f} ± {std:.0f} | "
                f"{per_seed} | {normalised} | {of_means} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="the grid's folder")
    parser.add_argument("--steps", type=int, default=30_000, help="the stage's length in env steps")
    args = parser.parse_args()
    if not args.out.is_dir():
        raise SystemExit(f"families_summary: no folder {args.out}: run the grid first (see its README)")
    text = summary(args.out, args.steps)
    (args.out / "families.md").write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
