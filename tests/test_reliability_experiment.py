"""The reliability experiment's verdicts (`bench/reliability_experiment.py`): the declared
comparison, judged only on finished arms, and arms that were not run left out rather than shown as
numbers."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from reliability_experiment import verdicts


def test_weight_is_judged_against_excluded_on_the_means_of_every_seed() -> None:
    lines = verdicts({"excluded": [1.0, 0.9, 1.0], "weight": [1.0, 0.8, 1.0]}, [True] * 6, [True] * 6, 3)
    assert lines[-1].startswith("- `weight` mean final success 0.933 >= `excluded`")
    assert lines[-1].endswith("0.967: not met")
    lines = verdicts({"excluded": [0.5, 0.5, 0.5], "weight": [0.5, 0.6, 0.5]}, [], [], 3)
    assert lines[-1].endswith("0.500: met")


def test_an_unfinished_arm_gives_no_verdict_and_an_unrun_one_is_left_out() -> None:
    lines = verdicts({"excluded": [1.0, 0.9], "weight": [1.0, 0.8, 1.0], "off": [0.4, 0.2, 1.0]}, [], [], 3)
    assert "not yet (runs unfinished)" in lines[-1]
    assert "`off` 0.533" in lines[-1]
    assert "`excluded` (the careful labellers' labels alone) unfinished" in lines[-1]
    assert "`careful`" not in lines[-1] and "`model`" not in lines[-1] and "nan" not in lines[-1]
