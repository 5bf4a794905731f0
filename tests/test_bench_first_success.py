"""`bench/first_success.py` on hand-written metrics.csv files: the first solved episode, the split
by pre-training's end, the grid's label budget and the runs still going."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import first_success

from rune import metrics


def write_run(path: Path, solved_at: list[int], evaluations: list[float], every: int = 2500) -> None:
    """A run's metrics.csv: 500-step training episodes solved at `solved_at`, then evaluations."""
    path.mkdir(parents=True)
    steps = every * len(evaluations)
    with (path / "metrics.csv").open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["step", "name", "value"])
        for step in range(500, steps + 1, 500):
            out.writerow([step, metrics.TRAIN_SUCCESS, float(step in solved_at)])
        for i, success in enumerate(evaluations, 1):
            out.writerow([i * every, metrics.EVAL_SUCCESS, success])


def test_runs_split_by_a_solved_episode_before_pretraining_ends(tmp_path: Path) -> None:
    grid = tmp_path / "arm" / "door-close-v3"
    write_run(grid / "rune-f200-s0", [3000, 9000], [0.0, 0.0, 1.0, 1.0])
    write_run(grid / "rune-f200-s1", [7500], [0.0, 0.0, 0.0, 0.5])
    write_run(grid / "rune-f200-s2", [], [0.0, 0.0, 0.0, 0.0])
    write_run(grid / "rune-f100-s0", [1500], [1.0, 1.0, 1.0, 1.0])  # another budget
    write_run(grid / "rune-f200-s3", [1500], [1.0, 1.0])  # not yet at 10k
    write_run(tmp_path / "browser" / "seed-0", [5000], [0.0, 1.0, 1.0, 1.0])

    runs = first_success.find_runs([tmp_path / "arm", tmp_path / "browser"], steps=10_000, feedback=200)

    by_name = {Path(r.name).name: r for r in runs}
    assert sorted(by_name) == ["rune-f200-s0", "rune-f200-s1", "rune-f200-s2", "seed-0"]
    assert [by_name[n].first_solved for n in sorted(by_name)] == [3000, 7500, None, 5000]
    assert by_name["rune-f200-s0"].final == 2 / 3
    text = first_success.summary(runs, pretrained_by=5000)
    assert "| yes | 2 | 1 |" in text  # s0 (solved by 3000, ends at 0.67) and seed-0 (by 5000, ends at 1.00)
    assert "| no | 2 | 0 |" in text
    assert "| 3000 | 4 | 1 | 0.25 |" in text
    assert "never" in text
