"""How often the reliability model singles out a careless labeller, by the share of checks: issue
28's design, simulated in seconds instead of run for hours.

    .venv/bin/python bench/reliability_power.py --measure experiments/reliability \\
      [--runs 50] [--overlaps 0.1 0.2 0.3] [--repeat 0.05] [--gold 0 20]

Three labellers share 200 pairs as in experiments/reliability: two who never err and one who
answers wrongly with probability 0.4 (B-Pref's `mistake` teacher), taking the pairs in turn, a
share of them asked again of a second labeller (`--overlaps`) or of the same one (`--repeat`), and
`--gold` pairs of known truth asked of everyone. The reward model, one more rater, is confident
(P[right] at least 0.1 from 0.5) on a share of the pairs and wrong on a share of those: `--measure
OUT` reads both from the stores of that experiment's finished runs (each pair first asked, against
its segments' true returns), or `--model-confident` and `--model-eps` set them. Per setting, over
`--runs` simulated runs: how often the careless labeller's 90% interval lies wholly above both
careful labellers' (singled out, the experiment's declared test) and covers 0.4.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from reliability_experiment import TRUE_EPS, judge

from rune.reliability import MODEL_MARGIN, estimate
from rune.store import Store
from teachers.simulated_crowd import simulate


def measure_model(out: Path) -> tuple[float, float, int]:
    """(share of pairs the model was confident on, its error rate there, pairs read) over `out`'s stores."""
    confident = wrong = total = 0
    for path in sorted(out.glob("*/*/*/store.sqlite")):
        with Store.open(path.parent, create=False) as store:
            for item in store.labelled_queries(store.runs()[0].id):  # each pair as first asked
                pref = item.query.mean_pref
                r0, r1 = (
                    store.get_segment(i).true_return for i in (item.query.segment0_id, item.query.segment1_id)
                )
                if math.isnan(pref) or r0 == r1:  # asked before any model; a tie has no truth
                    continue
                total += 1
                if abs(pref - 0.5) >= MODEL_MARGIN:
                    confident += 1
                    wrong += (pref > 0.5) != (r1 > r0)
    if total == 0 or confident == 0:
        raise SystemExit(f"{out} holds no finished run's store with the model's predictions")
    return confident / total, wrong / confident, total


def power(
    runs: int, pairs: int, overlap: float, repeat: float, gold: int, model_confident: float, model_eps: float
) -> tuple[float, float]:
    """(share of runs singling out the careless labeller, share whose interval covers 0.4)."""
    singled = covered = 0
    for seed in range(runs):
        rng = np.random.default_rng(seed)
        records = simulate(TRUE_EPS, pairs, rng, overlap, repeat, gold, model_eps, model_confident)
        result = estimate(records, np.random.default_rng(seed))
        verdict = judge([result.get(name) for name in TRUE_EPS])
        if verdict is not None:
            singled += verdict[0]
            covered += verdict[1]
    return singled / runs, covered / runs


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--measure", type=Path, help="read the model's figures from this experiment's stores")
    parser.add_argument("--model-confident", type=float, default=0.55)
    parser.add_argument("--model-eps", type=float, default=0.22)
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--pairs", type=int, default=200)
    parser.add_argument("--overlaps", type=float, nargs="+", default=[0.1, 0.2, 0.3])
    parser.add_argument("--repeat", type=float, default=0.05)
    parser.add_argument("--gold", type=int, nargs="+", default=[0])
    args = parser.parse_args(argv)
    confident, model_eps = args.model_confident, args.model_eps
    if args.measure is not None:
        confident, model_eps, total = measure_model(args.measure)
        print(
            f"the reward model, over {total} pairs of {args.measure}: confident on {confident:.2f}, "
            f"wrong on {model_eps:.2f} of those"
        )
    print(f"\n{args.runs} simulated runs a row, {args.pairs} pairs, repeats {args.repeat}\n")
    print("| overlap | gold | singled out | interval covers 0.4 |")
    print("| ---: | ---: | ---: | ---: |")
    for gold in args.gold:
        for overlap in args.overlaps:
            singled, covered = power(args.runs, args.pairs, overlap, args.repeat, gold, confident, model_eps)
            print(f"| {overlap:.2f} | {gold} | {singled:.2f} | {covered:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
