"""The run directory: its files, whether it can resume, its stored configuration, its lock.

Everyone who asks about a run directory asks `RunDir`: the trainers, the web app and the
experiment grid. The lock (`RunLock`) is an advisory `flock` on `trainer.lock` in the run
directory, which also holds the holder's pid for the message a refused second trainer prints.
The kernel drops a `flock` when its process dies however it dies (SIGKILL included), so a lock
file left behind by a dead trainer is stale by construction: the next trainer takes it without
any clean-up.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from rune.config import TEACHER_OPTIONS, TrainConfig
from rune.store import STORE_FILENAME, Store, StoreError

LOCK = "trainer.lock"
"""The lock file's name inside a run directory."""
CHECKPOINT = "checkpoint.pt"
"""Agent, ensemble, counters and generator state of the last checkpoint."""
BUFFER = "buffer.npz"
"""The replay buffer of the last checkpoint."""
METRICS_CSV = "metrics.csv"
"""Every logged scalar, `step,name,value`."""

RunState = Literal["new", "finished", "resume", "restart"]
"""What a run directory holds: nothing yet; a finished run; a run to continue from its checkpoint;
or a run that died before its first checkpoint (or an unreadable store), to start again."""


@dataclasses.dataclass(frozen=True)
class RunDir:
    """One run's directory: the store, checkpoint, buffer, metrics and lock, and what they say."""

    path: Path
    """The directory."""

    @property
    def run_id(self) -> str:
        """The run's id in its store: the directory's name."""
        return self.path.name

    @property
    def store_file(self) -> Path:
        """The preference store."""
        return self.path / STORE_FILENAME

    @property
    def checkpoint(self) -> Path:
        """The last checkpoint."""
        return self.path / CHECKPOINT

    @property
    def buffer(self) -> Path:
        """The last checkpoint's replay buffer."""
        return self.path / BUFFER

    @property
    def metrics(self) -> Path:
        """The metrics log."""
        return self.path / METRICS_CSV

    def lock(self) -> RunLock:
        """The trainer lock (take it with `with`)."""
        return RunLock(self.path)

    def trainer_error(self) -> RunLockedError | None:
        """The error a new trainer would meet because a live process trains this run, else None."""
        if not (self.path / LOCK).exists():
            return None
        try:
            with self.lock():
                return None
        except RunLockedError as error:
            return error

    def state(self) -> RunState:
        """Whether the run is still to start, finished, resumable, or to start again from scratch.

        Reads the store without changing it; an empty or unreadable store counts as a run that
        never got going.
        """
        if not self.store_file.exists():
            return "restart" if self.path.exists() else "new"
        try:
            with Store.open(self.path, create=False) as store:
                run = store.get_run(self.run_id)
        except StoreError:
            return "restart"
        if run is not None and run.status == "finished":
            return "finished"
        return "resume" if run is not None and self.checkpoint.exists() else "restart"

    def stored_config(self, stored: Mapping[str, Any]) -> TrainConfig:
        """The run's `TrainConfig` from the copy its store keeps (`config_record` wrote it).

        Resuming uses the configuration the run was started with, not whatever the command line
        says now; fields this version does not know are ignored, missing ones take their defaults.
        """
        return dataclasses.replace(config_from_record(stored), run_dir=self.path)


def config_record(config: TrainConfig) -> dict[str, Any]:
    """`config` as the JSON-ready record a store keeps (paths as strings, tuples as lists)."""
    record: dict[str, Any] = json.loads(json.dumps(dataclasses.asdict(config), default=str))
    return record


def config_from_record(stored: Mapping[str, Any]) -> TrainConfig:
    """Inverse of `config_record`: unknown fields are ignored, missing ones take their defaults.

    Records written while the teacher was a name beside five `teacher_*` options are read too.
    """
    if isinstance(stored.get("teacher"), str):
        stored = dict(stored)
        options = {key: stored.pop(f"teacher_{key}", None) for key in TEACHER_OPTIONS}
        stored["teacher"] = {"name": stored["teacher"], **options}
    config: TrainConfig = _rebuild(TrainConfig(), stored)
    return config


def _rebuild(default: Any, stored: Mapping[str, Any]) -> Any:
    """`default` (a dataclass instance) with the values of `stored`, nested dataclasses included."""
    values = {}
    for field in dataclasses.fields(default):
        if field.name not in stored:
            continue
        current, value = getattr(default, field.name), stored[field.name]
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            value = _rebuild(current, value)
        elif isinstance(current, tuple) and isinstance(value, list):
            value = tuple(value)  # JSON has no tuples
        elif isinstance(current, Path) and isinstance(value, str):
            value = Path(value)
        values[field.name] = value
    return dataclasses.replace(default, **values)


class RunLockedError(RuntimeError):
    """Another live process is training this run; the message names its pid and what to do."""


class RunLock:
    """Held while a process trains the run in `run_dir`; use as a context manager."""

    def __init__(self, run_dir: Path) -> None:
        self.path = run_dir / LOCK
        self._fd: int | None = None

    def acquire(self) -> None:
        """Take the lock, or raise `RunLockedError` naming the live holder."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunLockedError(
                f"{self.path.parent} is being trained by process {holder}: stop that process first, "
                "or wait for it to finish"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        """Give the lock back (the file stays; an unlocked file is free)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
