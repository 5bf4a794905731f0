"""`--resume` as a user types it, and every damaged run file as one line that says what to do.

The runs here are trained in this process through the console script's `main`, as `rune train`
would train them, so each case costs a resume, not an interpreter start.
"""

from __future__ import annotations

import json
import shutil
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from test_faults import TINY

from app.cli import main
from rune import metrics
from rune.experiment import read_metrics
from rune.families import open_task
from rune.store import Store

CELL = "rune-f20-s0"
"""The trained run's directory: `rune experiment`'s cell of reach-v3, rune, 20 labels, seed 0."""


def _rune(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """Run `rune ARGS` here; its exit status and what it printed on stderr."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as end:
        main(list(args))
    return int(end.value.code or 0), capsys.readouterr().err


def _run(run_dir: Path) -> tuple[str, str | None]:
    with Store.open(run_dir) as store:
        run = store.runs()[0]
        return run.status, run.last_error


@pytest.fixture(autouse=True)
def _threads() -> Iterator[None]:
    yield
    torch.set_num_threads(2)  # a run sets its own `--threads`; give the next tests conftest's


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny finished run of 300 steps, named as `rune experiment` names its cell."""
    run_dir = tmp_path_factory.mktemp("trained") / CELL
    with pytest.raises(SystemExit) as end:
        main(["train", *TINY, "--steps", "300", "--run-dir", str(run_dir)])
    assert end.value.code == 0
    torch.set_num_threads(2)
    return run_dir


@pytest.fixture
def run_dir(trained: Path, tmp_path: Path) -> Path:
    """A copy of the trained run, as a killed trainer leaves it (status `running`)."""
    copy = tmp_path / CELL
    shutil.copytree(trained, copy)
    with Store.open(copy) as store:
        store.set_run_status(CELL, "running")
    return copy


# What --resume reads.


def test_resume_with_only_the_run_dir_continues_the_stored_run(
    run_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = _rune(capsys, "train", "--resume", "--run-dir", str(run_dir), "--threads", "1")
    assert code == 0, err
    assert _run(run_dir) == ("finished", None)


def test_resume_refuses_options_that_differ_from_the_stored_run_and_leaves_it_as_it_was(
    run_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["train", "--resume", "--run-dir", str(run_dir), "--sac.hidden", "64", "--steps", "200"]
    code, err = _rune(capsys, *args, "--seed", "0", "--no-progress")  # as stored, and safe: not named
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "--sac.hidden 32, not 64" in err and "--steps 300, not 200" in err, err  # longer, never shorter
    assert "--seed" not in err and "--no-progress" not in err and "new --run-dir" in err, err
    assert _run(run_dir) == ("running", None)


def _evaluations(run_dir: Path) -> dict[int, float]:
    return read_metrics(run_dir / "metrics.csv")[metrics.EVAL_RETURN]


def test_a_finished_run_trains_on_to_more_steps_on_the_grid_of_one_run_of_that_length(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    longer = tmp_path / "longer" / CELL
    shutil.copytree(trained, longer)
    code, err = _rune(capsys, "train", "--resume", "--run-dir", str(longer), "--steps", "700")
    assert code == 0, err
    # Through its feedback sessions to the new end, evaluated where one run of 700 steps is (its
    # own end's evaluation, at 300, did not move the grid), with its buffer grown to hold them all.
    assert set(_evaluations(longer)) == {300, 350, 700}
    with np.load(longer / "buffer.npz") as buffer:
        assert buffer["counters"][1] == 700
        # The first episode after the resume (episode 4: three ran, the fourth was cut off at the
        # checkpoint) is placed by the fifth reset of the run's generator, not by its first again.
        placed = {e: buffer[f"task_{e}_target_pos"] for e in range(7) if f"task_{e}_target_pos" in buffer}
    with open_task("reach-v3", seed=0, max_episode_steps=100) as fresh:
        resets = [(fresh.reset(), fresh.task_state)[1] for _ in range(5)]
    assert resets[0] is not None and resets[4] is not None
    np.testing.assert_array_equal(placed[0], resets[0].target_pos)
    np.testing.assert_array_equal(placed[4], resets[4].target_pos)
    assert not np.array_equal(placed[4], placed[0])
    with Store.open(longer) as store:
        run = store.runs()[0]
        assert (run.status, run.config["steps"]) == ("finished", 700)
        assert [e.message for e in store.events(CELL, "extended")] == [
            "trained on to 700 steps (started for 300)"
        ]
        assert store.count_labels(CELL) > 0  # the sessions after pre-training asked and learned


def test_a_grid_trains_its_finished_cells_on_to_a_longer_base(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "grid"
    shutil.copytree(trained, out / "reach-v3" / CELL)
    per_cell = {"--task", "reach-v3", "--feedback", "20", "--teacher", "oracle"}
    base = [a.replace("--", "--base.", 1) for a in TINY if a not in per_cell]
    grid = ["experiment", "--out", str(out), "--tasks", "reach-v3", "--methods", "rune", "--feedback", "20"]
    code, err = _rune(capsys, *grid, "--seeds", "0", *base, "--base.steps", "300")
    assert code == 0 and max(_evaluations(out / "reach-v3" / CELL)) == 300, err  # finished as it is
    code, err = _rune(capsys, *grid, "--seeds", "0", *base, "--base.steps", "500")
    assert code == 0, err
    assert max(_evaluations(out / "reach-v3" / CELL)) == 500


def test_experiment_resume_refuses_a_changed_base_before_training_anything(
    trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "grid"
    cell = out / "reach-v3" / CELL
    shutil.copytree(trained, cell)
    with Store.open(cell) as store:
        store.set_run_status(CELL, "running")  # killed midway: the grid resumes it
    per_cell = {"--task", "reach-v3", "--feedback", "20", "--teacher", "oracle"}  # the grid's, the default
    base = [a.replace("--", "--base.", 1) for a in TINY if a not in per_cell]
    grid = ["experiment", "--out", str(out), "--tasks", "reach-v3", "--methods", "rune", "--feedback", "20"]
    grid += ["--seeds", "0", *base]
    start = time.monotonic()
    code, err = _rune(capsys, *grid, "--base.sac.hidden", "64")
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "--base.sac.hidden 32, not 64" in err and CELL in err, err
    assert time.monotonic() - start < 10  # refused before any worker started
    with Store.open(cell) as store:
        assert store.runs()[0].status == "running"


# Damaged run files.


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _empty(path: Path) -> None:
    path.write_bytes(b"")


def _stored_config(run_dir: Path, text: str) -> None:
    with sqlite3.connect(run_dir / "store.sqlite") as conn:
        conn.execute("UPDATE runs SET config = ?", [text])
    conn.close()


def _config_text(run_dir: Path) -> str:
    with sqlite3.connect(run_dir / "store.sqlite") as conn:
        [(text,)] = conn.execute("SELECT config FROM runs").fetchall()
    conn.close()
    return str(text)


def _checkpoint_not_a_mapping(path: Path) -> None:
    torch.save([1, 2, 3], path)


def _checkpoint_missing_a_field(path: Path) -> None:
    state = torch.load(path, weights_only=True)
    del state["agent"]
    torch.save(state, path)


def _checkpoint_wrong_shapes(path: Path) -> None:
    state = torch.load(path, weights_only=True)
    state["ensemble"]["net"] = {key: torch.zeros(1) for key in state["ensemble"]["net"]}
    torch.save(state, path)


def _buffer_wrong_shapes(path: Path) -> None:
    with np.load(path) as data:
        arrays = dict(data)
    arrays["obs"] = arrays["obs"][:, :3]
    np.savez(path, **arrays)


def _buffer_without_counters(path: Path) -> None:
    with np.load(path) as data:
        arrays = {key: data[key] for key in data.files if key != "counters"}
    np.savez(path, **arrays)


def _store_of_something_else(path: Path) -> None:
    path.unlink()
    with sqlite3.connect(path) as conn:
        conn.execute("CREATE TABLE notes (text)")
    conn.close()


Damage = Callable[[Path], None]

DAMAGED: dict[str, tuple[str, Damage]] = {
    "checkpoint-truncated": ("checkpoint.pt", _truncate),
    "checkpoint-empty": ("checkpoint.pt", _empty),
    "checkpoint-not-a-mapping": ("checkpoint.pt", _checkpoint_not_a_mapping),
    "checkpoint-missing-a-field": ("checkpoint.pt", _checkpoint_missing_a_field),
    "checkpoint-wrong-shapes": ("checkpoint.pt", _checkpoint_wrong_shapes),
    "buffer-truncated": ("buffer.npz", _truncate),
    "buffer-empty": ("buffer.npz", _empty),
    "buffer-wrong-shapes": ("buffer.npz", _buffer_wrong_shapes),
    "buffer-without-counters": ("buffer.npz", _buffer_without_counters),
    "config-truncated": ("config", lambda d: _stored_config(d, _config_text(d)[:40])),
    "config-empty": ("config", lambda d: _stored_config(d, "")),
    "config-a-list": ("config", lambda d: _stored_config(d, "[1, 2]")),
    "config-wrong-types": ("config", lambda d: _stored_config(d, json.dumps({"steps": "many"}))),
    "store-truncated": ("store.sqlite", _truncate),
    "store-empty": ("store.sqlite", _empty),
    "store-of-something-else": ("store.sqlite", _store_of_something_else),
}
"""What is damaged, in which file, and how."""

REMEDIES = ("new --run-dir", "restore it from a copy", "point at a run directory")


def _damage(run_dir: Path, case: str) -> str:
    """Damage the run's file as `case` says; the name the message must give."""
    name, damage = DAMAGED[case]
    if name == "config":
        damage(run_dir)
        return "store.sqlite"
    damage(run_dir / name)
    return name


def _status_unless_damaged(run_dir: Path, name: str) -> None:
    """A refused resume leaves the run's status alone (where the store can still be read)."""
    if name != "store.sqlite":
        with sqlite3.connect(run_dir / "store.sqlite") as conn:
            assert conn.execute("SELECT status FROM runs").fetchall() == [("running",)]
        conn.close()


@pytest.mark.parametrize("case", DAMAGED)
def test_a_damaged_run_file_under_train_resume_is_one_line(
    run_dir: Path, capsys: pytest.CaptureFixture[str], case: str
) -> None:
    name = _damage(run_dir, case)
    code, err = _rune(capsys, "train", "--resume", "--run-dir", str(run_dir))
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert name in err and any(remedy in err for remedy in REMEDIES), err
    _status_unless_damaged(run_dir, name)


@pytest.mark.parametrize("case", [c for c, (f, _) in DAMAGED.items() if f in ("config", "store.sqlite")])
def test_a_damaged_store_under_serve_resume_is_one_line(
    run_dir: Path, capsys: pytest.CaptureFixture[str], case: str
) -> None:
    name = _damage(run_dir, case)
    code, err = _rune(capsys, "serve", "--resume", "--run-dir", str(run_dir), "--port", "0")
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert name in err and any(remedy in err for remedy in REMEDIES), err
    _status_unless_damaged(run_dir, name)


@pytest.mark.parametrize("case", [c for c, (f, _) in DAMAGED.items() if f in ("checkpoint.pt", "buffer.npz")])
def test_a_damaged_checkpoint_under_serve_resume_is_one_line_for_the_trainer_to_report(
    run_dir: Path, case: str
) -> None:
    """`rune serve` settles the run, then its trainer child trains it and reports this line."""
    from app.config import ServeConfig
    from app.server import prepare
    from rune.config import TeacherConfig, TrainConfig, one_line
    from rune.train import CheckpointError, run_training
    from teachers import labeller_for

    name = _damage(run_dir, case)
    given = TrainConfig(run_dir=run_dir, resume=True, teacher=TeacherConfig("human"))
    served = prepare(ServeConfig(port=0, train=given))
    with pytest.raises(CheckpointError) as refused:
        run_training(served.train, labeller_for)
    line = one_line(refused.value)
    assert len(line.splitlines()) == 1 and name in line and any(r in line for r in REMEDIES), line
    _status_unless_damaged(run_dir, name)
    assert _run(run_dir) == ("running", line)  # the run's last error, for the Run tab


# Stopping.


def test_sigterm_ends_train_with_a_checkpoint_and_says_how_to_continue(tmp_path: Path) -> None:
    import signal

    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "app", "train", *TINY, "--steps", "100000", "--run-dir", str(run_dir)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "checkpoint.pt").exists() and time.monotonic() < deadline:
            assert process.poll() is None
            time.sleep(0.1)
        time.sleep(1.0)  # past the first checkpoint, at step 0
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=60)
    finally:
        process.kill()
        process.wait()
    assert process.returncode == 128 + signal.SIGTERM, err
    assert len(err.splitlines()) == 1 and "continue with --resume" in err, err
    steps = torch.load(run_dir / "checkpoint.pt", weights_only=True)["progress"]["env_step"]
    assert steps > 0 and f"step {steps}" in err
    assert _run(run_dir) == ("paused", None)
