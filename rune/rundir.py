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
import types
import typing
from collections.abc import Mapping
from multiprocessing import reduction
from pathlib import Path
from typing import Any, Literal

from rune.config import TEACHER_OPTIONS, ConfigError, TrainConfig
from rune.store import STORE_FILENAME, Run, Store, StoreError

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

    def state(self) -> RunState:
        """Whether the run is still to start, finished, resumable, or to start again from scratch.

        Reads the store without changing it; an empty or unreadable store counts as a run that
        never got going, unless a checkpoint says it did: then it is to resume (which upgrades an
        older store, and names a damaged one), never to be started over and its labels lost.
        """
        if not self.store_file.exists():
            return "restart" if self.path.exists() else "new"
        try:
            with Store.open(self.path, create=False) as store:
                run = store.get_run(self.run_id)
        except StoreError:
            return "resume" if self.checkpoint.exists() else "restart"
        if run is not None and run.status == "finished":
            return "finished"
        return "resume" if run is not None and self.checkpoint.exists() else "restart"

    def stored_config(self, stored: Mapping[str, Any]) -> TrainConfig:
        """The run's `TrainConfig` from the copy its store keeps (`config_record` wrote it).

        Resuming uses the configuration the run was started with, not whatever the command line
        says now; fields this version does not know are ignored, missing ones take their defaults.

        Raises:
            StoreError: The stored copy is not a configuration (a value of the wrong type).
        """
        try:
            config = config_from_record(stored)
        except (TypeError, ValueError) as error:
            raise StoreError(
                f"the configuration of run {self.run_id!r} in {self.store_file} is damaged or from another "
                f"version ({error}): "
                "restore the store from a copy, or start the run again in a new --run-dir"
            ) from None
        return dataclasses.replace(config, run_dir=self.path)

    def stored_run(self) -> Run:
        """The run this directory holds, for a resume: its store is opened (and upgraded) to read it.

        Raises:
            StoreError: No store, an empty or damaged one, or no run in it; the message says what to do.
        """
        if not self.store_file.is_file():
            raise StoreError(f"nothing to resume in {self.path}: start it without --resume")
        if self.store_file.stat().st_size == 0:
            raise StoreError(
                f"{self.store_file} is empty, so it holds no run to resume: restore it from a copy, or "
                "start the run again in a new --run-dir"
            )
        with Store.open(self.path) as store:
            run = store.get_run(self.run_id)
        if run is None:
            raise StoreError(f"nothing to resume in {self.path}: start it without --resume")
        return run

    def resumed_config(self, given: TrainConfig, stored: Mapping[str, Any], flags: str = "--") -> TrainConfig:
        """What a resume of this run trains with: the stored configuration, with the options of
        `given` that may change mid-run (`SAFE_ON_RESUME`), and `given`'s `steps` where it is more
        than the stored ones: the run, finished or not, trains on to that length (what depends on
        the length, the continuous schedule's pace and PPO's clip decay, stretches to it from where
        the run stands).

        Args:
            given: The configuration the resume was asked with.
            stored: The run's stored copy (`Run.config`).
            flags: How the refusal names an option: `--` for `rune train`, `--base.` for a grid.

        Raises:
            ConfigError: `given` differs from the stored run in other options, each named (a resume
                with those would not continue the run as it was); nothing is written.
            StoreError: The stored copy is damaged.
        """
        config = self.stored_config(stored)
        changed = config_changes(config, given)
        if given.steps > config.steps:
            del changed["steps"]
        if changed:
            said = "; ".join(f"{flags}{name} {was}, not {now}" for name, (was, now) in changed.items())
            raise ConfigError(
                f"{self.path} was started with {said}: --resume continues a run as it was started (only "
                "longer, with more --steps), so drop those options (or start a new run in a new --run-dir)"
            )
        safe = {name: getattr(given, name) for name in SAFE_ON_RESUME}
        steps = max(config.steps, given.steps)
        return dataclasses.replace(config, **safe, steps=steps, run_dir=self.path, resume=True)


SAFE_ON_RESUME = ("threads", "threads_when_spent", "progress", "device")
"""Options a resumed run may change: how fast and where it computes and what it prints, not what it
computes or keeps (a checkpoint loads onto any device)."""


def config_changes(stored: TrainConfig, given: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """Options (as flag names, `sac.hidden`) whose value in `given` differs from `stored`, with both
    values; the run directory, `resume` and `SAFE_ON_RESUME` are not compared."""
    ignored = {"run_dir", "resume", *SAFE_ON_RESUME}
    was, now = _flat(config_record(stored)), _flat(config_record(given))
    return {
        name.replace("_", "-"): (was.get(name), now.get(name))
        for name in now
        if name.split(".")[0] not in ignored and was.get(name) != now.get(name)
    }


def _flat(record: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested record as one level, keys joined by `.`."""
    flat: dict[str, Any] = {}
    for key, value in record.items():
        if isinstance(value, Mapping):
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[prefix + key] = value
    return flat


def config_record(config: TrainConfig) -> dict[str, Any]:
    """`config` as the JSON-ready record a store keeps (paths as strings, tuples as lists)."""
    record: dict[str, Any] = json.loads(json.dumps(dataclasses.asdict(config), default=str))
    return record


RECORDED_VERSIONS = ("metaworld", "mujoco", "torch", "numpy", "rune-hitl")
"""Distributions whose versions a run's results depend on, stored beside its configuration."""


def software_versions() -> dict[str, str]:
    """The installed version of each of `RECORDED_VERSIONS` ("unknown" where it has no metadata)."""
    from importlib import metadata

    versions = {}
    for name in RECORDED_VERSIONS:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "unknown"
    return versions


def new_run_record(config: TrainConfig) -> dict[str, Any]:
    """What a new run's store keeps of it: `config_record`, and under `versions` what it runs on
    (`config_from_record` ignores the extra key)."""
    return {**config_record(config), "versions": software_versions()}


def config_from_record(stored: Mapping[str, Any]) -> TrainConfig:
    """Inverse of `config_record`: unknown fields are ignored, missing ones take their defaults.

    Records written while the teacher was a name beside five `teacher_*` options are read too.

    Raises:
        TypeError: `stored` is not a mapping, or holds a value of the wrong type for its field.
    """
    if not isinstance(stored, Mapping):
        raise TypeError(f"a configuration is a JSON object, not {type(stored).__name__}")
    if isinstance(stored.get("teacher"), str):
        stored = dict(stored)
        options = {key: stored.pop(f"teacher_{key}", None) for key in TEACHER_OPTIONS}
        stored["teacher"] = {"name": stored["teacher"], **options}
    config: TrainConfig = _rebuild(TrainConfig(), stored)
    return config


def _rebuild(default: Any, stored: Mapping[str, Any], prefix: str = "") -> Any:
    """`default` (a dataclass instance) with the values of `stored`, nested dataclasses included;
    a value that does not fit its field's type is a TypeError naming the field."""
    hints = typing.get_type_hints(type(default))
    values = {}
    for field in dataclasses.fields(default):
        if field.name not in stored:
            continue
        current, value = getattr(default, field.name), stored[field.name]
        if not _fits(value, hints[field.name]):
            raise TypeError(
                f"{prefix}{field.name}: {json.dumps(value)[:40]} is not {_name(hints[field.name])}"
            )
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            value = _rebuild(current, value, f"{prefix}{field.name}.")
        elif isinstance(current, tuple) and isinstance(value, list):
            value = tuple(value)  # JSON has no tuples
        elif isinstance(current, Path) and isinstance(value, str):
            value = Path(value)
        values[field.name] = value
    return dataclasses.replace(default, **values)


def _name(hint: Any) -> str:
    """A type as its annotation reads: `int`, `Literal['paper', 'mt1']`, `pathlib.Path | None`."""
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")


def _fits(value: Any, hint: Any) -> bool:
    """Whether a JSON value can stand for a field of type `hint` (a path is a string, a tuple a list)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Annotated:
        return _fits(value, args[0])
    if origin is Literal:
        return value in args
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, arg) for arg in args)
    if origin is tuple:
        items = args[:1] * len(value) if args[-1:] == (Ellipsis,) else args
        return isinstance(value, list) and len(items) == len(value) and all(map(_fits, value, items))
    if dataclasses.is_dataclass(hint):
        return isinstance(value, Mapping)
    numbers = {
        int: (int,),
        float: (int, float),
        bool: (bool,),
        str: (str,),
        Path: (str,),
        type(None): (type(None),),
    }
    if hint in numbers:
        return isinstance(value, numbers[hint]) and (hint is bool or not isinstance(value, bool))
    return True  # a type this check does not know: the config's own checks judge it


class RunLockedError(RuntimeError):
    """Another live process is training this run; the message names its pid and what to do."""


class RunLock:
    """Held while a process trains the run in `run_dir`; use as a context manager.

    A launcher that starts its trainer in a child process (`rune serve`) takes the lock before it
    starts anything and hands it to the child: a held lock passed to a `multiprocessing` child
    arrives there held, as the same open file, so the run stays locked until both processes have
    let go (or died), and the pid in the file stays the launcher's, the process a person stops.
    """

    def __init__(self, run_dir: Path) -> None:
        self.path = run_dir / LOCK
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """Whether this process holds the lock through this object."""
        return self._fd is not None

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        if self._fd is None:
            return RunLock, (self.path.parent,)
        return _handed_lock, (self.path.parent, reduction.DupFd(self._fd))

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
        if self._fd is None:  # a lock handed over held is not taken again
            self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _handed_lock(run_dir: Path, handed: Any) -> RunLock:
    """A `RunLock` unpickled in the child it was handed to: held, through the launcher's open file."""
    lock = RunLock(run_dir)
    lock._fd = handed.detach()
    return lock
