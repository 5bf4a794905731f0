"""`rune experiment`: a grid of runs (tasks x algorithms x methods x variants x label budgets x seeds)
and its summary.

Every cell of the grid is an ordinary run directory, `OUT/TASK/METHOD-fFEEDBACK-sSEED` (METHOD is
prefixed `ppo-` for PrefPPO and followed by `+TECHNIQUE...` for a variant other than `none`),
trained by `rune.train.run_training` with a scripted teacher, so any cell can be inspected,
exported or resumed like a run of `rune train`. Running the same command again skips the finished
cells and resumes the others from their checkpoints.

Cells run in local processes (`--workers N`, started with spawn, one fresh process per cell) or,
with `--ray-address`, as Ray tasks, again one fresh worker process per cell (then OUT must be on a
filesystem every node shares, and rune installed on each). Afterwards `OUT/summary.md` holds the
paper's Table 1 for the grid (mean ± sample std over seeds of the final success rate), the smallest
budget at which each method's every seed reaches `SOLVED` success, and `OUT/curves/` one
learning-curve PNG per task and budget, comparing the methods.

The command line builds `ExperimentConfig` before it knows which subcommand runs, so this module
imports no more than `rune.config` does: training, plotting and Ray are imported where used.
"""

from __future__ import annotations

import concurrent.futures
import csv
import dataclasses
import importlib.util
import multiprocessing
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from rune import metrics
from rune.config import (
    PPO_METHODS,
    ConfigError,
    Method,
    TrainConfig,
    one_line,
    task_folder,
    validate,
    validate_for_task,
)
from rune.presets import apply_preset
from rune.rundir import METRICS_CSV, RunDir, RunState
from rune.store import StoreError

if TYPE_CHECKING:
    from multiprocessing.synchronize import Event as EventType

    from rune.train import LabellerFactory

Algo = Literal["sac", "ppo"]

SUCCESS, RETURN, TRAIN_SUCCESS = metrics.EVAL_SUCCESS, metrics.EVAL_RETURN, metrics.TRAIN_SUCCESS

LABELS: dict[tuple[str, str], str] = {
    ("sac", "pebble"): "PEBBLE",
    ("sac", "rune"): "PEBBLE + RUNE",
    ("sac", "statent"): "PEBBLE + StateEnt",
    ("sac", "disagreement"): "PEBBLE + Disagreement",
    ("sac", "icm"): "PEBBLE + ICM",
    ("sac", "task-reward"): "SAC with task reward",
    ("ppo", "pebble"): "PrefPPO",
    ("ppo", "rune"): "PrefPPO + RUNE",
}
"""How the summary names each (algorithm, method), as the paper does."""

TECHNIQUES: dict[str, dict[str, object]] = {
    "policy-aligned": {"selector": "policy-aligned"},
    "hybrid-replay": {"hybrid_replay": 0.5},
    "crop": {"augment": "crop"},
    "pseudo-labels": {"pseudo_labels": True},
}
"""The fewer-labels techniques `--variants` combine, each as the `TrainConfig` options it sets, at
the reference values (QPA's policy-aligned queries and hybrid replay, SURF's temporal crops and
pseudo-labels); their other options (`--base.crop-steps`, `--base.pseudo-threshold`, ...) come
from `--base`."""

NO_VARIANT = "none"
"""The variant that adds no technique to `--base`."""


def variant_techniques(variant: str) -> tuple[str, ...]:
    """The techniques of a variant (`none`, or names of `TECHNIQUES` joined by `+`), in the
    registry's order, so that two spellings of one variant name one run directory."""
    if variant == NO_VARIANT:
        return ()
    names = variant.split("+")
    unknown = [name for name in names if name not in TECHNIQUES]
    if unknown or len(set(names)) != len(names):
        what = f"unknown technique {unknown[0]!r}" if unknown else "a technique named twice"
        raise ConfigError(
            f"--variants {variant!r}: {what}; give {NO_VARIANT} or techniques joined by +, "
            f"from {', '.join(TECHNIQUES)} (for example policy-aligned+hybrid-replay)"
        )
    return tuple(name for name in TECHNIQUES if name in names)


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """A grid of headless runs with a scripted teacher, and its summary table and learning curves."""

    out: Path = Path("experiments")
    """Directory of the grid: a run directory per cell, summary.md and curves/."""
    tasks: tuple[str, ...] = ("door-close-v3",)
    """Tasks, of any family (`door-close-v3`, `gym:HalfCheetah-v5`, `dmc:walker-walk`, `module:...`)."""
    methods: tuple[Method, ...] = ("rune", "pebble")
    """Exploration methods to compare."""
    algos: tuple[Algo, ...] = ("sac",)
    """RL algorithms: `sac` (PEBBLE) and/or `ppo` (PrefPPO, which runs rune and pebble only)."""
    variants: tuple[str, ...] = (NO_VARIANT,)
    """Fewer-labels variants of every method: `none`, or techniques joined by `+` from
    policy-aligned, hybrid-replay (QPA), crop and pseudo-labels (SURF); for example
    `--variants none policy-aligned+hybrid-replay+crop+pseudo-labels`."""
    feedback: tuple[int, ...] = (1000,)
    """Label budgets."""
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """Seeds; each (task, algo, method, budget) is run once per seed."""
    base: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    """Every other option of the runs (`--base.steps`, `--base.sac.hidden`, ...); no progress bars."""
    workers: int = 1
    """Cells trained at once in local processes; each gets cores / workers torch threads unless
    `--base.threads` says otherwise. On Ray each cell asks for a CPU per thread (and a GPU unless
    `--base.device` is cpu), so a node runs as many cells at once as its CPUs hold."""
    ray_address: str | None = None
    """Run the cells as Ray tasks on this cluster address (`local` starts one here, `auto` joins the
    running one, `ray://HOST:10001` connects a Ray client)."""
    summary_only: bool = False
    """Train nothing: summarise what the run directories already hold."""


@dataclasses.dataclass(frozen=True)
class Cell:
    """One run of the grid."""

    task: str
    """MetaWorld task."""
    algo: Algo
    """RL algorithm."""
    method: Method
    """Exploration method."""
    feedback: int
    """Label budget."""
    seed: int
    """Seed."""
    techniques: tuple[str, ...] = ()
    """Fewer-labels techniques on top of the method (names of `TECHNIQUES`, in its order)."""

    @property
    def method_key(self) -> str:
        """The method as directories name it: `rune`, `ppo-rune` for PrefPPO, then `+crop` and
        the like for each technique."""
        return "+".join((self._algo_method, *self.techniques))

    @property
    def label(self) -> str:
        """The method as the summary names it."""
        return " + ".join((LABELS.get((self.algo, self.method), self._algo_method), *self.techniques))

    @property
    def _algo_method(self) -> str:
        return self.method if self.algo == "sac" else f"{self.algo}-{self.method}"

    def run_dir(self, out: Path) -> Path:
        """OUT/TASK/METHOD-fFEEDBACK-sSEED, TASK as a folder name (`rune.config.task_folder`)."""
        return out / task_folder(self.task) / f"{self.method_key}-f{self.feedback}-s{self.seed}"


@dataclasses.dataclass(frozen=True)
class Outcome:
    """How training one cell ended (what a worker sends back)."""

    error: str | None
    """The error as one line, or None when the run finished."""
    seconds: float
    """Wall time spent on it."""


def grid(config: ExperimentConfig) -> list[Cell]:
    """Every cell of the grid, PrefPPO's unsupported methods left out."""
    variants = list(dict.fromkeys(variant_techniques(v) for v in config.variants))
    return [
        Cell(task, algo, method, feedback, seed, techniques)
        for task in config.tasks
        for feedback in config.feedback
        for algo in config.algos
        for method in config.methods
        if algo == "sac" or method in PPO_METHODS
        for techniques in variants
        for seed in config.seeds
    ]


def cell_config(config: ExperimentConfig, cell: Cell, resume: bool) -> TrainConfig:
    """The `TrainConfig` of one cell: the base options, its techniques' and its own, then the
    settings `--base.preset` takes from the cell's task and budget."""
    threads = config.base.threads or max(1, (os.cpu_count() or 1) // max(1, config.workers))
    options = {name: value for t in cell.techniques for name, value in TECHNIQUES[t].items()}
    run = dataclasses.replace(
        config.base,
        **options,  # type: ignore[arg-type]
        task=cell.task,
        algo=cell.algo,
        method=cell.method,
        feedback=cell.feedback,
        seed=cell.seed,
        run_dir=cell.run_dir(config.out),
        resume=resume,
        progress=False,
        threads=threads,
    )
    return apply_preset(run)[0]


def cell_state(run_dir: Path) -> RunState:
    """Whether a cell is still to start, finished, resumable, or to start again from scratch
    (`RunDir.state`): a run that died before its first checkpoint has nothing to resume."""
    return RunDir(run_dir).state()


ORPHAN_POLL_SECONDS = 1.0
"""How often a local worker checks that the `rune experiment` that started it is still there, and
that it has not asked its workers to stop."""

_stopping: EventType | None = None
"""Set by the grid's process when it is interrupted (`run_local`); None outside its workers."""


def _start_worker(stopping: EventType) -> None:
    """A local worker's start. Ctrl-C reaches every process of the terminal's group, workers too;
    they leave it to the grid's process, which asks them to stop through `stopping`, so that each
    checkpoints between two steps rather than dying wherever the interrupt finds it."""
    global _stopping
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _stopping = stopping


def train_cell(config: TrainConfig, labeller_factory: LabellerFactory) -> Outcome:
    """Train one cell to the end in this process (the function workers run).

    A worker outlives its parent when that is killed (a signal reaches the parent alone), and would
    train on unseen, holding its run's lock. So it watches its parent, and once that is gone, or
    has asked its workers to stop (it was interrupted), it checkpoints between two steps and
    stops: the cell resumes when the grid is run again.
    """
    from rune.train import Stopped, StopSignal, run_training

    start, stop = time.monotonic(), StopSignal()
    parent = os.getppid()

    def watch() -> None:
        while not stop.wait(ORPHAN_POLL_SECONDS):
            if os.getppid() != parent or (_stopping is not None and _stopping.is_set()):
                stop.set()

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    try:
        run_training(config, labeller_factory, stop)
    except Stopped as stopped:
        return Outcome(f"stopped ({stopped}); it resumes when the grid runs again", time.monotonic() - start)
    except Exception as error:
        return Outcome(one_line(error), time.monotonic() - start)
    finally:
        stop.set()
    return Outcome(None, time.monotonic() - start)


Report = Callable[[TrainConfig, Outcome], None]
"""Called once per cell as it ends."""


def run_local(
    configs: Sequence[TrainConfig], workers: int, report: Report, labeller_factory: LabellerFactory
) -> None:
    """Train `configs` in `workers` spawned processes, a fresh process per cell.

    Interrupted (Ctrl-C, or SIGINT to this process alone), it asks the running cells to stop, and
    returns once each has checkpointed; the cells not yet started do not start."""
    context = multiprocessing.get_context("spawn")
    stopping = context.Event()
    pool = concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=context, max_tasks_per_child=1, initializer=_start_worker, initargs=(stopping,)
    )
    try:
        futures = {pool.submit(train_cell, c, labeller_factory): c for c in configs}
        for future in concurrent.futures.as_completed(futures):
            try:
                outcome = future.result()
            except Exception as error:  # the worker process died (killed, out of memory)
                outcome = Outcome(one_line(error), float("nan"))
            report(futures[future], outcome)
    except KeyboardInterrupt:
        stopping.set()
        print("rune experiment: stopping: each running cell checkpoints first", file=sys.stderr, flush=True)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


class RayClusterError(RuntimeError):
    """`--ray-address` was given but Ray is not installed, its cluster cannot be reached, or no node of
    it can hold a run."""


def ray_resources(config: TrainConfig) -> dict[str, float]:
    """What one cell asks Ray for: a CPU per torch thread, and a GPU unless it trains on the CPU (Ray
    hides the GPUs from tasks that ask for none)."""
    return {"CPU": float(config.threads or 1), "GPU": 0.0 if config.device == "cpu" else 1.0}


_FEWER = {
    "CPU": "fewer --base.threads (by default this machine's cores / --workers)",
    "GPU": "--base.device cpu",
}
"""How to ask Ray for less of each resource."""


def check_fits(need: dict[str, float], nodes: Sequence[dict[str, float]]) -> None:
    """Raise unless some node holds `need`: Ray would keep a task that fits nowhere pending forever
    (so an autoscaling cluster needs such a node up when the grid starts)."""

    def fits(names: Iterable[str], node: dict[str, float]) -> bool:
        return all(node.get(name, 0.0) >= need[name] for name in names)

    if any(fits(need, node) for node in nodes):
        return
    asked = [name for name, amount in need.items() if amount]
    short = [name for name in asked if not any(fits([name], node) for node in nodes)] or asked
    largest = max(nodes, key=lambda node: node.get("CPU", 0.0), default={})
    raise RayClusterError(
        f"each run asks Ray for {', '.join(f'{need[n]:g} {n}' for n in asked)}, which no node of the "
        f"cluster has (the largest: {', '.join(f'{largest.get(n, 0.0):g} {n}' for n in need)}): "
        f"give {' or '.join(_FEWER[n] for n in short)}"
    )


def run_ray(
    configs: Sequence[TrainConfig], address: str, report: Report, labeller_factory: LabellerFactory
) -> None:
    """Train `configs` as Ray tasks, a fresh worker process per cell, each asking for `ray_resources`.

    A task is never retried: a retry would start the run again over its own directory. A worker that
    dies is reported like a failed run, which the next command resumes from its checkpoint.
    """
    import ray

    try:
        ray.init(address=address)
    except ConnectionError as error:  # a Ray client's message ends in the server's traceback: keep its end
        last = str(error).strip().splitlines()[-1:]
        raise RayClusterError(f"--ray-address {address}: {''.join(last)}") from None
    try:
        nodes = [node["Resources"] for node in ray.nodes() if node["Alive"]]
        needs = [ray_resources(c) for c in configs]
        for need in needs:
            check_fits(need, nodes)
        task = ray.remote(max_calls=1, max_retries=0)(train_cell)
        pending = {
            task.options(num_cpus=need["CPU"], num_gpus=need["GPU"]).remote(c, labeller_factory): c
            for c, need in zip(configs, needs, strict=True)
        }
        while pending:
            (done,), _ = ray.wait(list(pending), num_returns=1)
            try:
                outcome = ray.get(done)
            except ray.exceptions.RayError as error:  # the task's worker died (killed, out of memory)
                outcome = Outcome(one_line(error), float("nan"))
            report(pending.pop(done), outcome)
    finally:
        ray.shutdown()


# --------------------------------------------------------------------------------------------------
# Summary
# --------------------------------------------------------------------------------------------------


def read_metrics(path: Path) -> dict[str, dict[int, float]]:
    """A run's metrics.csv as name -> {step: value}; a step logged twice (after a resume) keeps the last."""
    series: dict[str, dict[int, float]] = {}
    if not path.exists():
        return series
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            series.setdefault(row["name"], {})[int(row["step"])] = _number(row["value"])
    return series


_FLAGS = {"True": 1.0, "False": 0.0}
"""How metrics.csv spells flags logged as Python bools."""


def _number(text: str) -> float:
    return _FLAGS[text] if text in _FLAGS else float(text)


FINAL_EVALUATIONS = 3
"""The results protocol: a run's final success rate is the mean over its last 3 evaluations."""

PROTOCOL_EPISODES = 10
"""Evaluation episodes the results protocol asks for at least."""


@dataclasses.dataclass(frozen=True)
class FinalResult:
    """A finished run's outcome in the results protocol, declared before any run.

    Over the last `FINAL_EVALUATIONS` evaluations: the deterministic policy's mean success rate
    and true return, and beside them the success rate of the training episodes (the stochastic
    policy, as it explored) that ended over the same span, that is after the evaluation before
    those three (or from the start).
    """

    success: float
    """Mean success rate of the last evaluations (NaN for a task without a success flag)."""
    ret: float
    """Mean true return of the last evaluations."""
    train_success: float
    """Fraction of the training episodes over the same span that succeeded (NaN if none ended)."""

    @classmethod
    def of(cls, metrics: dict[str, dict[int, float]]) -> FinalResult | None:
        """The run's final result, or None when it has fewer than `FINAL_EVALUATIONS` evaluations."""
        success, returns = metrics.get(SUCCESS, {}), metrics.get(RETURN, {})
        steps = sorted(success or returns)  # a task without a success flag logs only returns
        if len(steps) < FINAL_EVALUATIONS:
            return None
        last = steps[-FINAL_EVALUATIONS:]
        since = steps[-FINAL_EVALUATIONS - 1] if len(steps) > FINAL_EVALUATIONS else 0
        train = [v for step, v in metrics.get(TRAIN_SUCCESS, {}).items() if since < step <= last[-1]]
        return cls(
            success=sum(success[s] for s in last) / len(last) if success else float("nan"),
            ret=sum(returns[s] for s in last if s in returns) / max(1, sum(s in returns for s in last)),
            train_success=sum(train) / len(train) if train else float("nan"),
        )


@dataclasses.dataclass(frozen=True)
class CellResult:
    """What a cell's run directory says about it."""

    cell: Cell
    """The cell."""
    finished: bool
    """Whether its run reached its step budget."""
    metrics: dict[str, dict[int, float]]
    """Its metrics, name -> {step: value}."""

    @property
    def final(self) -> FinalResult | None:
        """The run's result in the results protocol, once it has finished."""
        return FinalResult.of(self.metrics) if self.finished else None


def collect_results(config: ExperimentConfig) -> list[CellResult]:
    """Read every cell's run directory."""
    results = []
    for cell in grid(config):
        run_dir = cell.run_dir(config.out)
        finished = cell_state(run_dir) == "finished"
        results.append(CellResult(cell, finished, read_metrics(run_dir / METRICS_CSV)))
    return results


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0 for a single value)."""
    n = len(values)
    mean = sum(values) / n
    return mean, (sum((v - mean) ** 2 for v in values) / (n - 1)) ** 0.5 if n > 1 else 0.0


def _groups(results: Iterable[CellResult]) -> dict[tuple[str, int, str], list[CellResult]]:
    """Results by (task, feedback, method label), seeds together, in grid order."""
    groups: dict[tuple[str, int, str], list[CellResult]] = {}
    for r in results:
        groups.setdefault((r.cell.task, r.cell.feedback, r.cell.label), []).append(r)
    return groups


def _cell_text(values: Sequence[float], digits: int) -> str:
    if not values:
        return "–"
    mean, std = mean_std(values)
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def summary_table(results: Sequence[CellResult]) -> str:
    """Markdown table of the results protocol per (task, feedback, method): mean ± sample std over
    the finished seeds of each run's `FinalResult`."""
    lines = [
        "| Task | Feedback | Method | Success rate | Training success | Return | Seeds |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    for (task, feedback, label), group in _groups(results).items():
        finals = [f for r in group if (f := r.final) is not None]
        train = [f.train_success for f in finals if f.train_success == f.train_success]  # NaN-free
        success = [f.success for f in finals if f.success == f.success]  # none without a success flag
        returns = [f.ret for f in finals]
        lines.append(
            f"| {task} | {feedback} | {label} | {_cell_text(success, 2)} | {_cell_text(train, 2)} | "
            f"{_cell_text(returns, 0)} | {len(finals)}/{len(group)} |"
        )
    return "\n".join(lines)


SOLVED = 0.9
"""Final success rate at which a run counts as having solved its task."""


def smallest_budgets(results: Sequence[CellResult]) -> str:
    """Markdown table: per (task, method), the smallest budget of the grid at which every seed's
    final success rate reaches `SOLVED`, among the budgets whose seeds have all finished."""
    budgets: dict[tuple[str, str], dict[int, list[CellResult]]] = {}
    for (task, feedback, label), group in _groups(results).items():
        budgets.setdefault((task, label), {})[feedback] = group
    lines = [
        f"| Task | Method | Smallest budget with every seed >= {SOLVED} | Budgets with every seed finished |",
        "|---|---|---:|---|",
    ]
    for (task, label), groups in budgets.items():
        done = {
            feedback: finals
            for feedback, group in sorted(groups.items())
            if len(finals := [f for r in group if (f := r.final) is not None]) == len(group)
        }
        solved = [feedback for feedback, finals in done.items() if all(f.success >= SOLVED for f in finals)]
        flagless = any(f.success != f.success for finals in done.values() for f in finals)
        smallest = str(solved[0]) if solved else "no success flag" if flagless else "none"
        lines.append(f"| {task} | {label} | {smallest} | {', '.join(map(str, done)) or 'none yet'} |")
    return "\n".join(lines)


def plot_curves(results: Sequence[CellResult], out: Path) -> list[Path]:
    """One PNG per (task, feedback): success rate and true return against env steps, a line per method
    (mean over the seeds that reached each step, band ± one std)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    panels: dict[tuple[str, int], dict[str, list[CellResult]]] = {}
    for (task, feedback, label), group in _groups(results).items():
        panels.setdefault((task, feedback), {})[label] = group
    paths = []
    for (task, feedback), methods in panels.items():
        logged = {name for group in methods.values() for r in group for name in r.metrics}
        # A task without a success flag (gymnasium's, the suite's) gets its return panel alone.
        shown = [(n, t) for n, t in ((SUCCESS, "success rate"), (RETURN, "true return")) if n in logged]
        shown = shown or [(SUCCESS, "success rate"), (RETURN, "true return")]
        fig, grid_axes = plt.subplots(
            1, len(shown), figsize=(5 * len(shown), 3.8), constrained_layout=True, squeeze=False
        )
        axes = grid_axes[0]
        fig.suptitle(f"{task}, {feedback} labels")
        for ax, (name, title) in zip(axes, shown, strict=True):
            for label, group in methods.items():
                steps, mean, std = _curve([r.metrics.get(name, {}) for r in group])
                if steps:
                    (line,) = ax.plot(steps, mean, label=label)
                    low = [m - s for m, s in zip(mean, std, strict=True)]
                    high = [m + s for m, s in zip(mean, std, strict=True)]
                    ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
            ax.set(xlabel="environment steps", ylabel=title)
            ax.grid(alpha=0.3)
        if shown[0][0] == SUCCESS:
            axes[0].set_ylim(-0.05, 1.05)
        # No line when no seed of the panel logged yet.
        for ax in axes:
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="best", fontsize="small")
                break
        path = out / f"{task_folder(task)}-f{feedback}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def _curve(series: Sequence[dict[int, float]]) -> tuple[list[int], list[float], list[float]]:
    """Steps, mean and std over the seeds' series, at every step any seed logged."""
    per_step: dict[int, list[float]] = {}
    for one in series:
        for step, value in one.items():
            per_step.setdefault(step, []).append(value)
    steps = sorted(per_step)
    stats = [mean_std(per_step[s]) for s in steps]
    return steps, [m for m, _ in stats], [s for _, s in stats]


def base_uses(base: TrainConfig, options: dict[str, object]) -> bool:
    """Whether `base` sets every one of a technique's `options` (so each cell has it)."""
    return all(getattr(base, name) == value for name, value in options.items())


def ran_on(config: ExperimentConfig) -> str:
    """What the grid's runs ran with, from their stored configurations: the preset and the versions
    of what their results depend on (each distinct combination once)."""
    combinations = set()
    for cell in grid(config):
        files = RunDir(cell.run_dir(config.out))
        if not files.store_file.is_file():
            continue
        try:
            record = files.stored_run().config
        except StoreError:
            continue
        versions = record.get("versions")
        ran = ", ".join(f"{name} {v}" for name, v in versions.items()) if versions else "no versions recorded"
        combinations.add(f"preset `{record.get('preset', 'none')}`, {ran}")
    return "Ran with " + "; ".join(sorted(combinations)) + "." if combinations else "No run has started yet."


def seeds_on_disk(config: ExperimentConfig) -> tuple[int, ...]:
    """The grid's seeds and those of every other seed's run directory of its cells already in OUT:
    a grid run a seed per command (two at a time, say) is summarised whole by each."""
    seeds = set(config.seeds)
    for cell in grid(dataclasses.replace(config, seeds=(0,))):
        name = cell.run_dir(config.out).name.removesuffix("-s0")
        for run_dir in cell.run_dir(config.out).parent.glob(f"{name}-s*"):
            seed = run_dir.name.removeprefix(f"{name}-s")
            if seed.isdigit() and run_dir.is_dir():
                seeds.add(int(seed))
    return tuple(sorted(seeds))


def write_summary(config: ExperimentConfig) -> str:
    """Write OUT/summary.md and OUT/curves/*.png from the run directories of the grid's cells with
    every seed found there (`seeds_on_disk`); return the markdown."""
    config = dataclasses.replace(config, seeds=seeds_on_disk(config))
    results = collect_results(config)
    curves = plot_curves(results, config.out / "curves")
    base = config.base
    short = "" if base.eval_episodes >= PROTOCOL_EPISODES else f"; the protocol asks {PROTOCOL_EPISODES}"
    in_base = [name for name, options in TECHNIQUES.items() if base_uses(base, options)]
    also = f" Every run also has {', '.join(in_base)}, from `--base`." if in_base else ""
    text = "\n".join(
        [
            "# Experiment summary",
            "",
            f"Results protocol: a run's success rate and true return are those of the deterministic policy "
            f"averaged over its last {FINAL_EVALUATIONS} evaluations ({base.eval_episodes} episodes each, "
            f"every {base.eval_every} environment steps, {base.steps} in all"
            f"{short});"
            f" training success is the share of training episodes that succeeded over the same span (a task"
            f" without a success flag, gymnasium's or the DeepMind Control Suite's, shows – there, and its"
            f" return is the statistic). Each "
            f"cell is the mean ± sample std over its finished seeds (the Seeds column); teacher "
            f"`{base.teacher.name}`.{also}",
            "",
            ran_on(config),
            "",
            summary_table(results),
            "",
            smallest_budgets(results),
            "",
            *[f"![{p.stem}](curves/{p.name})" for p in curves],
            "",
        ]
    )
    (config.out / "summary.md").write_text(text)
    return text


# --------------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------------


PER_CELL = {
    "task": "tasks",
    "algo": "algos",
    "method": "methods",
    "feedback": "feedback",
    "seed": "seeds",
    "run_dir": "out",
    "resume": None,
}
"""Options of `base` that each cell sets, and the grid option to use instead."""


def _check(config: ExperimentConfig) -> None:
    """Every cell's options must be valid before any training starts."""
    from rune.families import check_task

    defaults = TrainConfig()
    for name, instead in PER_CELL.items():
        if getattr(config.base, name) != getattr(defaults, name):
            flag = name.replace("_", "-")
            hint = f": use --{instead}" if instead else " (cells resume by themselves)"
            raise ConfigError(f"--base.{flag} is set per cell{hint}")
    for task in config.tasks:
        check_task(task)
    if config.ray_address is not None and importlib.util.find_spec("ray") is None:
        raise RayClusterError("--ray-address needs Ray: pip install 'rune-hitl[ray]'")
    if config.workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {config.workers}")
    if config.base.teacher.human:
        raise ConfigError("--teacher human needs people: experiments use scripted teachers")
    cells = grid(config)
    if not cells:
        raise ConfigError("the grid is empty: give at least one task, algo, method, variant, budget and seed")
    notes = set()
    checked = set()
    for cell in cells:
        run = cell_config(config, cell, resume=False)
        validate(run)
        if run.task not in checked:  # each task opened once: its cells share the options checked
            validate_for_task(run)
            checked.add(run.task)
        notes.update(apply_preset(run)[1])  # the preset already applied: what the base changed
    for note in sorted(notes):
        print(f"rune experiment: note: {note}", file=sys.stderr)


def _pending(config: ExperimentConfig) -> tuple[list[TrainConfig], int]:
    """Configs of the cells still to train (directories of runs that cannot resume are cleared) and
    the number already finished. A finished cell of fewer steps than `--base.steps` resumes and
    trains on to them."""
    todo, finished = [], 0
    for cell in grid(config):
        run_dir = cell.run_dir(config.out)
        state = cell_state(run_dir)
        if state == "finished":
            stored = RunDir(run_dir).stored_config(RunDir(run_dir).stored_run().config)
            if stored.steps >= cell_config(config, cell, resume=False).steps:
                finished += 1
                continue
            state = "resume"
        if state == "restart":
            print(f"rune experiment: {run_dir} stopped before its first checkpoint: starting it again")
            shutil.rmtree(run_dir)
        run = cell_config(config, cell, resume=state == "resume")
        if state == "resume":  # as it was started: a changed --base is refused before anything trains
            run = RunDir(run_dir).resumed_config(run, RunDir(run_dir).stored_run().config, flags="--base.")
        todo.append(run)
    return todo, finished


def _train(config: ExperimentConfig, labeller_factory: LabellerFactory) -> int:
    """Train every unfinished cell; return how many failed."""
    todo, finished = _pending(config)
    print(f"rune experiment: {len(todo)} runs to train, {finished} already finished, in {config.out}")
    failures = 0
    ended = 0

    def report(run: TrainConfig, outcome: Outcome) -> None:
        nonlocal failures, ended
        ended += 1
        where = run.resolved_run_dir().relative_to(config.out)
        status = f"failed: {outcome.error}" if outcome.error else "finished"
        print(f"[{ended}/{len(todo)}] {where} {status} ({outcome.seconds / 60:.1f} min)", flush=True)
        failures += outcome.error is not None

    if todo and config.ray_address is not None:
        run_ray(todo, config.ray_address, report, labeller_factory)
    elif todo:
        run_local(todo, min(config.workers, len(todo)), report, labeller_factory)
    return failures


def experiment_main(config: ExperimentConfig, labeller_factory: LabellerFactory) -> int:
    """`rune experiment`: train the grid's unfinished cells, then write and print the summary.

    `labeller_factory` builds each cell's scripted teacher; it must be a module-level function, as
    it travels to the worker processes (and Ray's) by name.
    """
    from rune.tasks import UnknownTaskError

    # Absolute, so the run directories mean the same to every worker (Ray's run elsewhere).
    config = dataclasses.replace(config, out=config.out.absolute())
    try:
        _check(config)
        failures = 0 if config.summary_only else _train(config, labeller_factory)
    except (UnknownTaskError, ConfigError, RayClusterError, StoreError) as error:
        print(f"rune experiment: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rune experiment: interrupted; run the same command again to continue", file=sys.stderr)
        return 130
    print(write_summary(config))
    if failures:
        print(f"rune experiment: {failures} runs failed; run the command again to retry", file=sys.stderr)
    return 1 if failures else 0
