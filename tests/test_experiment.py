"""`rune experiment`: a tiny grid end to end on local workers and on Ray, resumability, the summary maths."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import pytest

from rune.config import TrainConfig
from rune.experiment import (
    Cell,
    CellResult,
    ExperimentConfig,
    RayClusterError,
    cell_state,
    check_fits,
    experiment_main,
    grid,
    mean_std,
    read_metrics,
    summary_table,
)
from rune.store import Store

TINY = TrainConfig(
    steps=400, seed_steps=64, unsup_steps=136, session_interval=100, session_size=5, segment_length=10,
    max_episode_steps=50, eval_every=200, eval_episodes=1, checkpoint_every=200, ensemble_size=2,
    epic_samples=0, threads=1,
)  # fmt: skip
TINY = dataclasses.replace(TINY, sac=dataclasses.replace(TINY.sac, hidden=32, batch_size=64))


def _grid(out: Path, **options: object) -> ExperimentConfig:
    defaults: dict[str, object] = {
        "out": out, "tasks": ("reach-v3",), "methods": ("rune", "pebble"), "feedback": (15,), "seeds": (0,),
        "base": TINY, "workers": 2,
    }  # fmt: skip
    return ExperimentConfig(**{**defaults, **options})  # type: ignore[arg-type]


RUNNERS = [
    pytest.param(None, id="local-workers"),
    pytest.param(
        "local",
        id="ray",
        marks=pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed"),
    ),
]
"""Where the cells run: `--ray-address` unset (spawned local workers), or a local Ray instance."""


@pytest.mark.parametrize("ray_address", RUNNERS)
def test_two_cell_grid_runs_then_skips_finished_cells(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], ray_address: str | None
) -> None:
    config = _grid(tmp_path, ray_address=ray_address)
    assert experiment_main(config) == 0
    first = capsys.readouterr().out
    assert "2 runs to train" in first
    for method in ("rune", "pebble"):
        run_dir = tmp_path / "reach-v3" / f"{method}-f15-s0"
        assert "\n400,eval/success_rate," in (run_dir / "metrics.csv").read_text()
        assert cell_state(run_dir) == "finished"
    summary = (tmp_path / "summary.md").read_text()
    assert "| reach-v3 | 15 | PEBBLE + RUNE |" in summary and "| reach-v3 | 15 | PEBBLE |" in summary
    assert "1/1 |" in summary and "![reach-v3-f15](curves/reach-v3-f15.png)" in summary
    assert (tmp_path / "curves" / "reach-v3-f15.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert experiment_main(config) == 0
    assert "0 runs to train, 2 already finished" in capsys.readouterr().out


def test_a_failing_cell_on_ray_is_reported_and_summarised_as_unfinished(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("ray")
    run_dir = tmp_path / "reach-v3" / "pebble-f15-s0"
    with Store.open(run_dir) as store:
        store.create_run(run_dir.name, {})
    (run_dir / "checkpoint.pt").write_bytes(b"not a checkpoint")  # so the cell resumes, and fails
    assert experiment_main(_grid(tmp_path, methods=("pebble",), ray_address="local")) == 1
    out, err = capsys.readouterr()
    assert "[1/1] reach-v3/pebble-f15-s0 failed: " in out
    assert "| reach-v3 | 15 | PEBBLE | – | – | 0/1 |" in out
    assert "1 runs failed" in err


def test_grid_cells_name_their_run_directories() -> None:
    config = _grid(Path("out"), algos=("sac", "ppo"), methods=("rune", "icm"), seeds=(0, 1))
    cells = grid(config)
    # PrefPPO runs rune and pebble only: its icm cells are left out.
    assert len(cells) == 6
    assert Cell("reach-v3", "ppo", "rune", 15, 1).run_dir(Path("out")) == Path("out/reach-v3/ppo-rune-f15-s1")
    assert {c.label for c in cells} == {"PEBBLE + RUNE", "PEBBLE + ICM", "PrefPPO + RUNE"}


def test_cell_state_tells_finished_resumable_and_lost_runs_apart(tmp_path: Path) -> None:
    run_dir = tmp_path / "rune-f15-s0"
    assert cell_state(run_dir) == "new"
    with Store.open(run_dir) as store:
        store.create_run(run_dir.name, {})
        assert cell_state(run_dir) == "restart"  # died before its first checkpoint
        (run_dir / "checkpoint.pt").touch()
        assert cell_state(run_dir) == "resume"
        store.set_run_status(run_dir.name, "finished")
        assert cell_state(run_dir) == "finished"


def test_summary_is_mean_and_sample_std_of_final_success_over_finished_seeds(tmp_path: Path) -> None:
    def result(seed: int, final: float, finished: bool = True) -> CellResult:
        metrics = {"eval/success_rate": {100: 0.0, 200: final}, "eval/return": {200: 10.0 * seed}}
        return CellResult(Cell("door-close-v3", "sac", "rune", 1000, seed), finished, metrics)

    table = summary_table([result(0, 0.5), result(1, 1.0), result(2, 0.0, finished=False)])
    assert "| door-close-v3 | 1000 | PEBBLE + RUNE | 0.75 ± 0.35 | 5 ± 7 | 2/3 |" in table
    assert mean_std([2.0]) == (2.0, 0.0)
    csv = tmp_path / "metrics.csv"
    csv.write_text("step,name,value\n10,train/success,False\n20,eval/return,1.5\n20,eval/return,2.5\n")
    assert read_metrics(csv) == {"train/success": {10: 0.0}, "eval/return": {20: 2.5}}


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"tasks": ("door-clsoe-v3",)}, "door-close-v3"),
        ({"base": dataclasses.replace(TINY, seed=3)}, "--base.seed is set per cell: use --seeds"),
        ({"base": dataclasses.replace(TINY, session_size=0)}, "--session-size must be positive"),
        ({"workers": 0}, "--workers"),
    ],
)
def test_bad_grids_fail_before_training_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], options: dict[str, object], message: str
) -> None:
    assert experiment_main(_grid(tmp_path, **options)) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "reach-v3").exists()


def test_missing_ray_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None if name == "ray" else find_spec(name))
    assert experiment_main(_grid(tmp_path, ray_address="local")) == 2
    assert "pip install 'rune-hitl[ray]'" in capsys.readouterr().err


def test_a_run_no_ray_node_can_hold_is_refused_rather_than_left_pending() -> None:
    check_fits({"CPU": 2.0, "GPU": 0.0}, [{"CPU": 1.0}, {"CPU": 2.0}])
    check_fits({"CPU": 1.0, "GPU": 1.0}, [{"CPU": 8.0}, {"CPU": 1.0, "GPU": 1.0}])
    with pytest.raises(RayClusterError, match=r"4 CPU, which no node .*the largest: 2 CPU, 0 GPU"):
        check_fits({"CPU": 4.0, "GPU": 0.0}, [{"CPU": 2.0}])
    with pytest.raises(RayClusterError, match=r"give --base.device cpu$"):
        check_fits({"CPU": 1.0, "GPU": 1.0}, [{"CPU": 2.0}])
