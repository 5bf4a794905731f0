"""Issue 28's experiment: three simulated labellers share one run, one of them careless.

    .venv/bin/python bench/reliability_experiment.py --out experiments/reliability --seeds 0 1 2 \\
      [--workers 2] [--overlap 0.1] [--summary-only] [--smoke]

door-close-v3 at `rune serve`'s default run, headless (`DEFAULT_RUN`: 200 labels over 30k
environment steps on the continuous schedule, CrossQ as the learner), 10% of the pairs also asked
of a second labeller and 5% asked again of the same one (`--overlap 0.1 --repeat 0.05`), in five
arms, each an ordinary `rune experiment` grid under OUT/ARM:

- `careful`: two `oracle` labellers share the whole budget (a ceiling);
- `excluded`: two `oracle` and one `mistake` labeller with eps = 0.4 share it, the careless one's
  labels left out of training from the start (`--exclude mistake-3`): what the two careful
  labellers' labels alone teach;
- `off`: the same three, every label alike;
- `weight`: the same three, `--reliability weight`;
- `model`: the same three, `--reliability model`.

The summary (OUT/summary.md, printed too) gives per arm and seed the final success rate and
return (the results protocol: the mean of the last 3 evaluations), and for the three-labeller
arms each labeller's estimated eps with its 90% interval at the end of the run beside the truth
(0 for an oracle, 0.4 for the mistake teacher), then the declared statistic's verdicts
(experiments/reliability/README.md). Running the command again resumes unfinished runs and skips
finished ones. `--smoke` runs every arm once on a tiny reach-v3 run, in seconds, to check the
pipeline; its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from app.config import SITTING_RUN
from rune import crowd
from rune.config import TeacherConfig, TrainConfig
from rune.experiment import ExperimentConfig, FinalResult, experiment_main, grid, read_metrics
from rune.reliability import LabellerReliability
from rune.rundir import METRICS_CSV
from rune.sac import SACConfig
from rune.store import Store
from teachers import labeller_for

CAREFUL = ("oracle", "oracle")
CROWD = ("oracle", "oracle", "mistake:eps=0.4")
TRUE_EPS = {"oracle-1": 0.0, "oracle-2": 0.0, "mistake-3": 0.4}
"""Each simulated labeller's true share of wrong answers on decisive questions."""
ARMS: dict[str, dict[str, object]] = {
    "careful": {"crowd": CAREFUL, "reliability": "off"},
    "excluded": {"crowd": CROWD, "reliability": "off", "exclude": ("mistake-3",)},
    "off": {"crowd": CROWD, "reliability": "off"},
    "weight": {"crowd": CROWD, "reliability": "weight"},
    "model": {"crowd": CROWD, "reliability": "model"},
}
"""The arms, as the options each sets on the base run."""
OVERLAP, REPEAT = 0.1, 0.05
"""The declared shares of pairs asked again of another labeller and of the same one (`--overlap`
changes the first, for the follow-up in the README)."""

SMOKE = TrainConfig(
    task="reach-v3",
    feedback=40,
    steps=2200,
    seed_steps=200,
    unsup_steps=300,
    session_interval=500,
    session_size=10,
    segment_length=10,
    max_episode_steps=100,
    eval_every=500,
    eval_episodes=1,
    checkpoint_every=500,
    ensemble_size=2,
    threads=1,
    epic_samples=0,
    sac=SACConfig(hidden=32, batch_size=64),
)
"""A run small enough to check the pipeline in seconds (numbers meaningless)."""


DEFAULT_RUN = dataclasses.replace(
    SITTING_RUN, teacher=TeacherConfig("oracle"), threads=1, threads_when_spent=1, show_eval=False
)
"""`rune serve`'s default run, headless: scripted labellers instead of people, one torch thread
(two runs share the two cores), no evaluation clips kept for a page."""


def arm_config(
    out: Path, arm: str, seeds: Sequence[int], workers: int, smoke: bool, overlap: float = OVERLAP
) -> ExperimentConfig:
    """The `rune experiment` grid of one arm."""
    run = SMOKE if smoke else DEFAULT_RUN
    defaults = TrainConfig()
    # The grid sets the task and the budget of each cell; the base keeps the defaults of those.
    checks = {"overlap": overlap, "repeat": REPEAT}
    base = dataclasses.replace(run, task=defaults.task, feedback=defaults.feedback, **checks, **ARMS[arm])  # type: ignore[arg-type]
    return ExperimentConfig(
        out=out / arm,
        tasks=(run.task,),
        methods=("rune",),
        feedback=(run.feedback,),
        seeds=tuple(seeds),
        base=base,
        workers=workers,
    )


def _interval(entry: LabellerReliability | None) -> str:
    return "—" if entry is None else f"{entry.eps:.3f} [{entry.eps_low:.3f}, {entry.eps_high:.3f}]"


def _labellers(run_dir: Path) -> list[LabellerReliability | None] | None:
    """Each simulated labeller's estimate at the run's end (None: no store yet)."""
    if not (run_dir / "store.sqlite").exists():
        return None
    with Store.open(run_dir, create=False) as store:
        estimate = crowd.estimate_run(store, store.runs()[0].id)
    return [estimate.get(name) for name in TRUE_EPS]


def judge(entries: Sequence[LabellerReliability | None]) -> tuple[bool, bool] | None:
    """The declared test on one run's estimates of `TRUE_EPS`' labellers, in its order: whether the
    careless labeller's interval lies wholly above both oracles' (singled out), and whether it covers
    their true eps; None where a labeller has no estimate."""
    oracle1, oracle2, careless = entries
    if oracle1 is None or oracle2 is None or careless is None:
        return None
    singled_out = careless.eps_low > max(oracle1.eps_high, oracle2.eps_high)
    return singled_out, careless.eps_low <= TRUE_EPS["mistake-3"] <= careless.eps_high


def summary(out: Path, seeds: Sequence[int], smoke: bool, overlap: float = OVERLAP) -> str:
    """The results table and the declared statistic's verdicts, as markdown."""
    rows = ["| arm | seed | final success | final return | " + " | ".join(TRUE_EPS) + " |"]
    rows.append("|" + "---|" * (4 + len(TRUE_EPS)))
    success: dict[str, list[float]] = {}
    singled_out: list[bool] = []
    covered: list[bool] = []
    for arm in ARMS:
        config = arm_config(out, arm, seeds, 1, smoke, overlap)
        run_dirs = [(cell.seed, cell.run_dir(config.out)) for cell in grid(config)]
        if not any(run_dir.exists() for _, run_dir in run_dirs):
            continue  # an arm this experiment did not run (the follow-up runs four of the five)
        for seed, run_dir in run_dirs:
            final = FinalResult.of(read_metrics(run_dir / METRICS_CSV))
            entries = _labellers(run_dir) if arm != "careful" else None
            estimates = ["—"] * len(TRUE_EPS) if entries is None else [_interval(e) for e in entries]
            verdict = None if final is None or entries is None else judge(entries)
            if verdict is not None:
                singled_out.append(verdict[0])
                covered.append(verdict[1])
            if final is not None:
                success.setdefault(arm, []).append(final.success)
            cells = ["—", "—"] if final is None else [f"{final.success:.2f}", f"{final.ret:.0f}"]
            rows.append(f"| {arm} | {seed} | " + " | ".join(cells + estimates) + " |")
    return "\n".join([*rows, "", *verdicts(success, singled_out, covered, len(seeds))])


def verdicts(
    success: dict[str, list[float]], singled_out: list[bool], covered: list[bool], n: int
) -> list[str]:
    """The declared statistic (README.md) checked on what has finished."""

    def mean(arm: str) -> float:
        values = success.get(arm, [])
        return sum(values) / len(values) if len(values) == n else math.nan

    def shown(arm: str) -> str:
        return "unfinished" if math.isnan(mean(arm)) else f"{mean(arm):.3f}"

    lines = ["**Declared statistic** (experiments/reliability/README.md):", ""]
    lines.append(
        f"- singled out (the careless labeller's interval wholly above both oracles'), over the "
        f"finished runs of the three-labeller arms: {sum(singled_out)} of {len(singled_out)}"
    )
    lines.append(f"- the careless labeller's 90% interval covers 0.4: {sum(covered)} of {len(covered)} runs")
    alone, weight = mean("excluded"), mean("weight")
    verdict = (
        "not yet (runs unfinished)"
        if math.isnan(alone + weight)
        else ("met" if weight >= alone else "not met")
    )
    names = {"careful": "`careful` (the whole budget theirs)", "off": "`off`", "model": "`model`"}
    beside = [f"{name} {shown(arm)}" for arm, name in names.items() if arm in success]
    others = f"; beside them {', '.join(beside)}" if beside else ""
    lines.append(
        f"- `weight` mean final success {shown('weight')} >= `excluded` (the careful labellers' "
        f"labels alone) {shown('excluded')}: {verdict}{others}"
    )
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("experiments/reliability"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--workers", type=int, default=1, help="runs trained at once, per arm")
    parser.add_argument(
        "--arms", nargs="+", choices=list(ARMS), default=list(ARMS), help="the arms to train (default: all)"
    )
    parser.add_argument("--overlap", type=float, default=OVERLAP, help="share of pairs also asked of another")
    parser.add_argument("--summary-only", action="store_true", help="train nothing, summarise")
    parser.add_argument("--smoke", action="store_true", help="a tiny run per arm, to check the pipeline")
    args = parser.parse_args(argv)
    if not args.summary_only:
        for arm in args.arms:
            code = experiment_main(
                arm_config(args.out, arm, args.seeds, args.workers, args.smoke, args.overlap), labeller_for
            )
            if code != 0:
                print(f"reliability experiment: arm {arm} failed (exit {code})", file=sys.stderr)
                return code
    text = summary(args.out, args.seeds, args.smoke, args.overlap)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
