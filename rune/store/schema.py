"""The store's schema, grown only by appending migrations (sqlite-utils `Migrations`).

A store's schema version is the number of this set's migrations it has applied, recorded by
sqlite-utils in `_sqlite_migrations`. Never edit or reorder a released migration: add one.
"""

from __future__ import annotations

from sqlite_utils import Database
from sqlite_utils.db import DescIndex
from sqlite_utils.migrations import Migrations

from rune.store.records import StoreError

migrations = Migrations("rune.store")
"""The ordered migrations; a declaration, not a resource, so it lives at module level."""

SCHEMA_VERSION = 3
"""How many migrations `migrations` holds: the version a store has after `upgrade`."""


@migrations()
def m001_initial(db: Database) -> None:
    """Runs, segments, feedback sessions, queries, leases, labels, annotators, metrics, events."""
    run_fk = [("run_id", "runs", "id")]
    db.table("runs").create(
        {"id": str, "config": str, "status": str, "heartbeat": str, "last_error": str, "created_at": str},
        pk="id",
        not_null=["config", "status", "created_at"],
        strict=True,
    )
    db.table("segments").create(
        {
            "id": int,
            "run_id": str,
            "episode": int,
            "start": int,
            "length": int,
            "obs": bytes,
            "act": bytes,
            "physics": bytes,
            "true_reward": bytes,
            "task_state": bytes,
            "true_return": float,
            "created_at": str,
        },
        pk="id",
        foreign_keys=run_fk,
        not_null=["run_id", "episode", "start", "length", "obs", "act", "physics", "true_reward"],
        strict=True,
    )
    db.table("sessions").create(
        {"run_id": str, "session": int, "opened_at": str, "closed_at": str},
        pk=("run_id", "session"),
        foreign_keys=run_fk,
        not_null=["opened_at"],
        strict=True,
    )
    _create_queries_and_leases(db)
    _create_labels(db)
    _create_logs(db)


def _create_queries_and_leases(db: Database) -> None:
    db.table("queries").create(
        {
            "id": int,
            "run_id": str,
            "session": int,
            "segment0_id": int,
            "segment1_id": int,
            "score": float,
            "mean_pref": float,
            "disagreement": float,
            "status": str,
            "created_at": str,
        },
        pk="id",
        foreign_keys=[
            ("run_id", "runs", "id"),
            ("segment0_id", "segments", "id"),
            ("segment1_id", "segments", "id"),
        ],
        not_null=["run_id", "session", "segment0_id", "segment1_id", "status", "created_at"],
        strict=True,
    )
    # In the claim statement's order, so the best pending query is the index's first entry.
    db.table("queries").create_index(["run_id", "status", "session", DescIndex("score"), "id"])
    # Unix seconds rather than ISO text: expiry is compared on every claim.
    db.table("leases").create(
        {"query_id": int, "holder": str, "leased_at": float, "expires_at": float},
        pk="query_id",
        foreign_keys=[("query_id", "queries", "id")],
        not_null=["holder", "leased_at", "expires_at"],
        strict=True,
    )
    db.table("leases").create_index(["holder"])
    db.table("leases").create_index(["expires_at"])


def _create_labels(db: Database) -> None:
    db.table("annotators").create(
        {"name": str, "first_seen": str}, pk="name", not_null=["first_seen"], strict=True
    )
    db.table("labels").create(
        {
            "id": int,
            "query_id": int,
            "holder": str,
            "choice": str,
            "annotator": str,
            "source": str,
            "created_at": str,
            "seconds": float,
        },
        pk="id",
        foreign_keys=[("query_id", "queries", "id"), ("annotator", "annotators", "name")],
        not_null=["query_id", "holder", "choice", "annotator", "source", "created_at"],
        strict=True,
    )
    db.table("labels").create_index(["query_id"])


def _create_logs(db: Database) -> None:
    db.table("metrics").create(
        {"id": int, "run_id": str, "step": int, "name": str, "value": float, "created_at": str},
        pk="id",
        foreign_keys=[("run_id", "runs", "id")],
        not_null=["run_id", "step", "name", "created_at"],
        strict=True,
    )
    db.table("metrics").create_index(["run_id", "name", "step"])
    db.table("events").create(
        {"id": int, "run_id": str, "kind": str, "message": str, "created_at": str},
        pk="id",
        foreign_keys=[("run_id", "runs", "id")],
        not_null=["run_id", "kind", "message", "created_at"],
        strict=True,
    )
    db.table("events").create_index(["run_id", "kind"])


@migrations()
def m002_label_undo(db: Database) -> None:
    """Labellers may undo a label: it is kept, marked `undone_at`, and the query asked again."""
    db.table("labels").add_column("undone_at", str)
    # At most one live label per query; undone ones stay as history.
    db.execute("CREATE UNIQUE INDEX idx_labels_live_query ON labels (query_id) WHERE undone_at IS NULL")
    db.table("labels").create_index(["holder", "undone_at"])


@migrations()
def m003_labeller_checks(db: Database) -> None:
    """Pairs asked again to measure labellers (overlap, repeats, gold) and labellers excluded.

    An original query may plan a check (`planned_check`: `overlap` or `repeat`) or know its
    pair's true preference (`truth`: a gold pair). A check is a query of its own, `copy_of` the
    original and `check_kind` saying which, so each query keeps at most one live label and one
    lease. A lease records the annotator it was claimed for, so one person in two tabs is never
    handed the same gold pair twice. Every existing query is an original with nothing planned.
    """
    db.execute("ALTER TABLE queries ADD COLUMN planned_check TEXT")
    db.execute("ALTER TABLE queries ADD COLUMN truth REAL")
    db.execute("ALTER TABLE queries ADD COLUMN copy_of INTEGER REFERENCES queries(id)")
    db.execute("ALTER TABLE queries ADD COLUMN check_kind TEXT")
    db.execute("CREATE INDEX idx_queries_copy_of ON queries (copy_of) WHERE copy_of IS NOT NULL")
    db.execute(
        "CREATE INDEX idx_queries_checks ON queries (run_id, id)"
        " WHERE planned_check IS NOT NULL OR truth IS NOT NULL"
    )
    db.execute("ALTER TABLE leases ADD COLUMN annotator TEXT")
    db.table("exclusions").create(
        {"run_id": str, "annotator": str, "excluded_at": str},
        pk=("run_id", "annotator"),
        foreign_keys=[("run_id", "runs", "id")],
        not_null=["excluded_at"],
        strict=True,
    )


def schema_version(db: Database) -> int:
    """How many of this set's migrations `db` has applied (0 for a fresh file)."""
    return len(migrations.applied(db))


def upgrade(db: Database, where: str) -> None:
    """Bring `db` to `SCHEMA_VERSION`, refusing files that are newer or not rune stores.

    Args:
        db: The open database, outside any transaction.
        where: The file's path, for error messages.

    Raises:
        StoreError: The store is newer than this code, or a SQLite file of something else.
    """
    version = _known_version(db, where)
    if version == SCHEMA_VERSION:
        return
    # IMMEDIATE takes the write lock first, so two processes opening a fresh run directory at once
    # queue up here and the second finds nothing pending instead of creating tables twice.
    db.conn.execute("BEGIN IMMEDIATE")
    try:
        migrations.apply(db)
    except BaseException:
        db.conn.rollback()
        raise
    db.conn.commit()


def check_current(db: Database, where: str) -> None:
    """Refuse, without writing anything, a `db` that is not a store of exactly `SCHEMA_VERSION`.

    Read-only callers (export, render) use this instead of `upgrade`: they must not change a
    file, and this code cannot read an older schema.

    Raises:
        StoreError: The file is empty, not a rune store, or an older or newer store.
    """
    version = _known_version(db, where)
    if version == 0:
        raise StoreError(
            f"{where} is empty: it holds no rune store; point at a run directory that rune has written to"
        )
    if version < SCHEMA_VERSION:
        raise StoreError(
            f"{where} has store schema version {version}, older than this rune's {SCHEMA_VERSION}: open"
            " it once with a command that writes it (rune serve --resume or rune train --resume) to"
            " upgrade it; export and render never change a store"
        )


def _known_version(db: Database, where: str) -> int:
    """`db`'s schema version, refusing a newer store and a SQLite file of something else."""
    version = schema_version(db)
    if version > SCHEMA_VERSION:
        raise StoreError(
            f"{where} has store schema version {version}, newer than this rune's {SCHEMA_VERSION}: "
            "upgrade rune-hitl to open it"
        )
    if version == 0 and db.table_names():
        raise StoreError(f"{where} is a SQLite database but not a rune store: point at a run directory")
    return version
