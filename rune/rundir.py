"""A run directory's exclusive trainer lock: one process trains a run at a time.

The lock is an advisory `flock` on `trainer.lock` in the run directory, which also holds the
holder's pid for the message a refused second trainer prints. The kernel drops a `flock` when its
process dies however it dies (SIGKILL included), so a lock file left behind by a dead trainer is
stale by construction: the next trainer takes it without any clean-up.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

LOCK = "trainer.lock"
"""The lock file's name inside a run directory."""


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
