"""The default-run study's summary (experiments/default-run/README.md): its declared statistic and rules.

    .venv/bin/python bench/default_run_study.py --out experiments/default-run \\
      --arms sitting spread spread-retrain [--steps 30000] [--seeds 3] [--rule study|claim]

Each arm is a `rune experiment` grid under OUT/ARM (`ARM/TASK/METHOD-fF-sS/metrics.csv`). A run
counts once it has evaluated at `--steps`. Per run: the final success (mean of the last 3
evaluations), the steps to the learner study's criterion (the first three evaluations in a row
averaging >= 0.9), the reward model's prequential accuracy at its last retraining and over the
whole run (each retraining's accuracy on the labels that arrived since the one before, weighted
by their count), the EPIC distance, the learner's temperature and its policy's entropy at the last
evaluation, and the run's recorded wall minutes.
Per arm, method and budget: mean ± std of the final success, the per-seed values, and how many
seeds end at >= 0.9. Then one of the two declared rules, for the arms in `--arms`' order:

- `study`: the first arm whose `--seeds` seeds all end at >= 0.9 is the new default; else the
  first arm, unless the closest beats it on every seed; said only once the runs still to come
  cannot change it;
- `claim`: where an arm holds both `pebble` and `rune` cells at a budget, RUNE is ahead only where
  every RUNE seed ends above every PEBBLE seed; and each later arm's RUNE runs at 200 labels (the
  `mistake` teacher's) are read against the first arm's the same way;
- `none`: the table alone, for arms read by rules of their own (experiments/default-run/README.md).

Writes OUT/RULE.md and prints it; `none` only prints.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
from pathlib import Path

from sac_profiles import first_solved  # bench/ is on the path of a bench script

from rune import metrics
from rune.experiment import FinalResult, mean_std, read_metrics

CELL = re.compile(r"(?P<method>[a-z-]+)-f(?P<feedback>\d+)-s(?P<seed>\d+)")
"""A grid cell's folder: METHOD-fFEEDBACK-sSEED."""
SOLVED = 0.9
"""A seed's final success at or above this counts as learning the task."""
LABELS = {"pebble": "PEBBLE", "rune": "PEBBLE + RUNE"}


@dataclasses.dataclass(frozen=True)
class Run:
    """One finished cell's figures."""

    seed: int
    final: float
    """Mean success of the last 3 evaluations."""
    criterion: int | None
    """Env steps to three evaluations in a row averaging >= 0.9, or None."""
    prequential_last: float
    prequential_run: float
    epic: float
    """EPIC distance at the last evaluation."""
    alpha: float
    """The learner's temperature at the last evaluation."""
    entropy: float
    """The policy's entropy (nats) at the last evaluation."""
    minutes: float


def read_run(path: Path, seed: int, steps: int) -> Run | None:
    """The cell's figures, or None while it has not evaluated at `steps`."""
    logged = {
        name: {s: v for s, v in series.items() if s <= steps} for name, series in read_metrics(path).items()
    }
    success = logged.get(metrics.EVAL_SUCCESS, {})
    result = FinalResult.of(logged)
    if steps not in success or result is None:
        return None
    accuracy = logged.get(metrics.REWARD_PREQUENTIAL_ACCURACY, {})
    counts = logged.get(metrics.REWARD_PREQUENTIAL_LABELS, {})
    weighted = [(accuracy[s] * counts[s], counts[s]) for s in accuracy if counts.get(s)]
    epic = logged.get(metrics.REWARD_EPIC, {})
    alpha, entropy = logged.get(metrics.SAC_ALPHA, {}), logged.get(metrics.SAC_ENTROPY, {})
    seconds = logged.get(metrics.SECONDS, {})
    return Run(
        seed=seed,
        final=result.success,
        criterion=first_solved(success, window=3),
        prequential_last=accuracy[max(accuracy)] if accuracy else math.nan,
        prequential_run=sum(a for a, _ in weighted) / sum(n for _, n in weighted) if weighted else math.nan,
        epic=epic[max(epic)] if epic else math.nan,
        alpha=alpha[max(alpha)] if alpha else math.nan,
        entropy=entropy[max(entropy)] if entropy else math.nan,
        minutes=seconds[max(seconds)] / 60 if seconds else math.nan,
    )


def read_arm(arm: Path, steps: int) -> dict[tuple[str, int], list[Run]]:
    """{(method, feedback): the finished runs, by seed} of one arm's grid."""
    cells: dict[tuple[str, int], list[Run]] = {}
    for path in sorted(arm.glob("*/*/metrics.csv")):
        match = CELL.fullmatch(path.parent.name)
        if match is None:
            continue
        run = read_run(path, int(match["seed"]), steps)
        if run is not None:
            cells.setdefault((match["method"], int(match["feedback"])), []).append(run)
    return {key: sorted(runs, key=lambda r: r.seed) for key, runs in cells.items()}


def _each(runs: list[Run], figure: str, fmt: str) -> str:
    return ", ".join("-" if math.isnan(v := getattr(r, figure)) else format(v, fmt) for r in runs)


def _steps(step: int | None) -> str:
    return "not met" if step is None else f"{step / 1000:g}k"


def study_rule(arms: dict[str, dict[tuple[str, int], list[Run]]], seeds: int) -> str:
    """The study's verdict, once the runs still to come cannot change it: the first arm whose
    `seeds` seeds all end >= 0.9; else the first arm, unless another beats it on every seed."""
    by_seed = {
        name: {r.seed: r.final for runs in cells.values() for r in runs} for name, cells in arms.items()
    }
    for name, finals in by_seed.items():
        if all(v >= SOLVED for v in finals.values()):
            if len(finals) < seeds:
                return (
                    f"Not decided yet: `{name}` has {len(finals)} of its {seeds} seeds finished, all passing."
                )
            return f"New default: `{name}`, the first arm whose {len(finals)} seeds all end at >= {SOLVED}."
    first, *others = by_seed
    if len(by_seed[first]) < seeds:
        return f"Not decided yet: `{first}` has {len(by_seed[first])} of its {seeds} seeds finished."

    def could_beat_first(name: str) -> bool:
        """Whether `name` beats the first arm on every seed, or still can (the first arm's seeds
        it has not finished are below 1)."""
        finals, base = by_seed[name], by_seed[first]
        return all(finals[s] > base[s] for s in finals if s in base) and all(
            base[s] < 1 for s in base if s not in finals
        )

    def described(name: str) -> str:
        finals = list(by_seed[name].values())
        met = sum(v >= SOLVED for v in finals)
        return f"`{name}` {met} of {len(finals)} seeds at >= {SOLVED} (mean {mean_std(finals)[0]:.2f})"

    arms_seen = "; ".join(described(name) for name in by_seed)
    pending = [n for n in others if len(by_seed[n]) < seeds and could_beat_first(n)]
    if pending:
        return f"Not decided yet: `{pending[0]}` can still beat `{first}` on every seed ({arms_seen})."
    closest = max(
        by_seed,
        key=lambda n: (sum(v >= SOLVED for v in by_seed[n].values()), mean_std(list(by_seed[n].values()))[0]),
    )
    beats = closest != first and could_beat_first(closest)
    default = closest if beats else first
    how = "beats" if beats else "is the first arm" if closest == first else "does not beat"
    return (
        f"No arm ends at >= {SOLVED} on every seed ({arms_seen}). The closest, `{closest}`, {how}"
        f"{f' `{first}` on every seed' if closest != first else ''}; no run still to come can change the"
        f" default: it is `{default}`."
    )


def _seeds(count: int) -> str:
    return f"{count} seed" if count == 1 else f"{count} seeds"


def claim_rule(cells: dict[tuple[str, int], list[Run]]) -> list[str]:
    """The paper claim's verdict at each budget with both methods: RUNE ahead only where every RUNE
    seed ends above every PEBBLE seed."""
    lines = []
    for feedback in sorted({f for m, f in cells if m == "rune" and ("pebble", f) in cells}, reverse=True):
        rune, pebble = ([r.final for r in cells[(m, feedback)]] for m in ("rune", "pebble"))
        ahead = min(rune) > max(pebble)
        verdict = "RUNE ahead (no overlap)" if ahead else "no difference shown (the seeds overlap)"
        lines.append(
            f"- {feedback} labels: {verdict}; PEBBLE + RUNE {mean_std(rune)[0]:.2f} over {_seeds(len(rune))},"
            f" PEBBLE {mean_std(pebble)[0]:.2f} over {len(pebble)}."
        )
    return lines


def summary(out: Path, arm_names: list[str], steps: int, seeds: int, rule: str = "study") -> str:
    """The markdown summary of the arms under `out`."""
    arms = {name: read_arm(out / name, steps) for name in arm_names}
    lines = [
        f"Runs cut at {steps} steps. Final success: the mean of the last 3 evaluations (10 episodes each).",
        "Prequential accuracy: the reward model's on the labels that arrived since its last retraining,"
        " at its last retraining and over the run; EPIC, the temperature and the policy's entropy"
        " (nats) at the last evaluation.",
        "",
        "| arm | method | labels | final success | per seed | seeds >= 0.9 | criterion per seed"
        " | prequential, last | prequential, run | EPIC, end | temperature, end | entropy, end"
        " | wall minutes |",
        "| --- | --- | ---: | ---: | --- | ---: | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, cells in arms.items():
        for (method, feedback), runs in sorted(cells.items(), key=lambda kv: (kv[0][0], -kv[0][1])):
            finals = [r.final for r in runs]
            mean, std = mean_std(finals)
            lines.append(
                f"| {name} | {LABELS.get(method, method)} | {feedback} | {mean:.2f} ± {std:.2f}"
                f" | {_each(runs, 'final', '.2f')} | {sum(v >= SOLVED for v in finals)} of {len(runs)}"
                f" | {', '.join(_steps(r.criterion) for r in runs)}"
                f" | {_each(runs, 'prequential_last', '.2f')} | {_each(runs, 'prequential_run', '.2f')}"
                f" | {_each(runs, 'epic', '.2f')} | {_each(runs, 'alpha', '.3f')}"
                f" | {_each(runs, 'entropy', '.1f')}"
                f" | {_each(runs, 'minutes', '.1f')} |"
            )
    if rule == "none":
        return "\n".join(lines) + "\n"
    if rule == "study":
        return "\n".join([*lines, "", study_rule(arms, seeds)]) + "\n"
    for name, cells in arms.items():
        if claims := claim_rule(cells):
            lines += ["", f"The paper's claim in `{name}`:", *claims]
    first, *others = arms
    for name in others:
        if reading := against_oracle(arms[first], arms[name], name):
            lines += ["", reading]
    return "\n".join(lines) + "\n"


def against_oracle(
    oracle: dict[tuple[str, int], list[Run]], other: dict[tuple[str, int], list[Run]], name: str
) -> str:
    """Another teacher's RUNE runs at 200 labels read against the first arm's (the oracle's), the
    claim's way: a difference only where the seeds do not overlap."""
    key = ("rune", 200)
    if key not in oracle or key not in other:
        return ""
    base, runs = ([r.final for r in cells[key]] for cells in (oracle, other))
    if min(runs) > max(base) or max(runs) < min(base):
        verdict = "above" if min(runs) > max(base) else "below"
        text = f"every `{name}` seed {verdict} every oracle seed"
    else:
        text = "no difference shown (the seeds overlap)"
    return (
        f"`{name}` against the oracle, PEBBLE + RUNE at 200 labels: {text}; {mean_std(runs)[0]:.2f}"
        f" over {_seeds(len(runs))} against {mean_std(base)[0]:.2f} over {len(base)}."
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="the study's folder")
    parser.add_argument("--arms", nargs="+", required=True, help="arm folders, in the rule's order")
    parser.add_argument("--steps", type=int, default=30_000, help="the runs' length in env steps")
    parser.add_argument("--seeds", type=int, default=3, help="finished seeds an arm needs for the rule")
    parser.add_argument(
        "--rule",
        choices=("study", "claim", "none"),
        default="study",
        help="the study's rule, the paper claim's, or none (the table alone)",
    )
    args = parser.parse_args()
    missing = [arm for arm in args.arms if not (args.out / arm).is_dir()]
    if missing:
        raise SystemExit(f"default_run_study: no folder {args.out / missing[0]}: run that arm first (README)")
    text = summary(args.out, args.arms, args.steps, args.seeds, args.rule)
    if args.rule != "none":
        (args.out / f"{args.rule}.md").write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
