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
from rune.store import Store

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


def _trainer_of(server: int) -> int | None:
    """The live trainer child of `server` (multiprocessing's resource tracker is a child too)."""
    for child in _children(server):
        try:
            command = Path(f"/proc/{child}/cmdline").read_bytes()
        except FileNotFoundError:
            continue
        if b"spawn_main" in command and _alive(child):
            return child
    return None


def _serve_until_training(run_dir: Path) -> tuple[subprocess.Popen[str], int]:
    """Start `rune serve` in its own session; return it and its trainer child once that trains."""
    server = subprocess.Popen(
        [sys.executable, "-m", "app", "serve", *SERVE, "--run-dir", str(run_dir)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip

    def training() -> bool:  # a new run's trainer writes its first checkpoint as it starts
        return (run_dir / "checkpoint.pt").exists() and _trainer_of(server.pid) is not None

    try:
        assert _wait_for(training, 180), (
            server.stderr.read() if server.poll() is not None and server.stderr else ""
        )
        assert not _free(run_dir)
        assert int((run_dir / "trainer.lock").read_text()) == server.pid  # the process to stop
        trainer = _trainer_of(server.pid)
        assert trainer is not None
    except BaseException:
        os.killpg(server.pid, signal.SIGKILL)  # its own session: the trainer child with it
        server.wait()
        raise
    return server, trainer


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("how", ["sigterm", "sigterm-twice", "sigkill"])
def test_the_trainer_child_ends_with_its_server(tmp_path: Path, how: str) -> None:
    run_dir = tmp_path / "run"
    server, trainer = _serve_until_training(run_dir)
    try:
        os.kill(server.pid, signal.SIGKILL if how == "sigkill" else signal.SIGTERM)
        said = ""
        if how == "sigterm-twice":
            # A second signal while it stops (a second Ctrl-C; GNU timeout signals the process and
            # then its whole group) must not cut the stop short with a traceback.
            assert server.stderr is not None
            while "stopping" not in said:
                said += server.stderr.readline()
            os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=60)
        assert _wait_for(lambda: not _alive(trainer), 30), f"trainer {trainer} outlived its server"
        if how != "sigkill":
            assert server.stderr is not None
            said += server.stderr.read()
            assert server.returncode == 0, said
            assert "Traceback" not in said
            assert ("already stopping" in said) == (how == "sigterm-twice")
        # Nobody trains the run any more: the lock frees once the last of the trainer's threads has
        # exited, a moment after its main thread shows as a zombie.
        assert _wait_for(lambda: _free(run_dir), 30)
    finally:
        for pid in (server.pid, trainer):
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def _launch(command: str, run_dir: Path) -> subprocess.Popen[str]:
    assert SERVE[:2] == ["--port", "0"]
    options = SERVE if command == "serve" else SERVE[2:]
    return subprocess.Popen(
        [sys.executable, "-m", "app", command, *options, "--run-dir", str(run_dir)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("other", ["serve", "train"])
def test_of_two_launches_at_once_exactly_one_runs(tmp_path: Path, other: str) -> None:
    run_dir = tmp_path / "run"
    launches = [_launch("serve", run_dir), _launch(other, run_dir)]
    try:
        assert _wait_for(lambda: any(p.poll() is not None for p in launches), 120), "both are running"
        [loser] = [p for p in launches if p.poll() is not None]
        [winner] = [p for p in launches if p is not loser]
        _, refusal = loser.communicate(timeout=10)
        said = [line for line in refusal.strip().splitlines() if not line.startswith("rune: note:")]
        assert loser.returncode == 2 and len(said) == 1, refusal  # a one-line refusal, notes aside
        assert f"{run_dir} is being trained by process {winner.pid}:" in refusal  # the one to stop
        assert _wait_for(lambda: (run_dir / "checkpoint.pt").exists(), 120)  # the winner trains
        time.sleep(2)  # where the loser's watch would have marked the run failed
        assert winner.poll() is None
        with Store.open(run_dir, create=False) as store:
            run = store.get_run(run_dir.name)
            assert run is not None and run.status == "running" and not run.last_error
        os.killpg(winner.pid, signal.SIGTERM)
        _, errors = winner.communicate(timeout=60)
        assert "Traceback" not in errors, errors
    finally:
        for launch in launches:
            if launch.poll() is None:
                os.killpg(launch.pid, signal.SIGKILL)
                launch.wait()
