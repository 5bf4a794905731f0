"""The trainer in a background process: started with `spawn`, watched, stopped, resumed.

The server process never trains: it starts `rune.train.run_training` in a child process (a fresh
interpreter, so no UI thread, lock or EGL context is inherited) and watches it. The child records
its own errors in the store; if it dies without a word (killed, out of memory, a crash in native
code) the app records the exit for it, so the store always tells the truth about the run.
"""

from __future__ import annotations

import ctypes
import dataclasses
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol

from rune.config import TrainConfig
from rune.rundir import RunDir, RunLock


class TrainerHandle(Protocol):
    """A running (or finished) trainer."""

    @property
    def exitcode(self) -> int | None:
        """None while it runs; its exit status once it has ended (negative: killed by that signal)."""
        ...

    def stop(self, timeout: float = 10.0) -> None:
        """End it now (SIGTERM, then SIGKILL after `timeout`); returns once it is gone."""
        ...


TrainerLauncher = Callable[[TrainConfig, RunLock | None], TrainerHandle]
"""Starts a trainer for a run configuration, handing it the run's lock (held by the app; None: the
trainer takes it itself); `App` takes one so tests can swap it."""


PARENT_POLL_SECONDS = 1.0
"""How often the trainer child checks that its server is still alive."""


def exit_with_parent(parent_pid: int) -> None:
    """End this process (SIGTERM) when the process `parent_pid` dies, however it dies.

    On Linux the kernel sends the signal (`PR_SET_PDEATHSIG`); a watchdog thread covers other
    systems and the moment before the request took effect. Without this a SIGKILLed server would
    leave its trainer training on as an orphan, at full CPU, and holding the run's lock.
    """
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_SECONDS)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="rune-parent-watch", daemon=True).start()


PR_SET_PDEATHSIG = 1
"""prctl(2)'s option that asks for a signal when the parent process dies."""


def train_in_child(config: TrainConfig, lock: RunLock | None = None) -> None:
    """The child process's entry point: run or resume `config` to its end (`lock`: the run's lock,
    held by the server that started this process and handed to it)."""
    parent = multiprocessing.parent_process()
    if parent is not None and parent.pid is not None:
        exit_with_parent(parent.pid)
    # Ctrl-C in the terminal reaches the whole process group; the server decides when the
    # trainer stops, so an interrupted `rune serve` does not mark its run failed.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # tqdm guards its bars with a multiprocessing lock, a named semaphore, even when disabled. The
    # server ends this process with SIGTERM, which skips the lock's cleanup, and at exit Python
    # then warns of a leaked semaphore in the server's terminal. Nothing here shares a terminal.
    from tqdm import tqdm

    tqdm.set_lock(threading.RLock())
    from rune.render import select_backend

    select_backend()  # before anything imports mujoco: a scripted teacher may render
    from rune.train import run_training
    from teachers import labeller_for

    # The app shows the trainer's progress; a progress bar would only scroll the server's terminal.
    run_training(dataclasses.replace(config, progress=False), labeller_for, lock=lock)


class SpawnedTrainer:
    """A trainer in a `multiprocessing` child started with `spawn`."""

    def __init__(
        self,
        config: TrainConfig,
        lock: RunLock | None = None,
        target: Callable[[TrainConfig, RunLock | None], None] = train_in_child,
    ) -> None:
        """Start `target(config, lock)` (by default `train_in_child`) in a new process.

        A held `lock` arrives in the child held: the run stays locked until both have let go.
        """
        context = multiprocessing.get_context("spawn")
        self.process = context.Process(target=target, args=(config, lock), name="rune-trainer", daemon=True)
        self.process.start()

    @property
    def exitcode(self) -> int | None:
        """None while it runs, else its exit status."""
        return self.process.exitcode

    @property
    def pid(self) -> int | None:
        """The child's process id."""
        return self.process.pid

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM, then SIGKILL if it is still there after `timeout` seconds."""
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout)
        if self.process.is_alive():
            self.process.kill()
        self.process.join()


def describe_exit(code: int) -> str:
    """An exit status in words: `exited with code 1`, `was killed by SIGKILL`."""
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


def config_from_stored(stored: Mapping[str, Any], run_dir: Path) -> TrainConfig:
    """Rebuild a run's `TrainConfig` from the copy its store keeps (`RunDir.stored_config`)."""
    return RunDir(run_dir).stored_config(stored)
