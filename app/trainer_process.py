"""The trainer in a background process: started with `spawn`, watched, stopped, resumed.

The server process never trains: it starts `rune.train.run_training` in a child process (a fresh
interpreter, so no UI thread, lock or EGL context is inherited) and watches it. The child records
its own errors in the store, and also sends each as one line to the app through a pipe before it
exits with status 1 (its traceback goes to the terminal only with `--debug`): a full disk may keep
the child from writing the store, and the app records the line for it. If the child dies without
a word (killed, out of memory, a crash in native code) the app records the exit instead, so the
store always tells the truth about the run.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Protocol

from rune.config import TrainConfig, one_line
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

    @property
    def error(self) -> str | None:
        """The one line the trainer reported as it failed, or None (running, finished, or silent)."""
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


Target = Callable[[TrainConfig, RunLock | None], None]
"""What the child runs: `train_in_child`, or a test's stand-in."""


def report_errors(
    target: Target, config: TrainConfig, lock: RunLock | None, errors: Connection, debug: bool
) -> None:
    """The child's main: `target(config, lock)`; an error leaves it as one line sent through `errors`
    and exit status 1, and its traceback reaches the terminal only when `debug`."""
    try:
        target(config, lock)
    except Exception as error:
        with contextlib.suppress(OSError):  # the app then records the exit status instead
            errors.send(one_line(error))
        if debug:
            traceback.print_exc()
        sys.exit(1)


class SpawnedTrainer:
    """A trainer in a `multiprocessing` child started with `spawn`."""

    def __init__(
        self,
        config: TrainConfig,
        lock: RunLock | None = None,
        target: Target = train_in_child,
        debug: bool = False,
    ) -> None:
        """Start `target(config, lock)` (by default `train_in_child`) in a new process.

        A held `lock` arrives in the child held: the run stays locked until both have let go. The
        child's error comes back as `error`; `debug` also prints its traceback.
        """
        context = multiprocessing.get_context("spawn")
        self._errors, errors = context.Pipe(duplex=False)
        self._error: str | None = None
        self.process = context.Process(
            target=report_errors, args=(target, config, lock, errors, debug), name="rune-trainer", daemon=True
        )
        self.process.start()
        errors.close()  # the child's end: only the child holds it now

    @property
    def error(self) -> str | None:
        """The one line the child sent as it failed, or None."""
        if self._error is None:
            with contextlib.suppress(EOFError, OSError):  # EOF: the child ended without a word
                if self._errors.poll():
                    self._error = self._errors.recv()
        return self._error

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


@dataclasses.dataclass(frozen=True)
class TrainerStatus:
    """The trainer process as the Run panel shows it."""

    text: str
    """One or two lines of markdown (anything quoted in it passed through `plain`)."""
    alive: bool
    """True while a trainer may be running (also when this app does not manage one)."""
    can_resume: bool
    """True when it died and can be restarted from the run's last checkpoint."""
