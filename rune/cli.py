from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import tyro

from app.config import ServeConfig
from rune.config import TrainConfig
from rune.experiment import ExperimentConfig, experiment_main


@dataclasses.dataclass(frozen=True)
class ExportArgs:
    """Write a run's labelled pairs as a dataset (.npz or .jsonl, chosen by the file name)."""

    run_dir: tyro.conf.Positional[Path]
    """The run directory holding store.sqlite."""
    out: Path
    """Output file: a .npz (arrays for training) or a .jsonl (one record per answered query)."""


@dataclasses.dataclass(frozen=True)
class ImportArgs:
    """Seed a new run directory with the labels of an exported dataset."""

    path: tyro.conf.Positional[Path]
    """A dataset written by `rune export` (.npz or .jsonl)."""
    run_dir: Path
    """The run directory to create or seed."""


@dataclasses.dataclass(frozen=True)
class RenderArgs:
    """Render a stored query (both segments side by side) or one segment to a video file."""

    run_dir: tyro.conf.Positional[Path]
    """The run directory holding store.sqlite."""
    out: Path
    """Output video: .mp4 (H.264) or .gif."""
    query: int | None = None
    """Query id to render as a side-by-side pair."""
    segment: int | None = None
    """Segment id to render alone."""
    width: int = 224
    """Frame width of one segment."""
    height: int = 224
    """Frame height."""


@dataclasses.dataclass(frozen=True)
class FitRewardArgs:
    """Fit a reward ensemble to an exported dataset (.npz or .jsonl) and save it."""

    path: tyro.conf.Positional[Path]
    """A dataset written by `rune export`."""
    out: Path = Path("reward.pt")
    """Where to write the ensemble's weights (`torch.load`-able, see `load_reward`)."""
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


def _train(config: TrainConfig) -> int:
    from rune.train import train_main

    return train_main(config)


def _serve(config: ServeConfig) -> int:
    from app.server import serve_main

    return serve_main(config)


def _export(args: ExportArgs) -> int:
    from rune.dataset import export_main

    return export_main(args.run_dir, args.out)


def _import(args: ImportArgs) -> int:
    from rune.dataset import import_main

    return import_main(args.path, args.run_dir)


def _fit_reward(args: FitRewardArgs) -> int:
    from rune.offline import fit_reward_main

    return fit_reward_main(args)


def _render(args: RenderArgs) -> int:
    from rune.render import render_main

    return render_main(args.run_dir, args.out, query=args.query, segment=args.segment, width=args.width,
                       height=args.height)  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    """Entry point of the `rune` console script."""
    commands = {
        "train": TrainConfig,
        "experiment": ExperimentConfig,
        "serve": ServeConfig,
        "export": ExportArgs,
        "import": ImportArgs,
        "render": RenderArgs,
        "fit-reward": FitRewardArgs,
    }
    args = tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog="rune")  # type: ignore[arg-type]
    handlers = {
        TrainConfig: _train,
        ExperimentConfig: experiment_main,
        ServeConfig: _serve,
        ExportArgs: _export,
        ImportArgs: _import,
        RenderArgs: _render,
        FitRewardArgs: _fit_reward,
    }
    sys.exit(handlers[type(args)](args))  # type: ignore[operator]
