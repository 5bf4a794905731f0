"""The SAC profile study: which network and batch sizes learn door-close-v3 fastest on two cores.

Each profile is an ordinary `rune experiment` grid of `--method task-reward` runs (SAC on the
environment's reward: what the learner alone can do), 3 seeds, in the paper's environment protocol,
evaluated every 2500 steps on 10 episodes:

    rune experiment --out experiments/sac-profiles/PROFILE --tasks door-close-v3 \\
      --methods task-reward --seeds 0 1 2 --workers 2 --base.steps 50000 \\
      --base.eval-every 2500 --base.eval-episodes 10 --base.sac.hidden H \\
      --base.sac.n-hidden-layers L --base.sac.batch-size B

and this script summarises them side by side:

    .venv/bin/python bench/sac_profiles.py [--out experiments/sac-profiles] \\
      [--step-ms paper=17.0 h256x3-b256=10.7 h256x2-b256=8.6]

Per profile: the final success rate in the results protocol (mean of the last 3 evaluations; mean
± std over seeds), the env steps to each seed's first evaluation at >= 0.9 and the same in
seconds, and (since one evaluation of 10 episodes swings between 0 and 1 early on) the steps to
the first three evaluations in a row that average 0.9. Wall time in a grid is shared with
whatever else runs, so seconds are given twice: as the runs recorded them (`time/seconds`, two
runs at a time on the two cores) and as steps times a profile's measured cost per loop step on
an idle machine (`--step-ms`, from `bench/bench_loop.py` without its evaluations), which is what
one run alone would take. The plot (`curves.png` in OUT)
draws success against env steps and against those idle-machine seconds.
"""

from __future__ import annotations

import argparse
import math
import statistics
from pathlib import Path

from rune import metrics
from rune.experiment import FinalResult, read_metrics

SOLVED = 0.9
"""The success rate an evaluation must reach to count as solving the task."""


def first_solved(success: dict[int, float], window: int = 1) -> int | None:
    """Env step of the first evaluation at which the mean of the last `window` evaluations reaches
    `SOLVED`, or None. `window` 1 is the first evaluation at 0.9; 3 asks that it held for three."""
    steps = sorted(success)
    for i in range(window - 1, len(steps)):
        if sum(success[s] for s in steps[i - window + 1 : i + 1]) / window >= SOLVED:
            return steps[i]
    return None


def mean_std(values: list[float]) -> str:
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("experiments/sac-profiles"))
    parser.add_argument("--step-ms", nargs="*", default=[], help="PROFILE=MS: idle-machine ms per loop step")
    parser.add_argument("--steps", type=int, default=50_000, help="env steps of a finished run")
    args = parser.parse_args()
    step_ms = {k: float(v) for k, v in (item.split("=") for item in args.step_ms)}
    runs: dict[str, list[dict[str, dict[int, float]]]] = {}
    for profile_dir in sorted(p for p in args.out.iterdir() if p.is_dir()):
        found = [read_metrics(path) for path in sorted(profile_dir.glob("*/*/metrics.csv"))]
        found = [s for s in found if max(s.get(metrics.EVAL_SUCCESS, {0: 0})) >= args.steps]  # finished runs
        if found:
            runs[profile_dir.name] = found
    print(
        "| profile | ms per loop step (idle) | final success | first eval >= 0.9: steps per seed | "
        "seconds per seed (idle) | seconds per seed (recorded) | 3 evals in a row average >= 0.9: "
        "steps | seeds |"
    )
    print("| --- | ---: | ---: | --- | --- | --- | --- | ---: |")
    for profile, series in runs.items():
        finals = [f.success for s in series if (f := FinalResult.of(s)) is not None]
        solved = [first_solved(s.get(metrics.EVAL_SUCCESS, {})) for s in series]
        recorded = [
            s.get(metrics.SECONDS, {}).get(step, math.nan) if step is not None else None
            for s, step in zip(series, solved, strict=True)
        ]
        ms = step_ms.get(profile)
        held = [first_solved(s.get(metrics.EVAL_SUCCESS, {}), window=3) for s in series]
        steps_text = ", ".join("not reached" if s is None else f"{s / 1000:g}k" for s in solved)
        held_text = ", ".join("not reached" if s is None else f"{s / 1000:g}k" for s in held)
        idle = ", ".join("-" if s is None or ms is None else f"{s * ms / 1e3:.0f}" for s in solved)
        rec = ", ".join("-" if r is None else f"{r:.0f}" for r in recorded)
        cost = "-" if ms is None else f"{ms:.1f}"
        print(
            f"| {profile} | {cost} | {mean_std(finals)} | {steps_text} | {idle} | {rec} | {held_text} | "
            f"{len(finals)} |"
        )
    plot(runs, step_ms, args.out / "curves.png")


def plot(
    runs: dict[str, list[dict[str, dict[int, float]]]],
    step_ms: dict[str, float],
    path: Path,
    title: str = "door-close-v3, SAC on the task reward: success rate (mean ± std over seeds)",
    dashed: tuple[str, ...] = (),
) -> None:
    """Success rate against env steps and against idle-machine minutes, mean ± std over seeds, a
    line per profile (`dashed`: those drawn dashed, the peers of another library)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    fig.suptitle(title)
    for i, (profile, series) in enumerate(runs.items()):
        colour = f"C{i % 10}"  # the profile's colour in both panels, drawn or not in the second
        per_step: dict[int, list[float]] = {}
        for one in series:
            for step, value in one.get(metrics.EVAL_SUCCESS, {}).items():
                per_step.setdefault(step, []).append(value)
        steps = sorted(per_step)
        mean = [statistics.mean(per_step[s]) for s in steps]
        std = [statistics.stdev(per_step[s]) if len(per_step[s]) > 1 else 0.0 for s in steps]
        ms = step_ms.get(profile)
        for ax, scale in ((axes[0], 1.0), (axes[1], None if ms is None else ms / 1e3 / 60)):
            if scale is None:
                continue
            x = [s * scale for s in steps]
            style = "--" if profile in dashed else "-"
            ax.plot(x, mean, style, color=colour, label=f"{profile} ({len(series)} seeds)")
            low = [m - d for m, d in zip(mean, std, strict=True)]
            high = [m + d for m, d in zip(mean, std, strict=True)]
            ax.fill_between(x, low, high, color=colour, alpha=0.15, linewidth=0)
    axes[0].set(xlabel="environment steps", ylabel="success rate (10 episodes)")
    axes[1].set(xlabel="minutes of one run alone on the idle machine", ylabel="success rate (10 episodes)")
    for ax in axes:
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize="small")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"\n![SAC profiles]({path})")


if __name__ == "__main__":
    main()
