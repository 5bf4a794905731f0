"""`rune train` under faults: crafted checkpoints, two trainers, a full disk, bad paths and numbers.

Each ends in one line that says what to do, no traceback, and nothing already stored is lost.
"""

from __future__ import annotations

import os
import pickle
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from rune.rundir import RunLock, RunLockedError
from rune.store import Store

TINY = [
    "--task", "reach-v3", "--teacher", "oracle", "--feedback", "20", "--steps", "700",
    "--seed-steps", "200", "--unsup-steps", "200", "--session-interval", "200", "--session-size", "10",
    "--segment-length", "10", "--max-episode-steps", "100", "--eval-every", "350", "--eval-episodes", "1",
    "--checkpoint-every", "10000", "--sac.hidden", "32", "--sac.batch-size", "64", "--ensemble-size", "2",
    "--no-progress", "--threads", "1", "--epic-samples", "0",
]  # fmt: skip


@pytest.fixture
def train(rune_cli: Callable[..., Any]) -> Callable[..., Any]:
    """`rune train` on the tiny run, in this process: what it printed and its exit status."""
    return lambda run_dir, *extra: rune_cli("train", *TINY, "--run-dir", str(run_dir), *extra)


def _one_line_error(result: Any, *words: str) -> None:
    assert result.returncode != 0, result.stdout
    assert "Traceback" not in result.stderr, result.stderr
    for word in words:
        assert word in result.stderr, result.stderr


def _status(run_dir: Path) -> str:
    with Store.open(run_dir) as store:
        run = store.runs()[0]
        return run.status


class _Exploit:
    """Unpickles into a call of `os.system`: what a crafted checkpoint would run."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return os.system, (f"touch {self.marker}",)


def test_a_crafted_checkpoint_is_refused_without_running_its_code(
    train: Callable[..., Any], tmp_path: Path
) -> None:
    run_dir = tmp_path / "run"
    assert train(run_dir, "--steps", "300").returncode == 0
    marker = tmp_path / "pwned"
    (run_dir / "checkpoint.pt").write_bytes(pickle.dumps({"progress": _Exploit(marker)}))
    result = train(run_dir, "--steps", "300", "--resume")
    _one_line_error(result, "cannot be read", "nothing of it was run", "new --run-dir")
    assert len(result.stderr.strip().splitlines()) == 1
    assert not marker.exists()


def test_resume_with_the_buffer_missing_says_so(train: Callable[..., Any], tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    assert train(run_dir, "--steps", "300").returncode == 0
    (run_dir / "buffer.npz").unlink()
    _one_line_error(train(run_dir, "--steps", "300", "--resume"), "buffer.npz is missing")


def test_a_second_trainer_on_one_run_is_refused_and_leaves_the_first_running(
    train: Callable[..., Any], tmp_path: Path
) -> None:
    run_dir = tmp_path / "run"
    first = subprocess.Popen(
        [sys.executable, "-m", "app", "train", *TINY, "--steps", "100000", "--run-dir", str(run_dir)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "checkpoint.pt").exists() and time.monotonic() < deadline:
            assert first.poll() is None, first.stderr.read() if first.stderr else ""
            time.sleep(0.2)
        second = train(run_dir, "--resume")
        _one_line_error(second, f"being trained by process {first.pid}")
        serve = subprocess.run(
            [sys.executable, "-m", "app", "serve", "--port", "0", "--resume", "--run-dir", str(run_dir)],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        _one_line_error(serve, f"being trained by process {first.pid}")
        assert first.poll() is None and _status(run_dir) == "running"
    finally:
        first.kill()
        first.wait()
    # The kernel dropped the dead trainer's lock: the file is left, but free without any clean-up.
    assert (run_dir / "trainer.lock").exists()
    with RunLock(run_dir):
        pass


def test_run_lock_names_its_holder_and_frees_on_release(tmp_path: Path) -> None:
    with RunLock(tmp_path), pytest.raises(RunLockedError, match=str(os.getpid())):
        RunLock(tmp_path).acquire()
    with RunLock(tmp_path):  # released: free again
        pass


def test_a_run_killed_before_its_first_checkpoint_starts_again_without_resume(
    train: Callable[..., Any], tmp_path: Path
) -> None:
    run_dir = tmp_path / "run"
    with Store.open(run_dir) as store:  # what a kill between creating the run and checkpointing leaves
        store.create_run(run_dir.name, {})
        store.set_run_status(run_dir.name, "running")
    assert not (run_dir / "checkpoint.pt").exists()
    result = train(run_dir, "--steps", "300")
    assert result.returncode == 0, result.stderr
    assert _status(run_dir) == "finished"


def test_checkpoints_come_by_wall_time_too(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "app", "train", *TINY, "--steps", "100000", "--checkpoint-minutes", "0.02",
         "--run-dir", str(run_dir)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "checkpoint.pt").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        first = (run_dir / "checkpoint.pt").stat().st_mtime_ns
        while (run_dir / "checkpoint.pt").stat().st_mtime_ns == first and time.monotonic() < deadline:
            time.sleep(0.1)
        assert (run_dir / "checkpoint.pt").stat().st_mtime_ns != first  # every 1.2 s, not every 10k steps
    finally:
        process.kill()
        process.wait()


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--beta0", "nan"], ["--beta0 must be a finite number"]),
        (["--sac.actor-lr", "inf"], ["--sac.actor-lr must be a finite number"]),
        (["--checkpoint-minutes", "0"], ["--checkpoint-minutes must be positive"]),
    ],
)
def test_bad_numbers_get_one_line_and_create_nothing(
    train: Callable[..., Any], tmp_path: Path, args: list[str], words: list[str]
) -> None:
    _one_line_error(train(tmp_path / "run", *args), *words)
    assert not (tmp_path / "run").exists()


def test_a_run_dir_that_is_a_file_is_refused_and_left_alone(
    train: Callable[..., Any], tmp_path: Path
) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("mine")
    _one_line_error(train(path), "is a file, not a directory")
    assert path.read_text() == "mine"


def test_a_run_dir_nobody_may_write_is_one_line(train: Callable[..., Any], tmp_path: Path) -> None:
    _one_line_error(train(Path("/proc/rune-run")), "rune train:")


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("mount") is None, reason="mounting a tmpfs needs root")
def test_a_full_disk_while_training_is_one_line_and_the_run_resumes(
    train: Callable[..., Any], tmp_path: Path
) -> None:
    disk = tmp_path / "small"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(disk)]).returncode != 0:
        pytest.skip("this machine cannot mount a tmpfs")
    try:
        run_dir = disk / "run"
        # A checkpoint is about 3.5 MB (mostly the reward models and their Adam state), and
        # replacing one needs room for both: the first fits in 8 MB, a later one does not.
        result = train(run_dir, "--steps", "3000", "--checkpoint-every", "500")
        _one_line_error(result, "could not write the checkpoint")
        assert not list(run_dir.glob("*.tmp*"))
        checkpointed = (run_dir / "checkpoint.pt").exists()
        assert ("continue with --resume" if checkpointed else "start it again") in result.stderr
        with Store.open(run_dir) as store:
            labels = store.count_labels(store.runs()[0].id)
        moved = tmp_path / "roomy" / "run"  # the run's id is its directory's name
        shutil.copytree(run_dir, moved)
    finally:
        subprocess.run(["umount", str(disk)], check=False)
    resumed = train(
        moved, "--steps", "3000", "--checkpoint-every", "500", *(["--resume"] if checkpointed else [])
    )
    assert resumed.returncode == 0, resumed.stderr
    with Store.open(moved) as store:
        run = store.runs()[0]
        assert run.status == "finished" and store.count_labels(run.id) >= labels


def test_fit_reward_to_an_unwritable_path_is_one_line(
    rune_cli: Callable[..., Any], train: Callable[..., Any], tmp_path: Path
) -> None:
    from rune.dataset import export_dataset

    run_dir = tmp_path / "run"
    assert train(run_dir, "--steps", "450").returncode == 0  # the first session is at step 400
    export_dataset(run_dir, tmp_path / "pairs.npz")
    result = rune_cli(
        "fit-reward", str(tmp_path / "pairs.npz"), "--epochs", "2", "--out", "/proc/rune-reward.safetensors"
    )
    _one_line_error(result, "rune fit-reward: error:", "/proc/rune-reward.safetensors")
    assert len(result.stderr.strip().splitlines()) == 1
