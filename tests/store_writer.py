"""Synthetic store contents for the store tests, and the labeller that the SIGKILL test kills.

As a script, `python tests/store_writer.py STORE RUN_ID HOLDER` claims and labels queries until none
is left, printing each query id only after its label is committed: every id it prints must survive
a SIGKILL. The test also runs the same loop in forked children (`write_labels`), which start in
milliseconds where a fresh interpreter takes half a second.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rune.store import NewQuery, Store
from rune.types import CHOICES, Segment, TaskState

OBS_DIM, ACT_DIM, NSTATE = 39, 4, 21


def make_segment(rng: np.random.Generator, length: int = 5, episode: int = 0) -> Segment:
    """A small random segment with a small task state: MetaWorld-shaped, no MetaWorld needed."""
    state = TaskState(
        task="door-close-v3",
        task_index=int(rng.integers(50)),
        body_pos=rng.standard_normal((3, 3)),
        body_quat=rng.standard_normal((3, 4)),
        site_pos=rng.standard_normal((2, 3)),
        target_pos=rng.standard_normal(3),
    )
    return Segment(
        obs=rng.standard_normal((length, OBS_DIM), dtype=np.float32),
        act=rng.uniform(-1, 1, (length, ACT_DIM)).astype(np.float32),
        true_reward=rng.uniform(0, 10, length).astype(np.float32),
        physics=rng.standard_normal((length, NSTATE)),
        task_state=state,
        episode=episode,
        start=int(rng.integers(100)),
    )


def seed_queries(
    store: Store, run_id: str, count: int, rng: np.random.Generator, session: int = 0
) -> list[int]:
    """Add `count` pending queries over a handful of fresh segments; returns their ids."""
    segments = [store.add_segment(run_id, make_segment(rng, episode=i)) for i in range(4)]
    pairs = [NewQuery(segments[i % 4], segments[(i + 1) % 4], float(rng.random())) for i in range(count)]
    return store.add_queries(run_id, session, pairs)


def label_until_empty(
    store: Store, run_id: str, holder: str, on_label: Callable[[int], object] = lambda query_id: None
) -> list[int]:
    """Claim and label queries until none is left, calling `on_label` after each commit."""
    labelled = []
    while (query := store.claim_next(run_id, holder)) is not None:
        choice = CHOICES[query.id % len(CHOICES)]
        store.submit_label(query.id, holder, choice, annotator=holder, source="scripted")
        labelled.append(query.id)
        on_label(query.id)
    return labelled


def write_labels(store_file: Path, run_id: str, holder: str, ack_fd: int) -> None:
    """Process target: label until empty, writing each committed query id as a line to `ack_fd`."""
    with Store.open(store_file) as store:
        label_until_empty(store, run_id, holder, lambda query_id: os.write(ack_fd, f"{query_id}\n".encode()))


def claim_all(path: Path, run_id: str, holder: str, barrier: Any, results: Any) -> None:
    """Process target: once every worker is ready, label until empty and report the ids."""
    with Store.open(path) as store:
        barrier.wait()
        results.put(label_until_empty(store, run_id, holder))


def main(argv: list[str]) -> int:
    """Label until empty, printing each committed query id on its own line."""
    store_file, run_id, holder = argv
    with Store.open(store_file) as store:
        label_until_empty(store, run_id, holder, lambda query_id: print(query_id, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
