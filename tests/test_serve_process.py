"""`rune serve` and its trainer child: the child never outlives the server, nor trains beside another."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rune.rundir import RunLock, RunLockedError

SERVE = [
    "--port", "0", "--teacher", "oracle", "--task", "reach-v3", "--steps", "100000", "--seed-steps", "200",
    "--unsup-steps", "200", "--session-size", "5", "--segment-length", "10", "--max-episode-steps", "100",
    "--sac.hidden", "32", "--sac.batch-size", "64", "--ensemble-size", "2", "--epic-samples", "0",
    "--threads", "1",
]  # fmt: skip


def _children(pid: int) -> list[int]:
    found: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        found += [int(c) for c in (task / "children").read_text().split()]
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def _wait_for(condition: object, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if condition():  # type: ignore[operator]
            return True
        time.sleep(0.2)
    return False


def _free(run_dir: Path) -> bool:
    try:
        with RunLock(run_dir):
            return True
    except RunLockedError:
        return False


def _serve_until_training(run_dir: Path) -> tuple[subprocess.Popen[str], int]:
    """Start `rune serve` in its own session; return it and its trainer child once that holds the lock."""
    server = subprocess.Popen(
        [sys.executable, "-m", "app", "serve", *SERVE, "--run-dir", str(run_dir)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip

    def locked() -> bool:
        if not (run_dir / "trainer.lock").exists():
            return False
        try:
            RunLock(run_dir).acquire()
        except RunLockedError:
            return True
        return False

    assert _wait_for(locked, 180), server.stderr.read() if server.poll() is not None and server.stderr else ""
    children = [c for c in _children(server.pid) if _alive(c)]
    trainer = int((run_dir / "trainer.lock").read_text())
    assert trainer in children
    return server, trainer


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_the_trainer_child_ends_with_its_server(tmp_path: Path, how: signal.Signals) -> None:
    run_dir = tmp_path / "run"
    server, trainer = _serve_until_training(run_dir)
    try:
        os.kill(server.pid, how)
        server.wait(timeout=60)
        assert _wait_for(lambda: not _alive(trainer), 30), f"trainer {trainer} outlived its server"
        if how == signal.SIGTERM:
            assert server.returncode == 0
            assert server.stderr is not None and "Traceback" not in server.stderr.read()
        # Nobody trains the run any more: the lock frees once the last of the trainer's threads has
        # exited, a moment after its main thread shows as a zombie.
        assert _wait_for(lambda: _free(run_dir), 30)
    finally:
        for pid in (server.pid, trainer):
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
