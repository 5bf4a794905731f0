"""The preference store on real SQLite files: schema, leases, labels, undo, concurrency, crashes."""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import sqlite_utils
from store_writer import claim_all, label_until_empty, make_segment, seed_queries, write_labels

from rune.store import SCHEMA_VERSION, Store, StoreError
from rune.store.schema import migrations, schema_version
from rune.types import Label

RUN = "run-0"
WRITER = Path(__file__).with_name("store_writer.py")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    with Store.open(tmp_path / "run") as store:
        store.create_run(RUN, {"task": "door-close-v3", "seed": 0})
        yield store


# Schema.


def test_migrations_bring_a_fresh_database_to_the_current_version() -> None:
    db = sqlite_utils.Database(memory=True)
    migrations.apply(db)
    assert schema_version(db) == SCHEMA_VERSION
    assert migrations.pending(db) == []
    expected = {
        "runs",
        "segments",
        "sessions",
        "queries",
        "leases",
        "labels",
        "annotators",
        "metrics",
        "events",
    }
    assert expected <= set(db.table_names())


def test_open_sets_wal_busy_timeout_and_the_run_directory_layout(tmp_path: Path) -> None:
    with Store.open(tmp_path / "fresh-run") as store:
        assert store.path == tmp_path / "fresh-run" / "store.sqlite"
        assert store._one("PRAGMA journal_mode")[0] == "wal"
        assert store._one("PRAGMA busy_timeout")[0] == 10_000
        assert store._one("PRAGMA foreign_keys")[0] == 1


def test_a_version_1_store_upgrades_and_keeps_its_labels(tmp_path: Path, rng: np.random.Generator) -> None:
    with Store.open(tmp_path / "new") as donor:  # a donor store supplies realistic rows
        donor.create_run(RUN, {})
        [query_id] = seed_queries(donor, RUN, 1, rng)
        donor.claim_next(RUN, "tab")
        donor.submit_label(query_id, "tab", "right", "ada", "human")
        rows = {
            table: list(donor._all(f"SELECT * FROM {table}")) for table in ("runs", "segments", "sessions")
        }
        rows["queries"] = donor._all(
            "SELECT id, run_id, session, segment0_id, segment1_id, score, mean_pref, disagreement, status,"
            " created_at FROM queries"
        )
        rows["annotators"] = donor._all("SELECT * FROM annotators")
        rows["labels"] = donor._all(
            "SELECT id, query_id, holder, choice, annotator, source, created_at, seconds FROM labels"
        )
    old_file = tmp_path / "old" / "store.sqlite"
    old_file.parent.mkdir()
    old = sqlite_utils.Database(old_file)
    migrations.apply(old, stop_before="m002_label_undo")
    assert schema_version(old) == 1
    for table, table_rows in rows.items():
        old.table(table).insert_all([dict(row) for row in table_rows])
    old.close()

    with Store.open(old_file.parent) as store:
        assert schema_version(sqlite_utils.Database(store._conn)) == SCHEMA_VERSION
        assert store.count_labels(RUN) == 1
        assert store.labels_for_session(RUN, 0)[0].choice == "right"
        assert store.undo_last("tab") is not None


def test_a_store_from_a_newer_rune_is_refused(tmp_path: Path) -> None:
    Store.open(tmp_path).close()
    db = sqlite_utils.Database(tmp_path / "store.sqlite")
    db.table("_sqlite_migrations").insert(
        {"migration_set": "rune.store", "name": "m999_future", "applied_at": ""}
    )
    db.close()
    with pytest.raises(StoreError, match="newer than this rune's"):
        Store.open(tmp_path)


def test_files_that_are_not_rune_stores_are_refused(tmp_path: Path) -> None:
    (tmp_path / "notes.sqlite").write_text("not a database, just text\n" * 100)
    with pytest.raises(StoreError, match="not a SQLite database"):
        Store.open(tmp_path / "notes.sqlite")
    sqlite_utils.Database(tmp_path / "other.db").table("things").insert({"x": 1})
    with pytest.raises(StoreError, match="not a rune store"):
        Store.open(tmp_path / "other.db")
    assert sqlite_utils.Database(tmp_path / "other.db").journal_mode == "delete"  # left as it was
    with pytest.raises(StoreError, match="no store at"):
        Store.open(tmp_path / "missing", create=False)
    assert not (tmp_path / "missing").exists()


# Runs, segments, metrics, events.


def test_runs_record_status_heartbeat_and_errors(store: Store) -> None:
    assert store.get_run(RUN).config == {"task": "door-close-v3", "seed": 0}
    store.set_run_status(RUN, "running")
    store.heartbeat(RUN)
    assert store.get_run(RUN).status == "running"
    assert store.get_run(RUN).heartbeat is not None
    store.set_error(RUN, "CUDA out of memory")
    run = store.get_run(RUN)
    assert (run.status, run.last_error) == ("failed", "CUDA out of memory")
    assert [e.kind for e in store.events(RUN)] == ["error"]
    with pytest.raises(StoreError, match="already exists"):
        store.create_run(RUN, {})
    with pytest.raises(StoreError, match="no run 'ghost'"):
        store.set_run_status("ghost", "running")
    with pytest.raises(ValueError, match="status must be one of"):
        store.set_run_status(RUN, "exploded")  # type: ignore[arg-type]


def test_segments_come_back_exactly(store: Store, rng: np.random.Generator) -> None:
    segment = make_segment(rng)
    stored = store.get_segment(store.add_segment(RUN, segment))
    for name in ("obs", "act", "true_reward", "physics"):
        np.testing.assert_array_equal(getattr(stored, name), getattr(segment, name))
        assert getattr(stored, name).dtype == getattr(segment, name).dtype
    for name in ("body_pos", "body_quat", "site_pos", "target_pos"):
        np.testing.assert_array_equal(getattr(stored.task_state, name), getattr(segment.task_state, name))
    assert (stored.task_state.task, stored.task_state.task_index) == (
        "door-close-v3",
        segment.task_state.task_index,
    )
    assert (stored.episode, stored.start) == (segment.episode, segment.start)
    with pytest.raises(StoreError, match="no run 'ghost'"):
        store.add_segment("ghost", segment)


def test_metrics_and_events_are_kept_in_order(store: Store) -> None:
    store.add_metrics(RUN, 2000, {"reward/accuracy": 0.75, "sac/alpha": 0.1})
    store.add_metrics(RUN, 1000, {"reward/accuracy": 0.5})
    assert [(m.step, m.value) for m in store.metrics(RUN, "reward/accuracy")] == [(1000, 0.5), (2000, 0.75)]
    first = store.add_event(RUN, "phase", "pre-training")
    store.add_event(RUN, "phase", "feedback session 0")
    assert [e.message for e in store.events(RUN, after=first)] == ["feedback session 0"]
    assert store.events(RUN, kind="error") == []


# Queries and leases.


def test_claims_follow_session_then_score_and_skip_closed_sessions(
    store: Store, rng: np.random.Generator
) -> None:
    a, b = (store.add_segment(RUN, make_segment(rng)) for _ in range(2))
    low, high = store.add_queries(RUN, 0, [(a, b, 0.1, 0.5, 0.0), (b, a, 0.9, 0.5, 0.0)])
    [later] = store.add_queries(RUN, 1, [(a, b, 5.0, 0.5, 0.0)])
    assert [store.claim_next(RUN, f"tab{i}").id for i in range(3)] == [high, low, later]
    assert store.claim_next(RUN, "tab3") is None
    store.close_session(RUN, 0)
    store.release("tab0")
    assert store.claim_next(RUN, "tab4") is None  # session 0 is closed: its queries are not asked
    assert store.pending_count(RUN, 0) == 2 and store.last_session(RUN) == 1
    with pytest.raises(StoreError, match="session 0 of run 'run-0' is closed"):
        store.add_queries(RUN, 0, [(a, b, 1.0, 0.5, 0.0)])
    with pytest.raises(StoreError, match="segment id"):
        store.add_queries(RUN, 2, [(a, 12345, 1.0, 0.5, 0.0)])


def test_pairs_held_back_are_neither_handed_out_nor_waiting_until_released(
    store: Store, rng: np.random.Generator
) -> None:
    a, b, c = (store.add_segment(RUN, make_segment(rng)) for _ in range(3))
    [now] = store.add_queries(RUN, 0, [(a, b, 0.5, 0.5, 0.0)])
    low, high = store.add_queries(RUN, 0, [(b, c, 0.2, 0.5, 0.0), (a, c, 0.9, 0.5, 0.0)], ahead=True)
    assert (store.pending_count(RUN), store.ahead_count(RUN)) == (1, 2)
    assert store.claim_next(RUN, "tab0").id == now and store.claim_next(RUN, "tab1") is None
    assert store.release_ahead(RUN, 1) == 1  # the best score first, as a claim would take them
    assert store.claim_next(RUN, "tab1").id == high and store.claim_next(RUN, "tab2") is None
    assert (store.pending_count(RUN), store.ahead_count(RUN)) == (2, 1)
    assert store.release_ahead(RUN, 0) == 0 and store.release_ahead(RUN, -3) == 0
    store.close_session(RUN, 0)  # a run that ends asks nothing more: nothing is left to release
    assert store.ahead_count(RUN) == 0 and store.release_ahead(RUN, 5) == 0
    assert store.get_query(low).status == "ahead"


def test_a_holder_gets_its_own_lease_back_renewed(store: Store, rng: np.random.Generator) -> None:
    seed_queries(store, RUN, 3, rng)
    first = store.claim_next(RUN, "tab", lease_seconds=60)
    again = store.claim_next(RUN, "tab", lease_seconds=600)
    assert again.id == first.id and again.status == "leased"
    assert store._one("SELECT expires_at - leased_at FROM leases")[0] == pytest.approx(600, abs=1)


def test_an_expired_lease_returns_its_query_to_the_queue(store: Store, rng: np.random.Generator) -> None:
    [query_id] = seed_queries(store, RUN, 1, rng)
    assert store.claim_next(RUN, "idle-tab", lease_seconds=0.3).id == query_id
    assert store.claim_next(RUN, "other-tab") is None
    time.sleep(0.35)
    assert store.claim_next(RUN, "other-tab").id == query_id
    with pytest.raises(StoreError, match="leased to 'other-tab', not 'idle-tab'"):
        store.submit_label(query_id, "idle-tab", "left", "ada", "human")


def test_a_lease_that_expired_unclaimed_is_refused(store: Store, rng: np.random.Generator) -> None:
    [query_id] = seed_queries(store, RUN, 1, rng)
    store.claim_next(RUN, "slow-tab", lease_seconds=0.01)
    time.sleep(0.05)
    with pytest.raises(StoreError, match="expired"):
        store.submit_label(query_id, "slow-tab", "left", "ada", "human")


def test_release_returns_every_query_of_a_disconnected_tab(store: Store, rng: np.random.Generator) -> None:
    seed_queries(store, RUN, 3, rng)
    held = store.claim_next(RUN, "closed-tab").id
    store.claim_next(RUN, "open-tab")
    assert store.release("closed-tab") == 1
    assert store.get_query(held).status == "pending"
    assert store.claim_next(RUN, "new-tab").id == held
    assert store.release("nobody") == 0


def test_labels_need_the_callers_own_lease(store: Store, rng: np.random.Generator) -> None:
    first, second = seed_queries(store, RUN, 2, rng)
    with pytest.raises(StoreError, match="claim it with claim_next first"):
        store.submit_label(first, "tab-a", "left", "ada", "human")
    claimed = store.claim_next(RUN, "tab-a").id
    with pytest.raises(StoreError, match="leased to 'tab-a', not 'tab-b'"):
        store.submit_label(claimed, "tab-b", "left", "bob", "human")
    label = store.submit_label(claimed, "tab-a", "equal", "ada", "human")
    assert (label.value, label.annotator, label.source) == (0.5, "ada", "human") and label.seconds >= 0
    with pytest.raises(StoreError, match="already answered"):
        store.submit_label(claimed, "tab-a", "left", "ada", "human")
    with pytest.raises(StoreError, match="no query 999"):
        store.submit_label(999, "tab-a", "left", "ada", "human")
    assert store.count_labels(RUN) == 1 and {first, second} - {claimed}


def test_undo_gives_the_query_back_to_its_labeller(store: Store, rng: np.random.Generator) -> None:
    seed_queries(store, RUN, 2, rng)
    assert store.undo_last("tab") is None
    query = store.claim_next(RUN, "tab")
    store.submit_label(query.id, "tab", "left", "ada", "human")
    store.claim_next(RUN, "tab")  # the tab moved on to the next pair before undoing
    undone = store.undo_last("tab")
    assert undone.id == query.id and undone.status == "leased"
    assert (
        store.count_labels(RUN) == store.count_labels(RUN, skips=False) == 0
        and store.answered_pairs(RUN) == []
    )
    assert store.claim_next(RUN, "tab").id == query.id  # the undone pair is shown again first
    store.submit_label(query.id, "tab", "right", "ada", "human")
    assert [label.choice for label in store.labels_for_session(RUN, 0)] == ["right"]
    assert store._one("SELECT count(*) FROM labels WHERE undone_at IS NOT NULL")[0] == 1  # history kept
    store.close_session(RUN, 0)
    with pytest.raises(StoreError, match="closed: its labels are final"):
        store.undo_last("tab")


def test_training_sees_answered_pairs_without_skips(store: Store, rng: np.random.Generator) -> None:
    ids = seed_queries(store, RUN, 4, rng)
    for choice in ("left", "right", "equal", "skip"):
        query = store.claim_next(RUN, "teacher")
        store.submit_label(query.id, "teacher", choice, "oracle", "scripted", seconds=0.0)
    pairs = store.answered_pairs(RUN)
    assert sorted(p.label for p in pairs) == [0.0, 0.5, 1.0]
    assert {p.query_id for p in pairs} < set(ids) and store.count_labels(RUN, skips=False) == 3
    assert store.count_labels(RUN) == 4 and store.pending_count(RUN, 0) == 0


def test_a_transaction_commits_all_or_nothing(store: Store, rng: np.random.Generator) -> None:
    with pytest.raises(RuntimeError), store.transaction():
        store.add_segment(RUN, make_segment(rng))
        store.add_event(RUN, "phase", "half done")
        raise RuntimeError("crash in the middle")
    assert store._one("SELECT count(*) FROM segments")[0] == 0 and store.events(RUN) == []
    with store.transaction():
        with pytest.raises(StoreError):
            store.add_event("ghost", "phase", "refused inside the block")
        store.add_event(RUN, "phase", "kept")
    assert [e.message for e in store.events(RUN)] == ["kept"]


# Concurrency and crashes.


def test_threads_sharing_one_store_never_label_a_query_twice(store: Store, rng: np.random.Generator) -> None:
    ids = seed_queries(store, RUN, 120, rng)
    results: list[list[int]] = []
    threads = [
        threading.Thread(target=lambda i=i: results.append(label_until_empty(store, RUN, f"thread{i}")))
        for i in range(6)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    labelled = [query_id for result in results for query_id in result]
    assert sorted(labelled) == sorted(ids)


def test_processes_claiming_at_once_never_get_the_same_query(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    with Store.open(tmp_path) as store:
        store.create_run(RUN, {})
        ids = seed_queries(store, RUN, 200, rng)
    context = multiprocessing.get_context("spawn")
    barrier, results = context.Barrier(4), context.Queue()
    workers = [
        context.Process(target=claim_all, args=(tmp_path, RUN, f"labeller{i}", barrier, results))
        for i in range(4)
    ]
    for worker in workers:
        worker.start()
    labelled = [results.get(timeout=60) for _ in workers]
    for worker in workers:
        worker.join(timeout=10)
        assert worker.exitcode == 0
    assert sorted(query_id for result in labelled for query_id in result) == sorted(ids)
    with Store.open(tmp_path) as store:
        assert store.count_labels(RUN) == 200


def _acknowledged(output: bytes) -> list[int]:
    """The query ids a killed writer printed; a line cut short by the kill does not count."""
    return [int(line) for line in output.decode().split("\n")[:-1]]


def _kill_script_writer(store_file: Path) -> list[int]:
    """Run the writer as its own interpreter, SIGKILL it after its first acknowledgement."""
    command = [sys.executable, str(WRITER), str(store_file), RUN, "script-writer"]
    with subprocess.Popen(command, stdout=subprocess.PIPE) as writer:
        assert writer.stdout is not None
        first = writer.stdout.readline()
        writer.kill()
        return _acknowledged(first + writer.stdout.read())


def _kill_forked_writer(store_file: Path, delay: float) -> list[int]:
    """Fork a writer, SIGKILL it after `delay` seconds, return what it acknowledged."""
    read_fd, write_fd = os.pipe()
    writer = multiprocessing.get_context("fork").Process(
        target=write_labels, args=(store_file, RUN, "forked-writer", write_fd)
    )
    writer.start()
    os.close(write_fd)  # the child holds the only write end now, so its death ends the stream
    time.sleep(delay)
    writer.kill()
    writer.join()
    with os.fdopen(read_fd, "rb") as acks:
        return _acknowledged(acks.read())


def test_every_acknowledged_label_survives_sigkill(tmp_path: Path, rng: np.random.Generator) -> None:
    store_file = tmp_path / "store.sqlite"
    with Store.open(store_file) as store:
        store.create_run(RUN, {})
        seed_queries(store, RUN, 5000, rng)
    acknowledged = _kill_script_writer(store_file)
    for _ in range(30):
        # Delays from 0 to 30 ms land kills in start-up, in claims and in the middle of commits.
        acknowledged += _kill_forked_writer(store_file, rng.uniform(0.0, 0.03))

    assert len(acknowledged) > 10, "the writers were killed before they wrote anything"
    assert len(set(acknowledged)) == len(acknowledged)
    with Store.open(store_file) as store:
        assert store._one("PRAGMA integrity_check")[0] == "ok"
        answered = {lq.query.id for lq in store.labelled_queries(RUN)}
        assert set(acknowledged) <= answered
        assert store._one("SELECT count(*) FROM labels WHERE undone_at IS NULL")[0] == len(answered)


# Faults: every SQLite error is a StoreError, and read-only callers change nothing.


def test_a_full_disk_while_claiming_is_a_store_error_that_says_what_to_do(
    store: Store, rng: np.random.Generator
) -> None:
    seed_queries(store, RUN, 300, rng)
    pages = store._one("PRAGMA page_count")[0]
    store._one(f"PRAGMA max_page_count = {pages}")  # the file may not grow: as on a full disk
    with pytest.raises(StoreError, match="disk is full: free some space") as caught:
        for i in range(300):  # each lease fills its pages a little more
            store.claim_next(RUN, f"tab-{i}")
    assert "\n" not in str(caught.value)
    assert store.count_labels(RUN) == 0  # the failed claim was rolled back; reads go on
    store.close()
    with pytest.raises(StoreError, match="closed"):
        store.get_run(RUN)


def test_a_database_locked_by_another_process_is_a_store_error(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    with Store.open(tmp_path) as store, Store.open(tmp_path, busy_timeout=0.05) as other:
        store.create_run(RUN, {})
        seed_queries(store, RUN, 2, rng)
        with store.transaction():
            with pytest.raises(StoreError, match="locked by another process"):
                other.claim_next(RUN, "tab")
            with pytest.raises(StoreError, match="locked by another process"):
                other.add_metrics(RUN, 1, {"x": 1.0})


def _version_1_store(directory: Path) -> Path:
    """A store as rune wrote it before labels could be undone (schema version 1), with a run."""
    file = directory / "store.sqlite"
    directory.mkdir()
    db = sqlite_utils.Database(file)
    migrations.apply(db, stop_before="m002_label_undo")
    db.table("runs").insert({"id": RUN, "config": "{}", "status": "running", "created_at": "2026-01-01"})
    db.close()
    return file


def _run_cli(argv: list[str]) -> int:
    from app.cli import main

    with pytest.raises(SystemExit) as exit:
        main(argv)
    return int(exit.value.code or 0)


def test_export_and_render_never_turn_an_empty_file_into_a_store(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty"
    empty.touch()
    assert _run_cli(["export", str(empty), "--out", str(tmp_path / "out.jsonl")]) == 1
    assert "is empty" in capsys.readouterr().err and empty.stat().st_size == 0
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "store.sqlite").touch()
    assert _run_cli(["render", str(run_dir), "--query", "1", "--out", str(tmp_path / "clip.mp4")]) == 1
    assert "is empty" in capsys.readouterr().err and (run_dir / "store.sqlite").stat().st_size == 0
    assert not (tmp_path / "out.jsonl").exists() and not (tmp_path / "clip.mp4").exists()


def test_export_and_render_refuse_an_old_store_instead_of_upgrading_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    file = _version_1_store(tmp_path / "old")
    assert _run_cli(["export", str(file.parent), "--out", str(tmp_path / "out.npz")]) == 1
    assert "older than this rune's" in capsys.readouterr().err
    assert _run_cli(["render", str(file.parent), "--query", "1", "--out", str(tmp_path / "c.mp4")]) == 1
    assert "older than this rune's" in capsys.readouterr().err
    assert schema_version(sqlite_utils.Database(file)) == 1
    with Store.open(tmp_path / "new") as store:
        store.create_run(RUN, {})
    with Store.open(tmp_path / "new", create=False) as store, pytest.raises(StoreError, match="read-only"):
        store.set_run_status(RUN, "paused")


def test_annotator_names_are_kept_as_plain_short_text(store: Store, rng: np.random.Generator) -> None:
    seed_queries(store, RUN, 4, rng)
    typed = {"\u202eevil\u202c  name\n\x00\u200b": "evil name", "x" * 100_000: "x" * 100}
    for name, kept in typed.items():
        query = store.claim_next(RUN, "tab")
        assert store.submit_label(query.id, "tab", "left", name, "human").annotator == kept
    query = store.claim_next(RUN, "tab")
    with pytest.raises(StoreError, match="visible character"):
        store.submit_label(query.id, "tab", "left", "\u200d\t\x07", "human")
    store.record_label(
        Label(query.id, "skip", "\u2066ada\u2069", "human", "2026-01-01T00:00:00", 1.0), "import"
    )
    stored = [lq.label.annotator for lq in store.labelled_queries(RUN)]
    assert stored == [*typed.values(), "ada"]
    assert {row["name"] for row in store._all("SELECT name FROM annotators")} == set(stored)
