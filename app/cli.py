"""The `rune` console script: the launcher that alone wires `rune`, `teachers` and `app` together.

The library (`rune/`) knows neither the web app nor the scripted teachers; each command here
hands the library what it needs of them (the labeller of a run, the app's server).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import tyro

from app.config import ServeConfig
from rune.config import ConfigError, TrainConfig
from rune.experiment import ExperimentConfig
from rune.offline import FitRewardConfig
from rune.store import StoreError


@dataclasses.dataclass(frozen=True)
class ExportArgs:
    """Write what a run has taught and learned: its labelled pairs as a dataset (.npz, .jsonl or
    .parquet, chosen by the file name), its latest reward model, its latest policy."""

    run_dir: tyro.conf.Positional[Path]
    """The run directory holding store.sqlite."""
    out: Path | None = None
    """Labels: a .npz (arrays for training), a .jsonl (one record per answered query) or a .parquet
    (the JSONL's records as a table, for Hugging Face datasets, pandas, polars)."""
    reward: Path | None = None
    """The latest reward ensemble, as a .safetensors reward file (`rune.wrappers.LearnedReward`)."""
    policy: Path | None = None
    """The latest SAC actor, as a .safetensors policy file (`rune.policy.load_policy`)."""


@dataclasses.dataclass(frozen=True)
class ImportArgs:
    """Seed a new run directory with the labels of an exported dataset."""

    path: tyro.conf.Positional[Path]
    """A dataset written by `rune export` (.npz, .jsonl or .parquet)."""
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
class PlayArgs:
    """Play evaluation episodes of a run's latest policy (or of a policy file) into a captioned video."""

    run_dir: tyro.conf.Positional[Path | None] = None
    """The run directory whose latest checkpoint plays."""
    out: Path = Path("play.mp4")
    """Output video: .mp4 (H.264) or .gif."""
    policy: Path | None = None
    """A policy file (`rune export --policy`) to play instead of a run's checkpoint."""
    episodes: int = 3
    """Episodes, one after another."""
    seed: int | None = None
    """Seed of the episodes' placements; default: the run's evaluation seed."""
    sampled: bool = False
    """Sample actions as training does, instead of the policy's mode as evaluations do."""
    width: int = 224
    """Frame width."""
    height: int = 224
    """Frame height."""
    fps: float = 20
    """Playback frames per second."""


def _teacher_error(command: str, config: TrainConfig) -> int | None:
    """Exit status 2 with one line when `config` names no known teacher; None when it does."""
    from teachers import check_teacher

    try:
        check_teacher(config)
    except ConfigError as error:
        print(f"rune {command}: {error}", file=sys.stderr)
        return 2
    return None


def resumed_train_config(config: TrainConfig, args: list[str]) -> TrainConfig:
    """`rune train --resume`'s configuration: the run's stored one, with the options `args` gives.

    The command line is parsed again with the stored configuration as its defaults, so an option
    left out means "as the run was", not tyro's default; `RunDir.resumed_config` then refuses any
    given option that differs from the stored run, unless it may change mid-run.

    Raises:
        StoreError: Nothing to resume, or a store that cannot be read; the message says what to do.
    """
    from rune.rundir import RunDir

    files = RunDir(config.resolved_run_dir())
    stored = files.stored_config(files.stored_run().config)
    given: TrainConfig = tyro.cli(TrainConfig, args=args, default=stored, prog="rune train")
    return dataclasses.replace(given, run_dir=files.path, resume=True)


def with_preset(config: TrainConfig, defaults: TrainConfig) -> TrainConfig:
    """A new run's configuration with its `--preset` applied (a resumed run keeps its stored one)."""
    from rune.presets import apply_preset

    if config.resume:
        return config
    config, notes = apply_preset(config, defaults)
    for note in notes:
        print(f"rune: note: {note}", file=sys.stderr)
    return config


def _train(config: TrainConfig) -> int:
    from rune.train import train_main
    from teachers import labeller_for

    config = with_preset(config, TrainConfig())
    return _teacher_error("train", config) or train_main(config, labeller_for)


def _experiment(config: ExperimentConfig) -> int:
    from rune.experiment import experiment_main
    from teachers import labeller_for

    return _teacher_error("experiment", config.base) or experiment_main(config, labeller_for)


def _serve(config: ServeConfig) -> int:
    from app.config import SITTING_RUN
    from app.server import serve_main

    config = dataclasses.replace(config, train=with_preset(config.train, SITTING_RUN))
    return _teacher_error("serve", config.train) or serve_main(config)


def _export(args: ExportArgs) -> int:
    from rune.dataset import export_main
    from rune.offline import export_reward_main
    from rune.policy import export_policy_main

    if args.out is None and args.reward is None and args.policy is None:
        print("rune export: give --out LABELS, --reward FILE or --policy FILE (or several)", file=sys.stderr)
        return 2
    status = 0 if args.out is None else export_main(args.run_dir, args.out)
    if args.reward is not None:
        status = status or export_reward_main(args.run_dir, args.reward)
    if args.policy is not None:
        status = status or export_policy_main(args.run_dir, args.policy)
    return status


def _import(args: ImportArgs) -> int:
    from rune.dataset import import_main

    return import_main(args.path, args.run_dir)


def _fit_reward(args: FitRewardConfig) -> int:
    from rune.offline import fit_reward_main

    return fit_reward_main(args)


def _render(args: RenderArgs) -> int:
    from rune.render import render_main

    return render_main(
        args.run_dir, args.out, query=args.query, segment=args.segment, width=args.width, height=args.height
    )


def _play(args: PlayArgs) -> int:
    from rune.render.play import PlaySettings, play_main

    settings = PlaySettings(args.episodes, args.seed, args.sampled, args.width, args.height, args.fps)
    return play_main(args.run_dir, args.out, args.policy, settings)


def main(argv: list[str] | None = None) -> None:
    """Entry point of the `rune` console script."""
    commands = {
        "train": TrainConfig,
        "experiment": ExperimentConfig,
        "serve": ServeConfig,
        "export": ExportArgs,
        "import": ImportArgs,
        "render": RenderArgs,
        "play": PlayArgs,
        "fit-reward": FitRewardConfig,
    }
    argv = sys.argv[1:] if argv is None else argv
    args = tyro.extras.subcommand_cli_from_dict(commands, args=argv, prog="rune")  # type: ignore[arg-type]
    if isinstance(args, TrainConfig) and args.resume:
        try:
            args = resumed_train_config(args, argv[argv.index("train") + 1 :])
        except StoreError as error:
            print(f"rune train: {error}", file=sys.stderr)
            sys.exit(2)
    handlers = {
        TrainConfig: _train,
        ExperimentConfig: _experiment,
        ServeConfig: _serve,
        ExportArgs: _export,
        ImportArgs: _import,
        RenderArgs: _render,
        PlayArgs: _play,
        FitRewardConfig: _fit_reward,
    }
    sys.exit(handlers[type(args)](args))  # type: ignore[operator]
