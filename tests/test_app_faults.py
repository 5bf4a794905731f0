"""The app's threads under faults: a full disk under the clip renderer, a renderer that cannot go on.

A full disk is an injected `OSError(ENOSPC)` on writing a clip, as a tmpfs cannot be mounted
everywhere the tests run.
"""

from __future__ import annotations

import errno
import functools
import logging
import threading
from pathlib import Path

import pytest
from test_app import FakeLauncher, make_run, rollout_segments, wait_until
from test_session import LEASE, Clips, Clock, open_run, shown, waiting

import app.clips
from app.clips import ClipWorker
from app.config import ServeConfig
from app.messages import ProblemLog
from app.runs import ActiveRun
from app.server import App
from app.session import LabellingSession
from app.trainer_process import SpawnedTrainer
from rune.config import TrainConfig
from rune.render import ClipCache
from rune.rundir import RunLock
from rune.store import Store
from rune.types import Segment


@pytest.fixture(scope="module")
def segments() -> list[Segment]:
    return rollout_segments()


def _failing_writes(monkeypatch: pytest.MonkeyPatch, error: Exception, times: int) -> list[int]:
    """Make the next `times` clip writes raise `error`; the list counts the refused writes."""
    put, refused = ClipCache.put, []

    def flaky(self: ClipCache, query_id: int, clip: bytes) -> Path:
        if len(refused) < times:
            refused.append(query_id)
            raise error
        return put(self, query_id, clip)

    monkeypatch.setattr(ClipCache, "put", flaky)
    return refused


def test_a_full_disk_stalls_the_clips_once_and_they_resume_when_there_is_room(
    tmp_path: Path, segments: list[Segment], monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(app.clips, "RETRY_SECONDS", 0.05)
    refused = _failing_writes(monkeypatch, OSError(errno.ENOSPC, "No space left on device"), times=20)
    config = make_run(tmp_path / "run", segments, queries=2)
    ready: list[int] = []
    with Store.open(tmp_path / "run") as store:
        problems = ProblemLog(logging.getLogger("test-clips"))
        worker = ClipWorker(64, 64, prerender=1, on_ready=ready.append, problems=problems)
        worker.follow(ActiveRun(config, store))
        worker.start()
        try:
            wait_until(lambda: len(refused) >= 3, timeout=60)  # it tries again, and again
            assert worker.stalled is not None and worker.clip(1) is None and ready == []
            assert "No space left on device" in worker.stalled and "once there is room" in worker.stalled
            wait_until(lambda: ready == [1], timeout=30)  # the 21st write found room
            assert worker.clip(1) is not None and worker.stalled is None and len(refused) == 20
        finally:
            worker.stop()
    said = [r for r in caplog.records if "No space left on device" in r.getMessage()]
    assert len(said) == 1 and said[0].exc_info is None  # once, in one line, however often it retried


def test_a_tab_waiting_for_its_clip_says_why_the_clips_stalled(tmp_path: Path) -> None:
    run = open_run(tmp_path / "run", queries=1)
    clips = Clips(ready=False)
    tab = LabellingSession(lambda: run, "tab-1", LEASE, clips, clock=Clock())
    assert shown(tab.start("ada")).notice == "Rendering this pair…"
    clips.stalled = "clips cannot be saved in clips (No space left on device): they go on once there is room"
    assert shown(tab.tick(waiting(run))).notice == clips.stalled
    clips.stalled = None
    assert shown(tab.tick(waiting(run))).notice == "Rendering this pair…"


def test_a_renderer_that_cannot_go_on_stops_the_app_with_one_line(
    tmp_path: Path, segments: list[Segment], monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    _failing_writes(monkeypatch, ValueError("not an MP4 or GIF clip"), times=1)
    config = make_run(tmp_path / "run", segments, queries=2)
    served = App(ServeConfig(port=0, train=config), launcher=FakeLauncher())
    served.start()
    try:
        waiting = threading.Thread(target=served.wait, daemon=True)
        waiting.start()
        waiting.join(60)
        assert not waiting.is_alive()  # the app stopped by itself
        assert served.failure == "the clip renderer stopped: ValueError: not an MP4 or GIF clip"
    finally:
        served.stop()
    said = [r for r in caplog.records if "the clip renderer stopped" in r.getMessage()]
    assert len(said) == 1 and said[0].exc_info is None


# The trainer child's errors.


def _full_disk(config: TrainConfig, lock: RunLock | None) -> None:
    """A trainer that meets a full disk before it could write a word to the store."""
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_trainer_error_reaches_the_store_and_the_run_tab_as_one_line(
    tmp_path: Path, segments: list[Segment], capfd: pytest.CaptureFixture[str]
) -> None:
    config = make_run(tmp_path / "run", segments, queries=2)
    served = App(
        ServeConfig(port=0, train=config), launcher=functools.partial(SpawnedTrainer, target=_full_disk)
    )
    served.start()
    try:
        wait_until(lambda: not served.trainer_status().alive, timeout=60)
        served.tick()
        run = served.active.store.get_run(served.active.run_id)
        assert run is not None and run.last_error == "OSError: [Errno 28] No space left on device"
        status = served.trainer_status()
        assert "No space left on device" in status.text and "without reporting" not in status.text
        assert status.can_resume
    finally:
        served.stop()
    assert "Traceback" not in capfd.readouterr().err


def test_a_trainer_error_shows_its_traceback_only_with_debug(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    for debug in (False, True):
        trainer = SpawnedTrainer(TrainConfig(run_dir=tmp_path), target=_full_disk, debug=debug)
        trainer.process.join(60)
        assert trainer.exitcode == 1 and trainer.error == "OSError: [Errno 28] No space left on device"
        assert ("Traceback" in capfd.readouterr().err) == debug


# The job thread's errors.


def test_a_download_on_a_full_disk_says_so_in_the_tab(
    tmp_path: Path, segments: list[Segment], monkeypatch: pytest.MonkeyPatch
) -> None:
    import rune.dataset

    def full(*args: object) -> int:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(rune.dataset, "export_dataset", full)
    config = make_run(tmp_path / "run", segments, queries=2)
    served = App(ServeConfig(port=0, train=config), launcher=FakeLauncher())
    served.start()
    try:
        said: list[str] = []
        served.export(None, ".npz", said.append)  # type: ignore[arg-type]  # never reached: no file
        wait_until(lambda: said, timeout=10)
        assert said[0].startswith("**No download:**") and "No space left on device" in said[0]
    finally:
        served.stop()


class SpawnsOnce(FakeLauncher):
    """Starts the first trainer; later starts fail, as a fork does with no processes left."""

    def __call__(self, config: TrainConfig, lock: RunLock | None = None):  # type: ignore[no-untyped-def]
        if self.trainers:
            raise OSError(errno.EAGAIN, "Resource temporarily unavailable")
        return super().__call__(config, lock)


def test_a_resume_that_cannot_start_a_trainer_is_said_not_lost(
    tmp_path: Path, segments: list[Segment], caplog: pytest.LogCaptureFixture
) -> None:
    config = make_run(tmp_path / "run", segments, queries=2)
    launcher = SpawnsOnce()
    served = App(ServeConfig(port=0, train=config), launcher=launcher)
    served.start()
    try:
        launcher.trainers[0].exitcode = 1
        (served.active.run_dir / "checkpoint.pt").touch()
        served.resume_training()
        wait_until(lambda: any("Resource temporarily unavailable" in r.getMessage() for r in caplog.records))
    finally:
        served.stop()
