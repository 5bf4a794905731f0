"""`rune experiment`: a tiny grid end to end on local workers and on Ray, resumability, the summary maths."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rune.config import Method, TrainConfig
from rune.experiment import (
    TECHNIQUES,
    Cell,
    CellResult,
    ExperimentConfig,
    RayClusterError,
    base_uses,
    cell_config,
    cell_state,
    check_fits,
    experiment_main,
    grid,
    mean_std,
    read_metrics,
    seeds_on_disk,
    smallest_budgets,
    summary_table,
    write_summary,
)
from rune.rundir import config_record
from rune.store import Store
from teachers import labeller_for

TINY = TrainConfig(
    steps=400, seed_steps=64, unsup_steps=136, session_interval=100, session_size=5, segment_length=10,
    max_episode_steps=50, eval_every=100, eval_episodes=1, checkpoint_every=200, ensemble_size=2,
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
    assert experiment_main(config, labeller_for) == 0
    first = capsys.readouterr().out
    assert "2 runs to train" in first
    for method in ("rune", "pebble"):
        run_dir = tmp_path / "reach-v3" / f"{method}-f15-s0"
        assert "\n400,eval/success_rate," in (run_dir / "metrics.csv").read_text()
        assert cell_state(run_dir) == "finished"
    summary = (tmp_path / "summary.md").read_text()
    assert "| reach-v3 | 15 | PEBBLE + RUNE |" in summary and "| reach-v3 | 15 | PEBBLE |" in summary
    assert "1/1 |" in summary and "![reach-v3-f15](curves/reach-v3-f15.png)" in summary
    assert "Every run also has" not in summary  # no technique in --base
    ran_with = next(line for line in summary.splitlines() if line.startswith("Ran with preset `none`, "))
    assert "metaworld 3.1.1" in ran_with and "mujoco 3.3.0" in ran_with and "torch 2." in ran_with
    assert (tmp_path / "curves" / "reach-v3-f15.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert experiment_main(config, labeller_for) == 0
    assert "0 runs to train, 2 already finished" in capsys.readouterr().out


def test_a_failing_cell_on_ray_is_reported_and_summarised_as_unfinished(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("ray")
    run_dir = tmp_path / "reach-v3" / "pebble-f15-s0"
    config = _grid(tmp_path, methods=("pebble",), ray_address="local")
    with Store.open(run_dir) as store:
        store.create_run(run_dir.name, config_record(cell_config(config, grid(config)[0], resume=False)))
    (run_dir / "checkpoint.pt").write_bytes(b"not a checkpoint")  # so the cell resumes, and fails
    assert experiment_main(config, labeller_for) == 1
    out, err = capsys.readouterr()
    assert "[1/1] reach-v3/pebble-f15-s0 failed: " in out
    assert "| reach-v3 | 15 | PEBBLE | – | – | – | 0/1 |" in out
    assert "1 runs failed" in err


def test_grid_cells_name_their_run_directories() -> None:
    config = _grid(Path("out"), algos=("sac", "ppo"), methods=("rune", "icm"), seeds=(0, 1))
    cells = grid(config)
    # PrefPPO runs rune and pebble only: its icm cells are left out.
    assert len(cells) == 6
    assert Cell("reach-v3", "ppo", "rune", 15, 1).run_dir(Path("out")) == Path("out/reach-v3/ppo-rune-f15-s1")
    assert {c.label for c in cells} == {"PEBBLE + RUNE", "PEBBLE + ICM", "PrefPPO + RUNE"}
    # A family's prefix is no folder separator, and a colon is no part of a file name on Windows.
    own = Cell("module:examples.two_link_arm:TwoLinkArm", "sac", "rune", 15, 0).run_dir(Path("out"))
    assert own == Path("out/module-examples.two_link_arm-TwoLinkArm/rune-f15-s0")
    hopper = Cell("gym:Hopper-v5", "sac", "task-reward", 15, 0).run_dir(Path("out"))
    assert hopper == Path("out/gym-Hopper-v5/task-reward-f15-s0")


def test_variants_add_their_techniques_to_every_method() -> None:
    config = _grid(Path("out"), methods=("rune",), variants=("none", "pseudo-labels+policy-aligned"))
    plain, combined = grid(config)
    assert plain.run_dir(Path("out")) == Path("out/reach-v3/rune-f15-s0")  # as before variants existed
    assert combined.run_dir(Path("out")) == Path("out/reach-v3/rune+policy-aligned+pseudo-labels-f15-s0")
    assert combined.label == "PEBBLE + RUNE + policy-aligned + pseudo-labels"
    run = cell_config(config, combined, resume=False)
    assert (run.selector, run.pseudo_labels, run.hybrid_replay, run.augment) == (
        "policy-aligned",
        True,
        0,
        "none",
    )
    assert cell_config(config, plain, resume=False).selector == TINY.selector
    assert base_uses(run, TECHNIQUES["policy-aligned"]) and not base_uses(run, TECHNIQUES["crop"])
    # Two spellings of one variant are one variant.
    assert len(grid(dataclasses.replace(config, variants=("crop+hybrid-replay", "hybrid-replay+crop")))) == 1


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


def test_a_grid_run_a_seed_per_command_is_summarised_whole(tmp_path: Path) -> None:
    # Seeds 0 and 3 ran earlier (one command each); this command runs seed 1. Other folders of the
    # out directory are not the grid's cells.
    config = _grid(tmp_path, methods=("rune",), seeds=(1,))
    task = tmp_path / "reach-v3"
    for name in ["rune-f15-s0", "rune-f15-s3", "pebble-f15-s2", "rune-f30-s4", "rune-f15-sx"]:
        (task / name).mkdir(parents=True)
    (task / "rune-f15-s5").write_text("not a run directory")
    assert seeds_on_disk(config) == (0, 1, 3)
    assert "| reach-v3 | 15 | PEBBLE + RUNE | – | – | – | 0/3 |" in write_summary(config)


def test_summary_follows_the_results_protocol_on_a_synthetic_metrics_file(tmp_path: Path) -> None:
    # Evaluations every 100 steps; the last three of seed s are 0.2, 0.4 and x_s (x = 0.3, 0.9).
    def metrics_csv(seed: int, last: float) -> Path:
        rows = ["step,name,value"]
        for step, success in [(100, 1.0), (200, 0.0), (300, 0.2), (400, 0.4), (500, last)]:
            rows += [f"{step},eval/success_rate,{success}", f"{step},eval/return,{10 * success + seed}"]
        # Training episodes end every 50 steps; only those after step 200 are in the span.
        rows += [f"{step},train/success,{step % 100 == 0}" for step in range(50, 501, 50)]
        path = tmp_path / f"s{seed}.csv"
        path.write_text("\n".join(rows) + "\n")
        return path

    def result(seed: int, last: float, finished: bool = True) -> CellResult:
        metrics = read_metrics(metrics_csv(seed, last))
        return CellResult(Cell("door-close-v3", "sac", "rune", 500, seed), finished, metrics)

    first, second = result(0, 0.3).final, result(1, 0.9).final
    assert first is not None and second is not None
    assert first.success == pytest.approx((0.2 + 0.4 + 0.3) / 3)
    assert second.success == pytest.approx((0.2 + 0.4 + 0.9) / 3)
    assert first.ret == pytest.approx(10 * 0.3)  # mean of 2, 4 and 3
    assert first.train_success == pytest.approx(3 / 6)  # steps 250..500: 300, 400, 500 succeeded
    assert result(2, 1.0, finished=False).final is None
    short = CellResult(
        Cell("door-close-v3", "sac", "rune", 500, 3), True, {"eval/success_rate": {1: 1.0, 2: 1.0}}
    )
    assert short.final is None  # fewer than three evaluations: no final result

    table = summary_table([result(0, 0.3), result(1, 0.9), result(2, 0.0, finished=False)])
    # success 0.30 and 0.50: mean 0.40, sample std 0.14; return 3 and 6: 4.5 ± 2.1
    assert "| door-close-v3 | 500 | PEBBLE + RUNE | 0.40 ± 0.14 | 0.50 ± 0.00 | 4 ± 2 | 2/3 |" in table
    assert mean_std([2.0]) == (2.0, 0.0)

    def run(method: Method, budget: int, seed: int, *last: float, finished: bool = True) -> CellResult:
        evaluations = {"eval/success_rate": dict(enumerate(last))}
        return CellResult(Cell("door-close-v3", "sac", method, budget, seed), finished, evaluations)

    budgets = smallest_budgets(
        [
            run("rune", 50, 0, 1, 1, 1), run("rune", 50, 1, 1, 1, 0.6),
            run("rune", 100, 0, 1, 1, 0.9), run("rune", 100, 1, 1, 0.9, 1),
            run("rune", 200, 0, 1, 1, 1, finished=False), run("pebble", 50, 0, 0, 0, 0),
        ]
    )  # fmt: skip
    # RUNE: one seed of 50 short of 0.9 (0.87), both of 100 at 0.97; 200 still running.
    assert "| door-close-v3 | PEBBLE + RUNE | 100 | 50, 100 |" in budgets
    assert "| door-close-v3 | PEBBLE | none | 50 |" in budgets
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
        ({"variants": ("none", "crop+crops")}, "--variants 'crop+crops': unknown technique 'crops'"),
        ({"variants": ("crop+crop",)}, "a technique named twice"),
    ],
)
def test_bad_grids_fail_before_training_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], options: dict[str, object], message: str
) -> None:
    assert experiment_main(_grid(tmp_path, **options), labeller_for) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "reach-v3").exists()


def test_missing_ray_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None if name == "ray" else find_spec(name))
    assert experiment_main(_grid(tmp_path, ray_address="local"), labeller_for) == 2
    assert "pip install 'rune-hitl[ray]'" in capsys.readouterr().err


def test_a_run_no_ray_node_can_hold_is_refused_rather_than_left_pending() -> None:
    check_fits({"CPU": 2.0, "GPU": 0.0}, [{"CPU": 1.0}, {"CPU": 2.0}])
    check_fits({"CPU": 1.0, "GPU": 1.0}, [{"CPU": 8.0}, {"CPU": 1.0, "GPU": 1.0}])
    with pytest.raises(RayClusterError, match=r"4 CPU, which no node .*the largest: 2 CPU, 0 GPU"):
        check_fits({"CPU": 4.0, "GPU": 0.0}, [{"CPU": 2.0}])
    with pytest.raises(RayClusterError, match=r"give --base.device cpu$"):
        check_fits({"CPU": 1.0, "GPU": 1.0}, [{"CPU": 2.0}])


KILL_GRID = [
    "experiment", "--tasks", "reach-v3", "--methods", "pebble", "--feedback", "15", "--seeds", "0",
    "--workers", "1", "--base.steps", "20000", "--base.seed-steps", "64", "--base.unsup-steps", "136",
    "--base.session-interval", "100", "--base.session-size", "5", "--base.segment-length", "10",
    "--base.max-episode-steps", "50", "--base.eval-every", "10000", "--base.eval-episodes", "1",
    "--base.checkpoint-every", "200", "--base.ensemble-size", "2", "--base.epic-samples", "0",
    "--base.threads", "1", "--base.sac.hidden", "32", "--base.sac.batch-size", "64",
]  # fmt: skip
"""A grid of one cell far longer than a test: it is only ever stopped."""


def _start_grid(out: Path) -> tuple[subprocess.Popen[bytes], Path, int]:
    """The grid, in a process group of its own (as a terminal runs it), once its cell has
    checkpointed: the process, the cell's directory and its worker's pid. What it and its worker
    print goes to OUT/grid.err (a file: an unread pipe could fill and block them)."""
    out.mkdir(parents=True, exist_ok=True)
    with (out / "grid.err").open("wb") as err:
        grid_process = subprocess.Popen(
            [sys.executable, "-m", "app", *KILL_GRID, "--out", str(out)],
            stdout=subprocess.DEVNULL,
            stderr=err,
            start_new_session=True,
            # A shell's background job ignores SIGINT, and its children inherit that.
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
    run_dir = out / "reach-v3" / "pebble-f15-s0"
    deadline = time.monotonic() + 120
    while not (run_dir / "checkpoint.pt").exists():
        assert time.monotonic() < deadline and grid_process.poll() is None, "the cell never checkpointed"
        time.sleep(0.2)
    return grid_process, run_dir, int((run_dir / "trainer.lock").read_text())


def _stops_with_a_checkpoint(worker: int, run_dir: Path) -> None:
    deadline = time.monotonic() + 30
    while _alive(worker):
        assert time.monotonic() < deadline, "the worker trains on after its grid was stopped"
        time.sleep(0.2)
    assert cell_state(run_dir) == "resume"
    with Store.open(run_dir) as store:
        assert store.runs()[0].status == "paused"


def test_a_killed_grid_leaves_no_worker_training_and_its_cell_resumes(tmp_path: Path) -> None:
    # A signal reaches the grid's process alone: its worker must notice, checkpoint and stop
    # rather than train on, unseen, with the run's lock.
    grid_process, run_dir, worker = _start_grid(tmp_path)
    grid_process.kill()
    grid_process.wait()
    _stops_with_a_checkpoint(worker, run_dir)


@pytest.mark.parametrize("to", ["grid", "group"])
def test_an_interrupted_grid_stops_its_cells_with_a_checkpoint_and_says_how_to_go_on(
    tmp_path: Path, to: str
) -> None:
    # `kill -INT` reaches the grid's process alone; Ctrl-C in a terminal reaches the whole group,
    # the worker too. Either way the grid returns once its cell has checkpointed, not when it ends.
    grid_process, run_dir, worker = _start_grid(tmp_path)
    if to == "grid":
        grid_process.send_signal(signal.SIGINT)
    else:
        os.killpg(grid_process.pid, signal.SIGINT)
    try:
        grid_process.wait(timeout=60)
    finally:
        grid_process.kill()
    err = (tmp_path / "grid.err").read_text()
    assert grid_process.returncode == 130, err
    assert "run the same command again to continue" in err and "Traceback" not in err, err
    _stops_with_a_checkpoint(worker, run_dir)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as stat:  # a zombie has exited: it waits only for its reaping
        return stat.read().split(") ")[-1][0] != "Z"
