"""How fast the preference store takes labels (concurrent writer processes, and one process's round
trips), and what the trainer's count of the budget spent costs.

    .venv/bin/python bench/bench_store.py [--writers 4] [--labels-per-writer 1500] [--budget 200]

Each label is what a labeller does: `claim_next` then `submit_label`, two IMMEDIATE transactions.
The budget count is the question the trainer asks every step of the `sessions` schedule once the
budget is spent (and every 50 steps of `continuous`): how many labels count against the budget, on
a run holding `--budget` of them, by `Store.count_labels(..., skips=False)` and by the list it
replaced, `len(Store.answered_pairs(...))`.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import sqlite3
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import tyro

from rune.store import NewQuery, Store
from rune.types import Segment, TaskState

RUN = "bench"


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """Sizes of the store benchmark."""

    writers: int = 4
    """Writer processes labelling at once."""
    labels_per_writer: int = 1500
    """Labels each writer process gives."""
    round_trips: int = 2000
    """Claim-then-label round trips timed in a single process."""
    budget: int = 200
    """Labels in the run whose budget count is timed."""
    counts: int = 500
    """Budget counts timed, each way."""
    segment_length: int = 50
    """Steps per stored segment (the paper's H)."""
    directory: Path | None = None
    """Where to put the benchmark's store; None uses a temporary directory."""


def _segment(rng: np.random.Generator, length: int) -> Segment:
    state = TaskState("door-close-v3", 0, np.zeros((8, 3)), np.zeros((8, 4)), np.zeros((4, 3)), np.zeros(3))
    return Segment(
        obs=rng.standard_normal((length, 39), dtype=np.float32),
        act=rng.uniform(-1, 1, (length, 4)).astype(np.float32),
        true_reward=rng.uniform(0, 10, length).astype(np.float32),
        physics=rng.standard_normal((length, 21)),
        task_state=state,
        episode=0,
        start=0,
    )


def _seed(store_dir: Path, queries: int, segment_length: int) -> None:
    """A run with `queries` pending queries over a few stored segments."""
    rng = np.random.default_rng(0)
    with Store.open(store_dir) as store, store.transaction():
        store.create_run(RUN, {"task": "door-close-v3"})
        ids = [store.add_segment(RUN, _segment(rng, segment_length)) for _ in range(8)]
        pairs = [NewQuery(ids[i % 8], ids[(i + 1) % 8], float(rng.random())) for i in range(queries)]
        store.add_queries(RUN, 0, pairs)


def _label(store: Store, holder: str) -> None:
    query = store.claim_next(RUN, holder)
    assert query is not None, "the benchmark ran out of queries"
    store.submit_label(query.id, holder, "left", annotator=holder, source="scripted", seconds=0.0)


def _writer(store_dir: Path, holder: str, labels: int, barrier: Any, results: Any) -> None:
    """Process target: after the barrier, give `labels` labels and report the time span."""
    with Store.open(store_dir) as store:
        barrier.wait()
        start = time.perf_counter()
        for _ in range(labels):
            _label(store, holder)
        results.put((start, time.perf_counter()))


def concurrent_labels_per_second(store_dir: Path, config: BenchConfig) -> tuple[int, float]:
    """Labels given and seconds taken by `config.writers` processes labelling at once."""
    context = multiprocessing.get_context("spawn")
    barrier, results = context.Barrier(config.writers), context.Queue()
    args = [
        (store_dir, f"writer{i}", config.labels_per_writer, barrier, results) for i in range(config.writers)
    ]
    processes = [context.Process(target=_writer, args=a) for a in args]
    for process in processes:
        process.start()
    spans = [results.get(timeout=600) for _ in processes]
    for process in processes:
        process.join()
    seconds = max(end for _, end in spans) - min(start for start, _ in spans)
    return config.writers * config.labels_per_writer, seconds


def round_trips(store_dir: Path, count: int) -> np.ndarray:
    """Seconds each of `count` claim-then-label round trips took in this process."""
    with Store.open(store_dir) as store:
        times = np.empty(count)
        for i in range(count):
            start = time.perf_counter()
            _label(store, "solo")
            times[i] = time.perf_counter() - start
    return times


def budget_counts(store_dir: Path, labels: int, counts: int) -> tuple[float, float]:
    """Median seconds of one budget count on a run with `labels` labels: by SQL, and by the list."""
    with Store.open(store_dir) as store:
        for _ in range(labels):
            _label(store, "solo")
        timed = {}
        for name, count in (
            ("sql", lambda: store.count_labels(RUN, skips=False)),
            ("list", lambda: len(store.answered_pairs(RUN))),
        ):
            assert count() == labels
            times = np.empty(counts)
            for i in range(counts):
                start = time.perf_counter()
                count()
                times[i] = time.perf_counter() - start
            timed[name] = float(np.median(times))
    return timed["sql"], timed["list"]


def main(config: BenchConfig) -> None:
    """Run the cases on fresh stores and print a table."""
    with tempfile.TemporaryDirectory(dir=config.directory) as directory:
        store_dir = Path(directory)
        _seed(
            store_dir, config.writers * config.labels_per_writer + config.round_trips, config.segment_length
        )
        labels, seconds = concurrent_labels_per_second(store_dir, config)
        solo = round_trips(store_dir, config.round_trips)
    with tempfile.TemporaryDirectory(dir=config.directory) as directory:
        _seed(Path(directory), config.budget, config.segment_length)
        sql, listed = budget_counts(Path(directory), config.budget, config.counts)
    p50, p99 = np.percentile(solo, [50, 99]) * 1000
    cpus = multiprocessing.cpu_count()
    print(f"store benchmark: SQLite {sqlite3.sqlite_version}, WAL, synchronous=NORMAL, {cpus} CPUs")
    print(_row("case", "labels", "seconds", "labels/s"))
    print(
        _row(f"{config.writers} writer processes, claim + submit", labels, f"{seconds:.2f}", labels / seconds)
    )
    solo_case = "1 process, claim-to-label round trips"
    print(
        _row(solo_case, len(solo), f"{solo.sum():.2f}", len(solo) / solo.sum())
        + f"   p50 {p50:.2f} ms, p99 {p99:.2f} ms"
    )
    print(
        f"budget count on a run of {config.budget} labels, median of {config.counts}:"
        f" count_labels {sql * 1000:.3f} ms, len(answered_pairs) {listed * 1000:.3f} ms"
        f" ({listed / sql:.0f}x)"
    )


def _row(case: str, labels: object, seconds: object, rate: object) -> str:
    rate = f"{rate:.0f}" if isinstance(rate, float) else rate
    return f"{case:<40} {labels!s:>7} {seconds!s:>8} {rate!s:>9}"


if __name__ == "__main__":
    main(tyro.cli(BenchConfig))
