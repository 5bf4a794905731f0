"""Export, load and import of labelled pairs, and the errors a user sees for bad input."""

from __future__ import annotations

import datetime
import json
import sqlite3
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import sqlite_utils
from store_writer import ACT_DIM, OBS_DIM, seed_queries

from rune.dataset import (
    DATASET_SCHEMA_VERSION,
    DatasetError,
    export_dataset,
    export_main,
    import_dataset,
    import_main,
    load_dataset,
)
from rune.store import Store

RUN = "door-run"
H = 5
CHOICES = ("left", "right", "equal", "skip", "left", "right", "equal", "left")
"""The fixture run's answers, in the order asked: sessions 0 (six) and 1 (two)."""


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    """A run with eight answered queries in two sessions, one skipped, humans and a teacher."""
    run_dir = tmp_path / "run"
    rng = np.random.default_rng(0)
    with Store.open(run_dir) as store:
        store.create_run(RUN, {"task": "door-close-v3"})
        seed_queries(store, RUN, 6, rng, session=0)
        seed_queries(store, RUN, 2, rng, session=1)
        for i, choice in enumerate(CHOICES):
            holder, source = ("tab", "human") if i % 2 else ("oracle", "scripted")
            query = store.claim_next(RUN, holder)
            store.submit_label(query.id, holder, choice, annotator=holder, source=source, seconds=1.5 + i)
            if i == 5:
                store.close_session(RUN, 0)
    return run_dir


def _dump(run_dir: Path) -> str:
    """Everything stored, as SQL text, to check that a refused command changed nothing."""
    conn = sqlite3.connect(run_dir / "store.sqlite")
    try:
        return "\n".join(conn.iterdump())
    finally:
        conn.close()


# Export.


def test_npz_export_follows_the_contract(run_dir: Path, tmp_path: Path) -> None:
    assert export_dataset(run_dir, tmp_path / "pairs.npz") == 7  # the skip is left out
    with np.load(tmp_path / "pairs.npz", allow_pickle=False) as npz:
        arrays = dict(npz)
    for key in ("obs0", "obs1"):
        assert arrays[key].shape == (7, H, OBS_DIM) and arrays[key].dtype == np.float32
    for key in ("act0", "act1"):
        assert arrays[key].shape == (7, H, ACT_DIM) and arrays[key].dtype == np.float32
    assert arrays["label"].tolist() == [0.0, 1.0, 0.5, 0.0, 1.0, 0.5, 0.0]
    np.testing.assert_allclose(arrays["true_return0"], arrays["true_reward0"].sum(axis=1), rtol=1e-6)
    assert arrays["annotator"].tolist() == ["oracle", "tab", "oracle", "oracle", "tab", "oracle", "tab"]
    assert set(arrays["source"].tolist()) == {"human", "scripted"}
    meta = json.loads(str(arrays["meta"]))
    assert meta["task"] == "door-close-v3" and meta["segment_length"] == H and meta["run_id"] == RUN
    assert meta["schema_version"] == DATASET_SCHEMA_VERSION
    assert datetime.datetime.fromisoformat(meta["created_at"]).tzinfo is not None


def test_jsonl_export_has_one_record_per_answered_query(run_dir: Path, tmp_path: Path) -> None:
    assert export_dataset(run_dir, tmp_path / "pairs.jsonl") == 8
    records = [json.loads(line) for line in (tmp_path / "pairs.jsonl").read_text().splitlines()]
    assert [r["choice"] for r in records] == list(CHOICES)
    assert [r["session"] for r in records] == [0] * 6 + [1] * 2
    skip = records[3]
    assert skip["label"] is None and skip["source"] == "human" and skip["seconds"] == 4.5
    for record in records:
        assert {"query_id", "segment0_id", "segment1_id", "annotator", "score", "true_return0"} <= set(record)
        assert datetime.datetime.fromisoformat(record["created_at"]).tzinfo is not None
        assert np.array(record["obs0"]).shape == (H, OBS_DIM)


@pytest.mark.parametrize("suffix", [".jsonl", ".parquet"])
def test_every_format_loads_into_the_same_training_arrays(run_dir: Path, tmp_path: Path, suffix: str) -> None:
    export_dataset(run_dir, tmp_path / "pairs.npz")
    export_dataset(run_dir, tmp_path / f"pairs{suffix}")
    from_npz, from_jsonl = load_dataset(tmp_path / "pairs.npz"), load_dataset(tmp_path / f"pairs{suffix}")
    assert len(from_npz) == len(from_jsonl) == 7
    for name in (
        "obs0",
        "act0",
        "obs1",
        "act1",
        "label",
        "true_return0",
        "true_return1",
        "annotator",
        "source",
    ):
        np.testing.assert_array_equal(getattr(from_npz, name), getattr(from_jsonl, name))
    assert from_jsonl.meta.task == from_npz.meta.task == "door-close-v3"
    assert from_jsonl.meta.segment_length == H and from_jsonl.meta.run_id == RUN


def test_minibatches_cover_the_dataset_once(run_dir: Path, tmp_path: Path) -> None:
    export_dataset(run_dir, tmp_path / "pairs.npz")
    dataset = load_dataset(tmp_path / "pairs.npz")
    batches = list(dataset.iter_batches(3, np.random.default_rng(0)))
    assert [len(b) for b in batches] == [3, 3, 1]
    seen = np.concatenate([b.obs0 for b in batches])
    assert sorted(map(bytes, seen)) == sorted(map(bytes, dataset.obs0))


# Import.


@pytest.mark.parametrize("suffix", [".npz", ".jsonl", ".parquet"])
def test_import_then_export_gives_the_same_dataset(run_dir: Path, tmp_path: Path, suffix: str) -> None:
    original = tmp_path / f"original{suffix}"
    export_dataset(run_dir, original)
    expected = 7 if suffix == ".npz" else 8
    assert import_dataset(original, tmp_path / "seeded") == expected
    again = tmp_path / f"again{suffix}"
    export_dataset(tmp_path / "seeded", again)
    first, second = load_dataset(original), load_dataset(again)
    for name in (
        "obs0",
        "act0",
        "obs1",
        "act1",
        "label",
        "true_return0",
        "true_return1",
        "annotator",
        "source",
    ):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    with Store.open(tmp_path / "seeded") as store:
        assert store.count_labels(RUN) == expected
        assert store.claim_next(RUN, "tab") is None  # imported sessions are closed
        assert store.get_segment(1).physics.shape == (H, 0)  # datasets carry no physics


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_jsonl_import_keeps_sessions_timings_and_skips(run_dir: Path, tmp_path: Path) -> None:
    export_dataset(run_dir, tmp_path / "original.jsonl")
    import_dataset(tmp_path / "original.jsonl", tmp_path / "seeded")
    export_dataset(tmp_path / "seeded", tmp_path / "again.jsonl")
    before, after = _records(tmp_path / "original.jsonl"), _records(tmp_path / "again.jsonl")
    kept = (
        "session",
        "choice",
        "label",
        "annotator",
        "source",
        "created_at",
        "seconds",
        "score",
        "true_return1",
    )
    assert [{k: r[k] for k in kept} for r in before] == [{k: r[k] for k in kept} for r in after]

    def segment_ids(records: list[dict]) -> set[int]:
        return {r["segment0_id"] for r in records} | {r["segment1_id"] for r in records}

    # A segment shared by several queries is stored once, as in the original run.
    assert len(segment_ids(after)) == len(segment_ids(before))


def test_an_npz_import_exports_as_jsonl_with_unknowns_as_null(run_dir: Path, tmp_path: Path) -> None:
    export_dataset(run_dir, tmp_path / "pairs.npz")
    import_dataset(tmp_path / "pairs.npz", tmp_path / "seeded")
    export_dataset(tmp_path / "seeded", tmp_path / "pairs.jsonl")
    records = _records(tmp_path / "pairs.jsonl")
    assert len(records) == 7 and all(r["score"] is None and r["seconds"] is None for r in records)
    assert [r["true_return0"] for r in records] == pytest.approx(
        load_dataset(tmp_path / "pairs.npz").true_return0
    )


def test_import_refuses_a_run_that_already_has_labels(run_dir: Path, tmp_path: Path) -> None:
    export_dataset(run_dir, tmp_path / "pairs.npz")
    before = _dump(run_dir)
    with pytest.raises(DatasetError, match="already has 8 labels for run 'door-run'"):
        import_dataset(tmp_path / "pairs.npz", run_dir)
    assert _dump(run_dir) == before
    assert import_dataset(tmp_path / "pairs.npz", run_dir, run_id="second-run") == 7  # another run is fine


# Bad input through the command-line entry points: one line on stderr, exit 1, nothing changed.


def _refused(capsys: pytest.CaptureFixture[str], command: Callable[[], int], match: str) -> None:
    assert command() == 1
    out, err = capsys.readouterr()
    assert out == "" and "Traceback" not in err
    assert len(err.splitlines()) == 1 and err.startswith("rune ")
    assert match in err, err


def test_export_refuses_a_file_that_is_not_a_store(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "store.sqlite").write_text("labels,by,hand\n")
    _refused(capsys, lambda: export_main(tmp_path / "run", tmp_path / "out.npz"), "is not a SQLite database")
    assert (tmp_path / "run" / "store.sqlite").read_text() == "labels,by,hand\n"
    assert not (tmp_path / "out.npz").exists()


def test_export_refuses_a_store_from_a_newer_rune(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db = sqlite_utils.Database(run_dir / "store.sqlite")
    db.table("_sqlite_migrations").insert(
        {"migration_set": "rune.store", "name": "m999_future", "applied_at": ""}
    )
    db.close()
    before = _dump(run_dir)
    _refused(capsys, lambda: export_main(run_dir, tmp_path / "out.npz"), "upgrade rune-hitl")
    assert _dump(run_dir) == before


def test_export_refuses_a_run_with_nothing_labelled(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with Store.open(tmp_path / "run") as store:
        store.create_run(RUN, {})
        seed_queries(store, RUN, 3, np.random.default_rng(0))
    _refused(capsys, lambda: export_main(tmp_path / "run", tmp_path / "out.jsonl"), "has no labels yet")
    _refused(capsys, lambda: export_main(tmp_path / "nowhere", tmp_path / "out.jsonl"), "no store at")
    assert not (tmp_path / "out.jsonl").exists() and not (tmp_path / "nowhere").exists()


def test_export_refuses_an_unwritable_path(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "a-file").write_text("")
    _refused(capsys, lambda: export_main(run_dir, tmp_path / "a-file" / "out.npz"), "choose a writable path")
    (tmp_path / "a-dir.npz").mkdir()
    _refused(capsys, lambda: export_main(run_dir, tmp_path / "a-dir.npz"), "choose a writable path")
    assert list((tmp_path / "a-dir.npz").iterdir()) == []
    assert sorted(path.name for path in tmp_path.iterdir()) == [
        "a-dir.npz",
        "a-file",
        "run",
    ]  # no temporaries


def test_export_refuses_an_unknown_suffix(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _refused(capsys, lambda: export_main(run_dir, tmp_path / "out.csv"), "name the output .npz")
    assert not (tmp_path / "out.csv").exists()


def test_export_and_import_report_success_on_stdout(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert export_main(run_dir, tmp_path / "out.npz") == 0
    assert import_main(tmp_path / "out.npz", tmp_path / "seeded") == 0
    out, err = capsys.readouterr()
    assert err == "" and out.splitlines() == [
        f"wrote 7 labelled pairs to {tmp_path / 'out.npz'}",
        f"imported 7 labels into {tmp_path / 'seeded'}",
    ]


@pytest.mark.parametrize(
    ("name", "content", "match"),
    [
        ("garbage.npz", b"PK\x03\x04 not really a zip", "is malformed"),
        ("half.jsonl", b'{"query_id": 1, "session": 0,\n', "line 1 is malformed"),
        ("fields.jsonl", b'{"query_id": 1}\n', "missing"),
        ("empty.jsonl", b"\n", "holds no labelled pairs"),
        ("labels.csv", b"left,right\n", "rune reads the .npz, .jsonl or .parquet"),
        ("garbage.parquet", b"PAR1 not really parquet", "is malformed"),
    ],
)
def test_import_refuses_malformed_files(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, content: bytes, match: str
) -> None:
    (tmp_path / name).write_bytes(content)
    before = _dump(run_dir)
    _refused(capsys, lambda: import_main(tmp_path / name, run_dir), match)
    _refused(capsys, lambda: import_main(tmp_path / name, tmp_path / "fresh"), match)
    assert _dump(run_dir) == before and not (tmp_path / "fresh").exists()


def test_import_refuses_a_record_that_contradicts_itself(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    export_dataset(run_dir, tmp_path / "pairs.jsonl")
    lines = (tmp_path / "pairs.jsonl").read_text().splitlines()
    record = json.loads(lines[1])
    lines[1] = json.dumps({**record, "label": 0.0})  # says right, labelled as left
    (tmp_path / "edited.jsonl").write_text("\n".join(lines) + "\n")
    _refused(
        capsys, lambda: import_main(tmp_path / "edited.jsonl", tmp_path / "fresh"), "line 2 is malformed"
    )
    _refused(capsys, lambda: import_main(tmp_path / "missing.npz", tmp_path / "fresh"), "no dataset at")


def test_import_refuses_a_line_nested_too_deeply(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "deep.jsonl").write_text("[" * 100_000 + "]" * 100_000 + "\n")
    _refused(capsys, lambda: import_main(tmp_path / "deep.jsonl", tmp_path / "fresh"), "nested too deeply")
    assert not (tmp_path / "fresh").exists()


def test_import_refuses_ids_sqlite_cannot_hold_and_leaves_no_store(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    export_dataset(run_dir, tmp_path / "pairs.jsonl")
    lines = (tmp_path / "pairs.jsonl").read_text().splitlines()
    lines[0] = json.dumps({**json.loads(lines[0]), "session": 2**70})
    (tmp_path / "huge.jsonl").write_text("\n".join(lines) + "\n")
    _refused(capsys, lambda: import_main(tmp_path / "huge.jsonl", tmp_path / "fresh"), "fit in 64 bits")
    assert not (tmp_path / "fresh").exists()


def test_a_failed_import_into_a_new_directory_removes_the_store_it_made(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import rune.dataset

    export_dataset(run_dir, tmp_path / "pairs.jsonl")

    def fail(*args: object) -> None:
        raise rune.dataset.StoreError("the disk is full: free some space")

    monkeypatch.setattr(rune.dataset, "_write_pairs", fail)
    _refused(capsys, lambda: import_main(tmp_path / "pairs.jsonl", tmp_path / "fresh"), "disk is full")
    assert not (tmp_path / "fresh").exists()


def test_an_npz_with_only_the_contract_keys_loads_and_imports(run_dir: Path, tmp_path: Path) -> None:
    export_dataset(run_dir, tmp_path / "full.npz")
    with np.load(tmp_path / "full.npz") as npz:
        np.savez(tmp_path / "contract.npz", **{key: npz[key] for key in npz.files if "reward" not in key})
    dataset = load_dataset(tmp_path / "contract.npz")
    assert len(dataset) == 7 and np.isnan(dataset.true_reward0).all()
    assert import_dataset(tmp_path / "contract.npz", tmp_path / "seeded") == 7


def test_a_dataset_from_a_newer_rune_is_refused(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    export_dataset(run_dir, tmp_path / "pairs.npz")
    with np.load(tmp_path / "pairs.npz") as npz:
        arrays = dict(npz)
    arrays["meta"] = np.array(json.dumps({**json.loads(str(arrays["meta"])), "schema_version": 99}))
    np.savez(tmp_path / "future.npz", **arrays)
    _refused(capsys, lambda: import_main(tmp_path / "future.npz", tmp_path / "fresh"), "upgrade rune-hitl")


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("annotator", {"name": "ada"}, "annotator must be a string"),
        ("annotator", 7, "annotator must be a string"),
        ("seconds", 2**70, "seconds must lie in"),
        ("seconds", -1.0, "seconds must lie in"),
        ("mean_pref", 3.0, "mean_pref must lie in"),
        ("disagreement", float("inf"), "disagreement must lie in"),
    ],
)
def test_import_refuses_annotators_that_are_not_text_and_numbers_out_of_range(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], field: str, value: object, match: str
) -> None:
    export_dataset(run_dir, tmp_path / "pairs.jsonl")
    lines = (tmp_path / "pairs.jsonl").read_text().splitlines()
    lines[1] = json.dumps({**json.loads(lines[1]), field: value})
    (tmp_path / "edited.jsonl").write_text("\n".join(lines) + "\n")
    _refused(capsys, lambda: import_main(tmp_path / "edited.jsonl", tmp_path / "fresh"), match)
    assert not (tmp_path / "fresh").exists()


def test_import_refuses_an_npz_whose_annotators_are_not_text(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    export_dataset(run_dir, tmp_path / "pairs.npz")
    with np.load(tmp_path / "pairs.npz") as npz:
        arrays = dict(npz)
    arrays["annotator"] = np.arange(len(arrays["label"]))
    np.savez(tmp_path / "numbers.npz", **arrays)
    _refused(capsys, lambda: import_main(tmp_path / "numbers.npz", tmp_path / "fresh"), "annotator must be")


# Parquet: the JSONL's records as a table, for datasets, pandas and polars.


def _table_rows(path: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def test_parquet_export_holds_the_jsonl_records_with_segments_as_fixed_size_lists(
    run_dir: Path, tmp_path: Path
) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    assert export_dataset(run_dir, tmp_path / "pairs.parquet") == 8  # skips are kept, as in JSONL
    export_dataset(run_dir, tmp_path / "pairs.jsonl")
    table = pq.read_table(tmp_path / "pairs.parquet")
    records = _records(tmp_path / "pairs.jsonl")
    assert table.column_names == list(records[0])
    assert table.schema.field("obs0").type == pa.list_(pa.list_(pa.float32(), OBS_DIM), H)
    assert table.schema.field("act1").type == pa.list_(pa.list_(pa.float32(), ACT_DIM), H)
    assert table.schema.field("true_reward0").type == pa.list_(pa.float32(), H)
    rows = table.to_pylist()
    for row, record in zip(rows, records, strict=True):
        for name, value in record.items():
            if name.startswith(("obs", "act", "true_reward")):
                np.testing.assert_allclose(np.array(row[name]), np.array(value, np.float32))
            else:
                assert row[name] == value, name
    meta = json.loads(table.schema.metadata[b"rune"])
    assert meta["task"] == "door-close-v3" and meta["schema_version"] == DATASET_SCHEMA_VERSION
    assert meta["segment_length"] == H and meta["run_id"] == RUN


def test_parquet_loads_with_hugging_face_datasets(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    datasets = pytest.importorskip("datasets")  # the optional `datasets` extra
    export_dataset(run_dir, tmp_path / "pairs.parquet")
    loaded = datasets.load_dataset(
        "parquet", data_files=str(tmp_path / "pairs.parquet"), split="train", cache_dir=str(tmp_path / "hf")
    )
    assert len(loaded) == 8 and loaded["choice"] == list(CHOICES)
    assert np.array(loaded[0]["obs0"]).shape == (H, OBS_DIM)
    assert loaded[3]["label"] is None  # the skip
    np.testing.assert_allclose(np.array(loaded[0]["obs0"]), load_dataset(tmp_path / "pairs.parquet").obs0[0])


def test_parquet_import_then_export_gives_the_same_records(run_dir: Path, tmp_path: Path) -> None:
    export_dataset(run_dir, tmp_path / "original.parquet")
    import_dataset(tmp_path / "original.parquet", tmp_path / "seeded")
    export_dataset(tmp_path / "seeded", tmp_path / "again.parquet")
    before, after = _table_rows(tmp_path / "original.parquet"), _table_rows(tmp_path / "again.parquet")
    ids = ("query_id", "segment0_id", "segment1_id")  # the seeded store numbers its own rows
    assert [{k: v for k, v in r.items() if k not in ids} for r in before] == [
        {k: v for k, v in r.items() if k not in ids} for r in after
    ]

    def sharing(rows: list[dict]) -> list[tuple[int, int]]:
        """Each row's segments as the order in which they first appear: which rows share one."""
        first: dict[int, int] = {}
        return [
            tuple(first.setdefault(r[k], len(first)) for k in ("segment0_id", "segment1_id")) for r in rows
        ]

    assert sharing(before) == sharing(after)


def test_a_parquet_file_rewritten_without_its_metadata_still_loads(run_dir: Path, tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    export_dataset(run_dir, tmp_path / "pairs.parquet")
    table = pq.read_table(tmp_path / "pairs.parquet")
    pq.write_table(table.replace_schema_metadata(None), tmp_path / "bare.parquet")
    dataset = load_dataset(tmp_path / "bare.parquet")
    assert len(dataset) == 7 and dataset.meta.task == "door-close-v3" and dataset.meta.segment_length == H
    assert import_dataset(tmp_path / "bare.parquet", tmp_path / "seeded") == 8


def test_import_refuses_a_parquet_file_without_the_record_fields(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import pyarrow.parquet as pq

    export_dataset(run_dir, tmp_path / "pairs.parquet")
    table = pq.read_table(tmp_path / "pairs.parquet")
    pq.write_table(table.drop_columns(["choice", "obs1"]), tmp_path / "partial.parquet")
    _refused(capsys, lambda: import_main(tmp_path / "partial.parquet", tmp_path / "fresh"), "missing")
    rows = table.to_pylist()
    rows[1]["label"] = 0.0  # says right, labelled as left
    pq.write_table(type(table).from_pylist(rows, schema=table.schema), tmp_path / "edited.parquet")
    _refused(
        capsys, lambda: import_main(tmp_path / "edited.parquet", tmp_path / "fresh"), "row 1 is malformed"
    )
    assert not (tmp_path / "fresh").exists()
