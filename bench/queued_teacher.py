"""Headless runs whose scripted teacher works through the queue as a person does.

    .venv/bin/python bench/queued_teacher.py --per-look 1 -- RUNE EXPERIMENT OPTIONS

`rune experiment` with one change: each cell's teacher answers at most `--per-look` waiting pairs
each time the loop looks for labels (every 50 env steps on the continuous schedule), instead of
every waiting pair at once. With `--per-look 1` it gives a label every 50 steps, about the pace
of `rune serve`'s default run (190 pairs over 9.5k steps), so the queue stays between its marks
and each pair waits there for 4-10 labels, as it does for a person in the browser: pairs chosen
by an older reward model from older episodes, asked several at a time. The instant teacher asks
and answers about one pair a look.

The grid's options, summary and resumption are `rune experiment`'s.
"""

from __future__ import annotations

import argparse
import functools
import sys

import tyro

from rune.experiment import ExperimentConfig, experiment_main
from teachers import labeller_for


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-look", type=int, default=1, help="most pairs answered each look")
    parser.add_argument("experiment", nargs=argparse.REMAINDER, help="rune experiment's options, after --")
    args = parser.parse_args()
    options = args.experiment[1:] if args.experiment[:1] == ["--"] else args.experiment
    config = tyro.cli(ExperimentConfig, args=options)
    return experiment_main(config, functools.partial(labeller_for, most=args.per_look))


if __name__ == "__main__":
    sys.exit(main())
