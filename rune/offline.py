"""The learned reward as a file: fit one offline (`rune fit-reward`), export a run's, load either.

    rune export runs/door-close-v3-rune-s0 --out door-close.npz
    rune fit-reward door-close.npz --out reward.safetensors
    rune export runs/door-close-v3-rune-s0 --reward reward.safetensors   # the run's own, latest

or from Python: `fit_reward(...)`, then `load_reward("reward.safetensors").predict(obs, act)`.

A reward file (`rune.weights`) holds the ensemble's weights, `weights.{i}` (members, in, out) and
`biases.{i}` (members, 1, out) for each layer i, and a JSON record: `RewardFileInfo`'s fields,
and `model`, the maths in words. Each member maps one step to
`tanh(layer_L(... leaky_relu(layer_0([obs, act]))))`, where `layer_i(h) = h @ weights.i + biases.i`;
the learned reward is the members' mean, their standard deviation its uncertainty (RUNE's bonus).

`load_reward` also reads the `.pt` files `rune fit-reward` wrote before (with `weights_only`, which
runs no code from the file).
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import sys
import zipfile
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import tyro

from rune.dataset import DatasetError, DatasetMeta, load_dataset, run_command
from rune.reward_model import RewardEnsemble, RewardTrainStats
from rune.trained import TrainedRun, TrainedRunError, read_trained_run
from rune.weights import WeightsFileError, check_suffix, known_fields, load_weights, save_weights

REWARD_FORMAT = "rune-reward"
"""The `format` of a reward file's record."""
REWARD_FORMAT_VERSION = 1
"""Version of the reward file's layout; a loader refuses newer files."""

MODEL_DESCRIPTION = (
    "each member: r(obs, act) = tanh(layer_L(...leaky_relu(layer_0(x), negative_slope)...)),"
    " x = concat(obs, act), or obs alone where `actions` is false,"
    " layer_i(h) = h @ weights.i[member] + biases.i[member]; reward = mean over members,"
    " uncertainty = their standard deviation (ddof 0)"
)
"""The record's `model` entry: how the tensors compute the reward, for readers outside rune."""


@dataclasses.dataclass(frozen=True)
class FitRewardConfig:
    """Fit a reward ensemble to an exported dataset (.npz, .jsonl or .parquet) and save it."""

    path: tyro.conf.Positional[Path]
    """A dataset written by `rune export`."""
    out: Path = Path("reward.safetensors")
    """Where to write the ensemble (a `.safetensors` file, see `load_reward`)."""
    ensemble_size: int = 3
    """Members of the ensemble."""
    epochs: int = 200
    """Most passes over the training pairs."""
    accuracy_stop: float = 0.97
    """Stop once the members' mean training accuracy reaches this."""
    holdout: float = 0.1
    """Fraction of pairs kept aside to measure accuracy on pairs the model never saw."""
    seed: int = 0
    """Seed of the split, the initial weights and the shuffling."""
    reward_inputs: Literal["obs-act", "obs"] = "obs-act"
    """What the reward reads of each step: the observation and the action, or the observation alone."""


@dataclasses.dataclass(frozen=True)
class FitResult:
    """How an offline fit went."""

    train: RewardTrainStats
    """What the training reported."""
    holdout_accuracy: float
    """Fraction of held-out decisive pairs the ensemble mean ranks on the labelled side (NaN: none)."""
    meta: DatasetMeta
    """Where the dataset's labels came from."""


@dataclasses.dataclass(frozen=True)
class RewardFileInfo:
    """What a reward file says beside its weights: the ensemble's sizes and where it came from."""

    obs_dim: int
    """Observation size the ensemble takes."""
    act_dim: int
    """Action size the ensemble takes."""
    n_members: int
    """Members of the ensemble."""
    hidden: int
    """Units per hidden layer."""
    n_layers: int
    """Hidden layers per member."""
    negative_slope: float = 0.01
    """Slope of the leaky ReLU between layers."""
    actions: bool = True
    """The members read the action beside the observation; false: the observation alone."""
    source: str = "unknown"
    """`fit-reward` (fitted offline to a dataset), `run` (a run's latest ensemble) or `pt` (an
    older `.pt` file, which said nothing more)."""
    task: str | None = None
    """The task the labels were given on."""
    goals: str | None = None
    """The run's environment protocol (`paper`: goal hidden, the observation's last three entries
    zero), where known."""
    segment_length: int | None = None
    """Steps per labelled segment."""
    labels: int | None = None
    """Labels (skips not counted) the ensemble was trained on."""
    train_accuracy: float | None = None
    """Members' mean accuracy on the labels trained on."""
    holdout_accuracy: float | None = None
    """Accuracy on held-out labels (`fit-reward`'s `--holdout`)."""
    prequential_accuracy: float | None = None
    """A run's accuracy on its newest labels before training on them."""
    run_id: str | None = None
    """The run the labels came from."""
    env_step: int | None = None
    """The run's environment step at the checkpoint exported."""
    created_at: str | None = None
    """ISO 8601 UTC time the file was written."""

    @classmethod
    def of(cls, ensemble: RewardEnsemble, **facts: Any) -> RewardFileInfo:
        """The sizes of `ensemble`, with `facts` (any other fields); NaN numbers become None."""
        weights = list(ensemble.net.weights)
        now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        known: dict[str, Any] = {"created_at": now}
        known.update(
            {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in facts.items()}
        )
        return cls(
            obs_dim=ensemble.obs_dim,
            act_dim=ensemble.act_dim,
            n_members=ensemble.n_members,
            hidden=int(weights[0].shape[-1]) if len(weights) > 1 else 0,
            n_layers=len(weights) - 1,
            negative_slope=float(ensemble.net.negative_slope),
            actions=ensemble.actions,
            **known,
        )


def fit_reward(args: FitRewardConfig) -> tuple[RewardEnsemble, FitResult]:
    """Split, train and evaluate an ensemble on the dataset at `args.path` (the labels flagged
    `annotator_excluded` left out, as the run left them out)."""
    data = load_dataset(args.path, drop_excluded=True)
    rng = np.random.default_rng(args.seed)
    order = rng.permutation(len(data))
    n_holdout = round(args.holdout * len(data))
    train, held = data.take(order[n_holdout:]), data.take(order[:n_holdout])
    obs_dim, act_dim = data.obs0.shape[-1], data.act0.shape[-1]
    ensemble = RewardEnsemble(
        obs_dim,
        act_dim,
        n_members=args.ensemble_size,
        generator=torch.Generator().manual_seed(args.seed),
        actions=args.reward_inputs == "obs-act",
    )
    stats = ensemble.train(train, args.epochs, accuracy_stop=args.accuracy_stop, rng=rng)
    accuracy = holdout_accuracy(ensemble, held.obs0, held.act0, held.obs1, held.act1, held.label)
    return ensemble, FitResult(stats, accuracy, data.meta)


def holdout_accuracy(
    ensemble: RewardEnsemble,
    obs0: np.ndarray,
    act0: np.ndarray,
    obs1: np.ndarray,
    act1: np.ndarray,
    label: np.ndarray,
) -> float:
    """Fraction of decisive pairs (label 0 or 1) whose mean preference falls on the labelled side."""
    decisive = label != 0.5
    if not decisive.any():
        return float("nan")
    mean_pref = ensemble.preference_probs(obs0, act0, obs1, act1).mean(0)
    return float(np.mean((mean_pref[decisive] > 0.5) == (label[decisive] > 0.5)))


def save_reward(ensemble: RewardEnsemble, path: Path, info: RewardFileInfo | None = None) -> None:
    """Write the ensemble's weights and `info` (default: its sizes only) as a reward file.

    Raises:
        WeightsFileError: `path` does not end in `.safetensors`.
        OSError: It cannot be written.
    """
    check_suffix(Path(path), "reward")
    info = info or RewardFileInfo.of(ensemble)
    record = {
        "format": REWARD_FORMAT,
        "format_version": REWARD_FORMAT_VERSION,
        **dataclasses.asdict(info),
        "model": MODEL_DESCRIPTION,
    }
    save_weights(Path(path), dict(ensemble.net.state_dict()), record)


def read_reward(path: Path, device: torch.device | None = None) -> tuple[RewardEnsemble, RewardFileInfo]:
    """The ensemble in a reward file (or an older `.pt`) and what the file says of it.

    Raises:
        WeightsFileError: The file is missing, malformed, or not a reward file.
    """
    path, device = Path(path), device or torch.device("cpu")
    if zipfile.is_zipfile(path):  # a torch file: what `rune fit-reward` wrote before safetensors
        return _read_pt(path, device)
    loaded = load_weights(path, REWARD_FORMAT, REWARD_FORMAT_VERSION)
    try:
        info = RewardFileInfo(**known_fields(RewardFileInfo, loaded.record))
        ensemble = RewardEnsemble(
            info.obs_dim,
            info.act_dim,
            info.n_members,
            info.hidden,
            info.n_layers,
            device=device,
            actions=info.actions,
        )
        ensemble.net.negative_slope = info.negative_slope
        ensemble.net.load_state_dict(loaded.tensors)
    except (TypeError, ValueError, RuntimeError) as error:
        problem = str(error).strip().splitlines()[0]
        raise WeightsFileError(f"{path} does not hold the ensemble its record says ({problem})") from None
    return ensemble, info


def load_reward(path: Path, device: torch.device | None = None) -> RewardEnsemble:
    """The ensemble in a file written by `save_reward` (`rune fit-reward`, `rune export --reward`),
    or in an older `.pt` file of `rune fit-reward`."""
    return read_reward(path, device)[0]


def _read_pt(path: Path, device: torch.device) -> tuple[RewardEnsemble, RewardFileInfo]:
    try:
        saved = torch.load(path, map_location=device, weights_only=True)
        ensemble = RewardEnsemble(**saved["sizes"], device=device)
        ensemble.load_state_dict(saved["state"])
    except Exception as error:  # torch's restricted unpickler raises many kinds
        problem = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise WeightsFileError(f"{path} is not a reward file of rune fit-reward ({problem})") from None
    return ensemble, RewardFileInfo.of(ensemble, source="pt", created_at=None)


def ensemble_of_run(run: TrainedRun, run_dir: Path) -> RewardEnsemble:
    """The latest reward ensemble of `run` (`read_trained_run(run_dir)`), as `export_reward` writes it.

    Raises:
        TrainedRunError: Its reward model has not been trained yet.
    """
    if not run.progress.get("sessions_trained") or run.segment_sizes is None:
        raise TrainedRunError(
            f"the reward model of {run_dir} has not been trained yet: export it after its first labels"
        )
    obs_dim, act_dim = run.segment_sizes
    net = run.ensemble["net"]
    layers = sum(name.startswith("weights.") for name in net)
    members, _, hidden = net["weights.0"].shape
    actions = run.config.reward_inputs == "obs-act"
    ensemble = RewardEnsemble(obs_dim, act_dim, int(members), int(hidden), layers - 1, actions=actions)
    ensemble.net.load_state_dict(net)
    return ensemble


def export_reward(run_dir: Path, out: Path) -> RewardFileInfo:
    """Write the latest reward ensemble of the run in `run_dir` as a reward file; returns its info.

    Raises:
        StoreError: The run's store cannot be read.
        TrainedRunError: No checkpoint yet, or its reward model has not been trained yet.
        WeightsFileError: `out` does not end in `.safetensors`.
        OSError: `out` cannot be written.
    """
    check_suffix(Path(out), "reward")
    run = read_trained_run(run_dir)
    ensemble = ensemble_of_run(run, run_dir)
    info = RewardFileInfo.of(
        ensemble,
        source="run",
        task=run.config.task,
        goals=run.config.goals,
        segment_length=run.config.segment_length,
        labels=int(run.progress.get("labels_trained", 0)),
        train_accuracy=run.reward_accuracy,
        prequential_accuracy=run.prequential_accuracy,
        run_id=run.run_id,
        env_step=run.env_step,
    )
    save_reward(ensemble, Path(out), info)
    return info


def fit_reward_main(args: FitRewardConfig) -> int:
    """`rune fit-reward`: one line of result, or one line of error."""
    try:
        check_suffix(args.out, "reward")
        ensemble, result = fit_reward(args)
        meta = result.meta
        info = RewardFileInfo.of(
            ensemble,
            source="fit-reward",
            task=meta.task,
            segment_length=meta.segment_length,
            labels=result.train.n_labels,
            train_accuracy=float(np.nanmean(result.train.accuracy)),
            holdout_accuracy=result.holdout_accuracy,
            run_id=meta.run_id,
        )
        save_reward(ensemble, args.out, info)
    except (DatasetError, ValueError) as error:
        print(f"rune fit-reward: error: {error}", file=sys.stderr)
        return 1
    except OSError as error:
        where = f" ({error.filename})" if error.filename else ""
        print(f"rune fit-reward: error: {error.strerror or error}{where}", file=sys.stderr)
        return 1
    train = result.train
    print(
        f"fitted {train.n_labels} pairs in {train.epochs} epochs: train accuracy "
        f"{np.nanmean(train.accuracy):.3f}, held-out accuracy {result.holdout_accuracy:.3f}; wrote {args.out}"
    )
    return 0


def export_reward_main(run_dir: Path, out: Path) -> int:
    """`rune export RUN_DIR --reward FILE`: 0 on success, else 1 with a one-line error on stderr."""

    def export() -> str:
        info = export_reward(run_dir, out)
        accuracy = "unknown" if info.train_accuracy is None else f"{info.train_accuracy:.3f}"
        trained = f"{info.labels} labels, training accuracy {accuracy}"
        return f"wrote the reward model of step {info.env_step} ({trained}) to {out}"

    return run_command("export", export, (TrainedRunError, WeightsFileError))
