"""What a run has learned, read from its run directory for export: its configuration, its latest
checkpoint's reward ensemble and agent, and the reward training's last metrics.

A run keeps one checkpoint, the latest (`RunDir.checkpoint`, written by `rune.train`); a run being
trained may be read at any moment, since checkpoints are replaced atomically. The checkpoint is
read as `rune.train` reads it to resume, with `weights_only` (tensors and plain data, no code), and
nothing in the run directory is changed.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch

from rune import metrics
from rune.config import TrainConfig
from rune.rundir import RunDir
from rune.store import Run, Store


class TrainedRunError(ValueError):
    """A run directory with nothing of the kind asked for to export; the message says what to do."""


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    """A run's configuration and its latest checkpoint, as plain state dicts on the CPU."""

    run_id: str
    """The run's id in its store."""
    config: TrainConfig
    """The configuration the run was started with."""
    progress: dict[str, Any]
    """The checkpoint's counters (`rune.train.Progress` as a dict)."""
    agent: dict[str, Any]
    """The agent's state (`rune.sac.SACState` for SAC runs)."""
    ensemble: dict[str, Any]
    """The reward ensemble's state (`RewardEnsemble.state_dict`)."""
    reward_accuracy: float | None
    """The reward members' mean training accuracy after the latest training; None before any."""
    prequential_accuracy: float | None
    """Accuracy on labels before training on them, at the latest training that measured it."""
    segment_sizes: tuple[int, int] | None
    """(observation size, action size) of the run's labelled segments; None before any label."""

    @property
    def env_step(self) -> int:
        """Environment steps the checkpoint had taken."""
        return int(self.progress["env_step"])


def read_trained_run(run_dir: Path) -> TrainedRun:
    """The run in `run_dir` and its latest checkpoint.

    Raises:
        StoreError: No store, or one that cannot be read.
        TrainedRunError: No checkpoint yet, or one that cannot be read.
    """
    files = RunDir(Path(run_dir))
    with Store.open(files.path, create=False) as store:
        run = _the_run(store, files)
        accuracy = _latest(store, run.id, metrics.REWARD_ACCURACY)
        prequential = _latest(store, run.id, metrics.REWARD_PREQUENTIAL_ACCURACY)
        sizes = _segment_sizes(store, run.id)
    config = files.stored_config(run.config)
    state = _read_checkpoint(files)
    try:
        return TrainedRun(
            run.id, config, state["progress"], state["agent"], state["ensemble"], accuracy, prequential, sizes
        )
    except (KeyError, TypeError) as error:
        raise TrainedRunError(f"{files.checkpoint} is not a rune checkpoint (no {error})") from None


def _the_run(store: Store, files: RunDir) -> Run:
    """The run named like its directory, or else the store's only run."""
    run = store.get_run(files.run_id)
    runs = store.runs()
    if run is None and len(runs) == 1:
        run = runs[0]  # a run directory that was renamed
    if run is None:
        raise TrainedRunError(f"{files.path} holds no trained run: train one with rune train or rune serve")
    return run


def _latest(store: Store, run_id: str, name: str) -> float | None:
    values = [m.value for m in store.metrics(run_id, name) if math.isfinite(m.value)]
    return values[-1] if values else None


def _segment_sizes(store: Store, run_id: str) -> tuple[int, int] | None:
    labelled = store.labelled_queries(run_id)
    if not labelled:
        return None
    segment = store.get_segment(labelled[0].query.segment0_id)
    return segment.obs.shape[1], segment.act.shape[1]


def _read_checkpoint(files: RunDir) -> dict[str, Any]:
    checkpoint = files.checkpoint
    if not checkpoint.is_file():
        raise TrainedRunError(
            f"{files.path} has no checkpoint yet: a run writes its first one when it starts training"
        )
    try:
        with warnings.catch_warnings():  # torch warns of pickle protocols it may not read
            warnings.simplefilter("ignore", UserWarning)
            state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise TrainedRunError(
            f"{checkpoint} holds objects other than tensors and plain data, so rune did not write it; "
            "nothing of it was run"
        ) from None
    except (OSError, RuntimeError, EOFError, zipfile.BadZipFile) as error:
        reason = str(error).strip().splitlines()[0].split(". ")[0] if str(error).strip() else "unreadable"
        raise TrainedRunError(f"{checkpoint} cannot be read ({reason}): it is damaged") from None
    if not isinstance(state, dict):
        raise TrainedRunError(f"{checkpoint} is not a rune checkpoint")
    return state
