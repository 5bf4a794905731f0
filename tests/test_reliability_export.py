"""Exports carry each label's check and its labeller's reliability and exclusion (real store, files)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_reliability_training import RUN, labelled_run

from rune import crowd
from rune.dataset import DatasetError, export_dataset, load_dataset
from rune.store import Store


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    """Three labellers over 30 pairs, a third of them overlapped; cy (answering at random) excluded."""
    with Store.open(tmp_path / "run") as store:
        labelled_run(store, np.random.default_rng(0), 30)
        store.set_excluded(RUN, "cy", True)
    return tmp_path / "run"


def test_jsonl_and_parquet_carry_checks_reliability_and_the_exclusion(run_dir: Path, tmp_path: Path) -> None:
    with Store.open(run_dir) as store:
        every = store.labelled_queries(RUN, checks=True)
        estimate = crowd.estimate_run(store, RUN)
    assert export_dataset(run_dir, tmp_path / "out.jsonl") == len(every) > 30
    records = [json.loads(line) for line in (tmp_path / "out.jsonl").read_text().splitlines()]
    overlaps = [r for r in records if r["check"] == "overlap"]
    assert overlaps and all(r["copy_of"] is not None for r in overlaps)
    assert all(r["copy_of"] is None for r in records if r["check"] is None)
    for record in records:
        entry = estimate.get(record["annotator"])
        assert entry is not None
        assert record["annotator_eps"] == pytest.approx(entry.eps)
        assert record["annotator_eps_low"] <= record["annotator_eps"] <= record["annotator_eps_high"]
        assert record["annotator_excluded"] is (record["annotator"] == "cy")
    export_dataset(run_dir, tmp_path / "out.parquet")
    table = pq.read_table(tmp_path / "out.parquet").to_pylist()
    assert [r["check"] for r in table] == [r["check"] for r in records]
    assert [r["annotator_excluded"] for r in table] == [r["annotator_excluded"] for r in records]
    assert [r["copy_of"] for r in table] == [r["copy_of"] for r in records]


def test_npz_carries_them_and_training_from_a_file_leaves_the_excluded_out(
    run_dir: Path, tmp_path: Path
) -> None:
    export_dataset(run_dir, tmp_path / "out.npz")
    with np.load(tmp_path / "out.npz") as arrays:
        excluded, annotator = arrays["annotator_excluded"], arrays["annotator"]
        assert arrays["annotator_eps"].dtype == np.float32 and set(arrays["check"]) >= {"", "overlap"}
    assert (excluded == (annotator == "cy")).all() and excluded.any()
    for suffix in (".npz", ".jsonl", ".parquet"):
        export_dataset(run_dir, tmp_path / f"out{suffix}")
        kept = load_dataset(tmp_path / f"out{suffix}", drop_excluded=True)
        assert len(kept) == int((~excluded).sum()) and "cy" not in set(kept.annotator)
        assert len(load_dataset(tmp_path / f"out{suffix}")) == len(excluded)


def test_a_file_of_excluded_labels_only_is_refused_for_training(run_dir: Path, tmp_path: Path) -> None:
    with Store.open(run_dir) as store:
        for name in ("ada", "bo"):
            store.set_excluded(RUN, name, True)
    export_dataset(run_dir, tmp_path / "out.jsonl")
    with pytest.raises(DatasetError, match=r"every label .* is of an excluded labeller"):
        load_dataset(tmp_path / "out.jsonl", drop_excluded=True)
