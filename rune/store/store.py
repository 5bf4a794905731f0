"""The preference store: one SQLite file per run directory, shared by trainer, app and labellers.

Concurrency. SQLite in WAL mode lets readers run beside one writer; every write here is one
`BEGIN IMMEDIATE` transaction, so a writer takes the lock before it reads what it will change
(two labellers can never claim the same query) and waits up to the busy timeout for it instead of
failing. A `Store` holds one connection opened with `check_same_thread=False` and serialises its
own calls with a re-entrant lock, so one `Store` can serve all of a web server's threads; each
process (trainer, app, scripted labeller) opens its own. Every method commits before it returns,
except inside `with store.transaction():`, which commits the whole block at its end.

Faults. Whatever SQLite raises (a full disk, a database locked too long, a damaged file) leaves a
`Store` method as a `StoreError` with a one-line message that says what to do, and the
transaction it interrupted is rolled back. `Store.open(path, create=False)` opens read-only, for
callers that only look (export, render): it never creates, upgrades or writes a store.

Checks. A pair may be asked again to measure the labellers (an overlap, a repeat, a gold pair:
`rune.store.checks`); each check is a query of its own, so the leases above cover it too, and
the label budget (`count_labels`, `answered_pairs`, `pending_count`) counts only originals.

Schema and hot path. sqlite-utils owns the schema (`rune.store.schema`, ordered migrations); the
statements a claim or a label runs are plain parametrised SQL, so a reader sees each one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import math
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from sqlite_utils import Database

from rune.store import checks, schema
from rune.store.codec import pack_array, pack_task_state, unpack_array, unpack_task_state
from rune.store.records import (
    CHECK_KINDS,
    PLANNED_CHECKS,
    RUN_STATUSES,
    AnsweredPair,
    CheckKind,
    Event,
    LabelledQuery,
    Metric,
    NewQuery,
    QueryCheck,
    Run,
    RunStatus,
    StoreError,
    clean_annotator,
)
from rune.types import Choice, Label, Query, Segment, Source

STORE_FILENAME = "store.sqlite"
"""The store's file name inside a run directory."""

DEFAULT_BUSY_TIMEOUT = 10.0
"""Seconds a write waits for another process's transaction before giving up."""

DEFAULT_LEASE_SECONDS = 120.0
"""How long a claimed query stays reserved; a UI renews it by claiming again while shown."""

_STORE_SUFFIXES = (".sqlite", ".sqlite3", ".db")

_QUERY_FIELDS = tuple(field.name for field in dataclasses.fields(Query))
_QUERY_COLUMNS = ", ".join(f"q.{name}" for name in _QUERY_FIELDS)
_OPEN_QUERIES = (
    "FROM queries q JOIN sessions s ON s.run_id = q.run_id AND s.session = q.session"
    " WHERE q.run_id = ? AND s.closed_at IS NULL"
)
"""The queries of a run's open sessions (one parameter, the run id); more conditions go after AND."""
_HAND_OUT_ORDER = " ORDER BY q.session, q.score DESC, q.id"
"""The order pairs go to labellers in, and come out of being held back in (`release_ahead`)."""


def store_path(path: str | Path) -> Path:
    """The store file for `path`: `path` itself if it names a file, else `path/store.sqlite`."""
    path = Path(path)
    if path.is_file() or path.suffix in _STORE_SUFFIXES:
        return path
    return path / STORE_FILENAME


def _iso(unix_seconds: float) -> str:
    return datetime.datetime.fromtimestamp(unix_seconds, datetime.UTC).isoformat(timespec="milliseconds")


_ERROR_ADVICE = {
    "SQLITE_NOTADB": "{file} is not a SQLite database: point at a run directory or its " + STORE_FILENAME,
    "SQLITE_CANTOPEN": "cannot open {file}: check that its directory exists and is writable",
    "SQLITE_BUSY": "{file} stayed locked by another process: try again when it is less busy",
    "SQLITE_LOCKED": "{file} stayed locked by another process: try again when it is less busy",
    "SQLITE_FULL": "cannot write {file}, the disk is full: free some space on it and try again",
    "SQLITE_READONLY": "cannot write {file}, it is open read-only or not writable: check its permissions",
    "SQLITE_PERM": "cannot write {file}: check its permissions and those of its directory",
    "SQLITE_IOERR": "cannot read or write {file} (disk I/O error): check the disk and that the file is there",
    "SQLITE_CORRUPT": "{file} is damaged: restore it from a copy, or start the run in a new directory",
}
"""What to do about each SQLite primary result code (extended codes such as SQLITE_IOERR_WRITE
share their primary code's advice)."""


def _store_error(file: Path, error: sqlite3.Error) -> StoreError:
    """SQLite's complaint about `file` as one line saying what to do."""
    name = getattr(error, "sqlite_errorname", None) or ""
    for code, advice in _ERROR_ADVICE.items():
        if name == code or name.startswith(code + "_"):
            return StoreError(advice.format(file=file))
    if isinstance(error, sqlite3.ProgrammingError) and "closed" in str(error):
        return StoreError(f"the store {file} was closed: open it again with Store.open")
    return StoreError(f"cannot use {file}: {' '.join(str(error).split())}")


@contextlib.contextmanager
def _as_store_errors(file: Path) -> Iterator[None]:
    """Turn whatever SQLite raises inside the block into a StoreError about `file`."""
    try:
        yield
    except sqlite3.Error as error:
        raise _store_error(file, error) from None


def _connect(file: Path, busy_timeout: float) -> sqlite3.Connection:
    conn = sqlite3.connect(file, timeout=busy_timeout, check_same_thread=False)

    def prepare() -> None:
        conn.execute("PRAGMA foreign_keys=ON")
        # Upgrading first reads the header and the schema version, so a file that is not a
        # store, or is a newer one, is refused before anything is written to it.
        schema.upgrade(Database(conn, execute_plugins=False), str(file))
        if conn.execute("PRAGMA journal_mode").fetchone()[0] != "wal":
            conn.execute("PRAGMA journal_mode=wal")
        # In WAL mode NORMAL loses no committed transaction when a process dies (the WAL is in
        # the OS cache); only a power cut may lose the last few. FULL would fsync every commit.
        conn.execute("PRAGMA synchronous=NORMAL")

    return _prepared(conn, file, prepare)


def _connect_readonly(file: Path, busy_timeout: float) -> sqlite3.Connection:
    """A read-only connection to the current-version store `file`, which is left exactly as it is."""
    # mode=ro: SQLite itself refuses every write, so nothing here can create, upgrade or change it.
    uri = f"{file.resolve().as_uri()}?mode=ro"
    with _as_store_errors(file):
        conn = sqlite3.connect(uri, uri=True, timeout=busy_timeout, check_same_thread=False)
    return _prepared(
        conn, file, lambda: schema.check_current(Database(conn, execute_plugins=False), str(file))
    )


def _prepared(conn: sqlite3.Connection, file: Path, prepare: Callable[[], object]) -> sqlite3.Connection:
    """`conn` once `prepare()` has run on it; closed, with a StoreError about `file`, if that fails."""
    try:
        prepare()
    except sqlite3.Error as error:
        conn.close()
        raise _store_error(file, error) from None
    except BaseException:
        conn.close()
        raise
    conn.row_factory = sqlite3.Row
    return conn


def _annotator(name: str) -> str:
    """The name a label is stored under; every label-writing method passes its name through here."""
    clean = clean_annotator(name)
    if not clean:
        raise StoreError("the annotator's name has no visible character: give a name")
    return clean


def _real(value: float | None) -> float:
    """A REAL column's value, with NULL read back as NaN: SQLite stores a NaN as NULL."""
    return math.nan if value is None else float(value)


def _to_query(row: sqlite3.Row) -> Query:
    fields = {name: row[name] for name in _QUERY_FIELDS}
    return Query(**{**fields, **{name: _real(row[name]) for name in ("score", "mean_pref", "disagreement")}})


def _to_labelled(row: sqlite3.Row) -> LabelledQuery:
    query = _to_query(row)
    label = Label(
        query.id, row["choice"], row["annotator"], row["source"], row["labelled_at"], _real(row["seconds"])
    )
    return LabelledQuery(query, label)


def _to_run(row: sqlite3.Row, file: Path) -> Run:
    try:
        config = json.loads(row["config"])
    except (TypeError, ValueError) as error:
        config = error
    if not isinstance(config, dict):  # a record nobody wrote through `create_run`
        problem = (
            config if isinstance(config, Exception) else f"a JSON {type(config).__name__}, not an object"
        )
        raise StoreError(
            f"the configuration of run {row['id']!r} in {file} is damaged ({problem}): restore the store "
            "from a copy, or start the run again in a new --run-dir"
        )
    return Run(**{**dict(row), "config": config})


def _to_segment(row: sqlite3.Row) -> Segment:
    return Segment(
        obs=unpack_array(row["obs"]),
        act=unpack_array(row["act"]),
        true_reward=unpack_array(row["true_reward"]),
        physics=unpack_array(row["physics"]),
        task_state=unpack_task_state(row["task_state"]),
        episode=row["episode"],
        start=row["start"],
    )


class Store:
    """A run directory's preference store; open with `Store.open(run_dir)` in a `with` block."""

    def __init__(self, conn: sqlite3.Connection, path: Path) -> None:
        """Wrap an open, migrated connection; use `Store.open` instead."""
        self._conn = conn
        self._lock = threading.RLock()
        self.path = path
        """The store file."""

    @classmethod
    def open(
        cls, path: str | Path, *, create: bool = True, busy_timeout: float = DEFAULT_BUSY_TIMEOUT
    ) -> Store:
        """Open (and upgrade) the store of a run directory, or a store file.

        Args:
            path: A run directory (its `store.sqlite` is used) or a `.sqlite` file.
            create: Create the directory and an empty store if missing, and upgrade an older
                store. If False the store is opened read-only, for callers that only look (export,
                render): a missing, empty or older store is an error and nothing is ever written.
            busy_timeout: Seconds a write waits for another process's transaction.

        Raises:
            StoreError: The path is missing or empty or the store older (with `create=False`), not a
                SQLite file, not a rune store, or written by a newer rune.
        """
        file = store_path(path)
        if not create:
            if not file.is_file():
                raise StoreError(f"no store at {file}: pass a run directory that rune has written to")
            return cls(_connect_readonly(file, busy_timeout), file)
        if not file.exists():
            try:
                file.parent.mkdir(parents=True, exist_ok=True)
            except OSError as error:
                raise StoreError(f"cannot create {file.parent}: {error.strerror}") from None
        return cls(_connect(file, busy_timeout), file)

    def close(self) -> None:
        """Close the connection; the store is unusable afterwards."""
        with self._lock, _as_store_errors(self.path):
            self._conn.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Store({str(self.path)!r})"

    # Transactions and reads.

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        """Group several calls into one transaction: all of them are committed at the end, or none."""
        with self._lock, _as_store_errors(self.path):
            if self._conn.in_transaction:
                with self._savepoint():
                    yield
                return
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield
                self._conn.commit()
            except BaseException:
                self._rollback()
                raise

    def _rollback(self) -> None:
        # A failed rollback (the disk went away) must not hide the error that caused it; SQLite
        # rolls back a transaction that was never committed when the connection closes.
        with contextlib.suppress(sqlite3.Error):
            self._conn.rollback()

    @contextlib.contextmanager
    def _savepoint(self) -> Iterator[None]:
        # A failed call inside a caller's transaction undoes only its own writes.
        self._conn.execute("SAVEPOINT nested")
        try:
            yield
        except BaseException:
            self._conn.execute("ROLLBACK TO nested")
            self._conn.execute("RELEASE nested")
            raise
        self._conn.execute("RELEASE nested")

    def _all(self, sql: str, params: Iterable[Any] = ()) -> list[sqlite3.Row]:
        with self._lock, _as_store_errors(self.path):
            return self._conn.execute(sql, tuple(params)).fetchall()

    def _one(self, sql: str, params: Iterable[Any] = ()) -> sqlite3.Row | None:
        with self._lock, _as_store_errors(self.path):
            return self._conn.execute(sql, tuple(params)).fetchone()

    def _write(self, sql: str, params: Iterable[Any] = ()) -> sqlite3.Cursor:
        """Run one statement; the caller holds a transaction, which turns SQLite's errors into ours."""
        return self._conn.execute(sql, tuple(params))

    def _require_run(self, run_id: str) -> None:
        if self._one("SELECT 1 FROM runs WHERE id = ?", [run_id]) is None:
            raise StoreError(f"no run {run_id!r} in {self.path}: create it with create_run first")

    # Runs.

    def create_run(self, run_id: str, config: Mapping[str, Any]) -> Run:
        """Record a new run with its configuration (any JSON-serialisable mapping)."""
        now = _iso(time.time())
        config_json = json.dumps(dict(config), sort_keys=True)
        with self.transaction():
            if self.get_run(run_id) is not None:
                raise StoreError(
                    f"run {run_id!r} already exists in {self.path}: resume it or pick another id"
                )
            self._write(
                "INSERT INTO runs (id, config, status, created_at) VALUES (?, ?, 'created', ?)",
                [run_id, config_json, now],
            )
        return Run(run_id, json.loads(config_json), "created", None, None, now)

    def get_run(self, run_id: str) -> Run | None:
        """The run with this id, or None."""
        row = self._one("SELECT * FROM runs WHERE id = ?", [run_id])
        return None if row is None else _to_run(row, self.path)

    def runs(self) -> list[Run]:
        """Every run in the store, oldest first."""
        return [_to_run(row, self.path) for row in self._all("SELECT * FROM runs ORDER BY created_at, id")]

    def _update_run(self, run_id: str, assignments: str, params: list[Any]) -> None:
        with self.transaction():
            if self._write(f"UPDATE runs SET {assignments} WHERE id = ?", [*params, run_id]).rowcount == 0:
                raise StoreError(f"no run {run_id!r} in {self.path}: create it with create_run first")

    def set_run_status(self, run_id: str, status: RunStatus) -> None:
        """Move the run to `status`."""
        if status not in RUN_STATUSES:
            raise ValueError(f"status must be one of {', '.join(RUN_STATUSES)}, got {status!r}")
        self._update_run(run_id, "status = ?", [status])

    def set_run_config(self, run_id: str, config: Mapping[str, Any], note: str) -> None:
        """Replace the run's stored configuration, with an `extended` event saying why (`note`):
        a resume that trains the run longer than it was started for."""
        with self.transaction():
            self._update_run(run_id, "config = ?", [json.dumps(dict(config), sort_keys=True)])
            self.add_event(run_id, "extended", note)

    def heartbeat(self, run_id: str) -> None:
        """Record that the trainer is alive now."""
        self._update_run(run_id, "heartbeat = ?", [_iso(time.time())])

    def set_error(self, run_id: str, message: str, *, fail: bool = True) -> None:
        """Mark the run failed with `message`, also logged as an `error` event.

        With `fail=False` the message is recorded as the run's last error and its status is left as
        it was: a resume that was refused (a damaged checkpoint, another trainer holding the run)
        did not end the run.
        """
        status = "'failed'" if fail else "status"
        with self.transaction():
            self._update_run(run_id, f"status = {status}, last_error = ?", [message])
            self.add_event(run_id, "error", message)

    # Segments.

    def add_segment(self, run_id: str, segment: Segment) -> int:
        """Store a segment with everything needed to show and re-render it; returns its id."""
        blobs = [pack_array(a) for a in (segment.obs, segment.act, segment.physics, segment.true_reward)]
        with self.transaction():
            self._require_run(run_id)
            cursor = self._write(
                "INSERT INTO segments (run_id, episode, start, length, obs, act, physics, true_reward,"
                " task_state, true_return, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    run_id,
                    segment.episode,
                    segment.start,
                    segment.length,
                    *blobs,
                    pack_task_state(segment.task_state),
                    segment.true_return,
                    _iso(time.time()),
                ],
            )
        assert cursor.lastrowid is not None
        return cursor.lastrowid

    def get_segment(self, segment_id: int) -> Segment:
        """The stored segment with this id."""
        row = self._one("SELECT * FROM segments WHERE id = ?", [segment_id])
        if row is None:
            raise StoreError(f"no segment {segment_id} in {self.path}")
        return _to_segment(row)

    # Feedback sessions and queries.

    def add_queries(
        self,
        run_id: str,
        session: int,
        queries: Iterable[NewQuery | tuple[int, int, float, float, float]],
        ahead: bool = False,
    ) -> list[int]:
        """Put segment pairs to labellers in feedback session `session`; returns the query ids.

        With `ahead`, the pairs are held back (status `ahead`): nobody is handed them, and they
        do not count as waiting, until `release_ahead` puts them to labellers.
        """
        rows = [NewQuery(*query) for query in queries]
        now = _iso(time.time())
        status = "ahead" if ahead else "pending"
        with self.transaction():
            self._require_run(run_id)
            self._open_session(run_id, session, now)
            try:
                return [self._insert_query(run_id, session, row, now, status) for row in rows]
            except sqlite3.IntegrityError:
                raise StoreError(
                    f"add_queries: a segment id of run {run_id!r} is not in {self.path}"
                ) from None

    def _open_session(self, run_id: str, session: int, now: str) -> None:
        self._write(
            "INSERT INTO sessions (run_id, session, opened_at) VALUES (?, ?, ?) ON CONFLICT DO NOTHING",
            [run_id, session, now],
        )
        row = self._one("SELECT closed_at FROM sessions WHERE run_id = ? AND session = ?", [run_id, session])
        if row is not None and row["closed_at"] is not None:
            raise StoreError(f"session {session} of run {run_id!r} is closed: ask in a new session number")

    def _insert_query(self, run_id: str, session: int, query: NewQuery, now: str, status: str) -> int:
        cursor = self._write(
            "INSERT INTO queries (run_id, session, segment0_id, segment1_id, score, mean_pref, disagreement,"
            " status, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [run_id, session, *query, status, now],
        )
        assert cursor.lastrowid is not None
        return cursor.lastrowid

    def close_session(self, run_id: str, session: int) -> None:
        """End a feedback session: its pending queries are no longer handed out, its labels are final."""
        now = _iso(time.time())
        with self.transaction():
            self._require_run(run_id)
            self._write(
                "INSERT INTO sessions (run_id, session, opened_at, closed_at) VALUES (?, ?, ?, ?)"
                " ON CONFLICT DO UPDATE SET closed_at = coalesce(closed_at, excluded.closed_at)",
                [run_id, session, now, now],
            )

    def close_open_sessions(self, run_id: str) -> None:
        """Close every session of the run still open (a run that ends asks nothing more)."""
        now = _iso(time.time())
        with self.transaction():
            self._write(
                "UPDATE sessions SET closed_at = ? WHERE run_id = ? AND closed_at IS NULL", [now, run_id]
            )

    def session_closed(self, run_id: str, session: int) -> bool:
        """Whether the session has ended (its pending queries are never handed out again)."""
        row = self._one("SELECT closed_at FROM sessions WHERE run_id = ? AND session = ?", [run_id, session])
        return row is not None and row["closed_at"] is not None

    def last_session(self, run_id: str) -> int | None:
        """The highest session number the run has used, or None before its first."""
        row = self._one("SELECT max(session) AS last FROM sessions WHERE run_id = ?", [run_id])
        return None if row is None else row["last"]

    def get_query(self, query_id: int) -> Query:
        """The query with this id."""
        row = self._one(f"SELECT {_QUERY_COLUMNS} FROM queries q WHERE q.id = ?", [query_id])
        if row is None:
            raise StoreError(f"no query {query_id} in {self.path}")
        return _to_query(row)

    def pending_count(self, run_id: str, session: int | None = None) -> int:
        """How many of the session's queries still wait for a label (pending or leased).

        `session=None` counts those of every open session of the run: the pairs a labeller may
        still be shown. Checks (`rune.store.checks`) are extra questions, and held-back queries
        (`ahead_count`) not yet put to labellers: neither is counted here.
        """
        if session is not None:
            sql, params = (
                "SELECT count(*) FROM queries q WHERE q.run_id = ? AND q.session = ?",
                [run_id, session],
            )
        else:
            sql, params = f"SELECT count(*) {_OPEN_QUERIES}", [run_id]
        row = self._one(sql + " AND q.status IN ('pending', 'leased') AND q.copy_of IS NULL", params)
        assert row is not None
        return int(row[0])

    def ahead_count(self, run_id: str) -> int:
        """How many of the run's queries of open sessions are held back (`add_queries(ahead=True)`)."""
        row = self._one(f"SELECT count(*) {_OPEN_QUERIES} AND q.status = 'ahead'", [run_id])
        assert row is not None
        return int(row[0])

    def release_ahead(self, run_id: str, n: int) -> int:
        """Put up to `n` held-back queries of open sessions to labellers, in the order they would be
        handed out (earliest session, highest score); returns how many."""
        if n <= 0:
            return 0
        with self.transaction():
            return self._write(
                f"UPDATE queries SET status = 'pending' WHERE id IN (SELECT q.id {_OPEN_QUERIES}"
                f" AND q.status = 'ahead'{_HAND_OUT_ORDER} LIMIT ?)",
                [run_id, n],
            ).rowcount

    # Leases.

    def claim_next(
        self,
        run_id: str,
        holder: str,
        lease_seconds: float = DEFAULT_LEASE_SECONDS,
        annotator: str | None = None,
    ) -> Query | None:
        """Lease the next query to `holder`, or return None if none is waiting.

        A holder that already has a live lease in the run gets that query back, renewed (the most
        recently leased first), so a reloaded tab or an undo shows the same pair again. Otherwise,
        given the `annotator` who will answer, a check due to them (`rune.store.checks`) comes
        first; then the best pending query of an open session: earliest session, highest score.
        Without an annotator no check is ever handed out. Expired leases return their queries to
        the queue first.
        """
        now = time.time()
        name = None if annotator is None else _annotator(annotator)
        with self.transaction():
            self._expire_leases(now)
            query_id = self._held_by(run_id, holder)
            if query_id is None and name is not None:
                query_id = checks.due_check(self, run_id, name, _iso(now))
            if query_id is None:
                query_id = self._best_pending(run_id, name)
            if query_id is None:
                return None
            self._lease(query_id, holder, now, lease_seconds, name)
            return self.get_query(query_id)

    def _expire_leases(self, now: float) -> None:
        expired = "SELECT query_id FROM leases WHERE expires_at <= ?"
        self._write(f"UPDATE queries SET status = 'pending' WHERE id IN ({expired})", [now])
        self._write("DELETE FROM leases WHERE expires_at <= ?", [now])

    def _held_by(self, run_id: str, holder: str) -> int | None:
        # CROSS JOIN makes SQLite start from the holder's few leases, not from the run's queries.
        row = self._one(
            "SELECT l.query_id FROM leases l CROSS JOIN queries q ON q.id = l.query_id"
            " WHERE l.holder = ? AND q.run_id = ? ORDER BY l.leased_at DESC, l.query_id DESC LIMIT 1",
            [holder, run_id],
        )
        return None if row is None else int(row[0])

    def _best_pending(self, run_id: str, annotator: str | None) -> int | None:
        # A pair whose label was undone may come back to the queue after someone answered a check
        # of it: never hand it to them as if it were new.
        row = self._one(
            f"SELECT q.id {_OPEN_QUERIES} AND q.status = 'pending' AND q.copy_of IS NULL"
            " AND NOT EXISTS (SELECT 1 FROM queries c JOIN labels l ON l.query_id = c.id"
            f" WHERE c.copy_of = q.id AND l.annotator = ? AND l.undone_at IS NULL){_HAND_OUT_ORDER} LIMIT 1",
            [run_id, annotator],
        )
        return None if row is None else int(row[0])

    def _lease(
        self, query_id: int, holder: str, now: float, lease_seconds: float, annotator: str | None = None
    ) -> None:
        # Renewing keeps `leased_at`: a label's `seconds` counts from when the pair was first shown.
        self._write(
            "INSERT INTO leases (query_id, holder, leased_at, expires_at, annotator) VALUES (?, ?, ?, ?, ?)"
            " ON CONFLICT (query_id) DO UPDATE SET expires_at = excluded.expires_at,"
            " annotator = coalesce(excluded.annotator, annotator)",
            [query_id, holder, now, now + lease_seconds, annotator],
        )
        self._write("UPDATE queries SET status = 'leased' WHERE id = ?", [query_id])

    def release(self, holder: str) -> int:
        """Return every query leased to `holder` to the queue (its tab closed); returns how many."""
        with self.transaction():
            held = "SELECT query_id FROM leases WHERE holder = ?"
            self._write(f"UPDATE queries SET status = 'pending' WHERE id IN ({held})", [holder])
            return self._write("DELETE FROM leases WHERE holder = ?", [holder]).rowcount

    def release_holders(self, prefix: str) -> int:
        """Return every query leased to a holder whose id starts with `prefix`; returns how many.

        A web server that was killed leaves its tabs' leases behind, and nobody can answer them
        any more: the next server releases them at once instead of waiting for them to expire.
        """
        with self.transaction():
            held = "SELECT query_id FROM leases WHERE substr(holder, 1, ?) = ?"
            params = [len(prefix), prefix]
            self._write(f"UPDATE queries SET status = 'pending' WHERE id IN ({held})", params)
            return self._write("DELETE FROM leases WHERE substr(holder, 1, ?) = ?", params).rowcount

    # Labels.

    def submit_label(
        self,
        query_id: int,
        holder: str,
        choice: Choice,
        annotator: str,
        source: Source,
        seconds: float | None = None,
    ) -> Label:
        """Answer a query leased to `holder`; the label is committed when this returns.

        Args:
            query_id: The query answered.
            holder: Who holds the lease (a browser tab, a teacher process).
            choice: `left`, `right`, `equal` or `skip`.
            annotator: The person's or teacher's name, kept as `clean_annotator` makes it.
            source: `human` or `scripted`.
            seconds: Time taken to answer; None measures it from when the query was leased.

        Raises:
            StoreError: The query is not leased to `holder` (never claimed, expired, someone
                else's, or already answered), or the name has no visible character.
        """
        now = time.time()
        name = _annotator(annotator)
        with self.transaction():
            leased_at = self._own_lease(query_id, holder, now)
            label = Label(
                query_id=query_id,
                choice=choice,
                annotator=name,
                source=source,
                created_at=_iso(now),
                seconds=now - leased_at if seconds is None else float(seconds),
            )
            self._insert_label(label, holder)
        return label

    def _own_lease(self, query_id: int, holder: str, now: float) -> float:
        """When `holder`'s live lease on the query began; raises StoreError if it has none."""
        row = self._one(
            "SELECT q.status, l.holder, l.leased_at, l.expires_at FROM queries q"
            " LEFT JOIN leases l ON l.query_id = q.id WHERE q.id = ?",
            [query_id],
        )
        if row is None:
            raise StoreError(f"no query {query_id} in {self.path}")
        if row["status"] == "answered":
            raise StoreError(f"query {query_id} is already answered: claim the next one")
        if row["holder"] is None:
            raise StoreError(f"query {query_id} is not leased to {holder!r}: claim it with claim_next first")
        if row["holder"] != holder:
            raise StoreError(
                f"query {query_id} is leased to {row['holder']!r}, not {holder!r}: claim another"
            )
        if row["expires_at"] <= now:
            raise StoreError(f"the lease of {holder!r} on query {query_id} expired: claim a query again")
        return float(row["leased_at"])

    def _insert_label(self, label: Label, holder: str) -> None:
        self._write(
            "INSERT INTO annotators (name, first_seen) VALUES (?, ?) ON CONFLICT DO NOTHING",
            [label.annotator, label.created_at],
        )
        self._write(
            "INSERT INTO labels (query_id, holder, choice, annotator, source, created_at, seconds)"
            " VALUES (?, ?, ?, ?, ?, ?, ?)",
            [
                label.query_id,
                holder,
                label.choice,
                label.annotator,
                label.source,
                label.created_at,
                label.seconds,
            ],
        )
        self._write("DELETE FROM leases WHERE query_id = ?", [label.query_id])
        self._write("UPDATE queries SET status = 'answered' WHERE id = ?", [label.query_id])

    def record_label(self, label: Label, holder: str) -> None:
        """Store a label given elsewhere (an imported dataset): no lease, its own timestamps, and
        its annotator's name as `clean_annotator` makes it."""
        label = dataclasses.replace(label, annotator=_annotator(label.annotator))
        with self.transaction():
            if self.get_query(label.query_id).status == "answered":
                raise StoreError(f"query {label.query_id} is already answered")
            self._insert_label(label, holder)

    def undo_last(self, holder: str, lease_seconds: float = DEFAULT_LEASE_SECONDS) -> Query | None:
        """Take back `holder`'s most recent label and lease its query back to `holder` to answer again.

        Returns:
            The query, leased to `holder`, or None if `holder` has no label left to undo.

        Raises:
            StoreError: That label's feedback session is closed, so the trainer may have used it.
        """
        now = time.time()
        with self.transaction():
            row = self._one(
                "SELECT l.id, l.query_id, l.annotator, q.run_id, q.session, s.closed_at FROM labels l"
                " JOIN queries q ON q.id = l.query_id"
                " JOIN sessions s ON s.run_id = q.run_id AND s.session = q.session"
                " WHERE l.holder = ? AND l.undone_at IS NULL ORDER BY l.id DESC LIMIT 1",
                [holder],
            )
            if row is None:
                return None
            if row["closed_at"] is not None:
                raise StoreError(
                    f"session {row['session']} of run {row['run_id']!r} is closed: its labels are final"
                )
            self._write("UPDATE labels SET undone_at = ? WHERE id = ?", [_iso(now), row["id"]])
            self._lease(row["query_id"], holder, now, lease_seconds, row["annotator"])
            return self.get_query(row["query_id"])

    def labelled_queries(
        self, run_id: str, session: int | None = None, checks: bool = False
    ) -> list[LabelledQuery]:
        """The run's answered queries with their labels, skips included, in the order answered.

        `checks=True` includes the answered checks (pairs asked again, `rune.store.checks`): every
        label there is. Without, each pair appears once, as the label budget counts it.
        """
        rows = self._all(
            f"SELECT {_QUERY_COLUMNS}, l.choice, l.annotator, l.source, l.seconds,"
            " l.created_at AS labelled_at FROM labels l JOIN queries q ON q.id = l.query_id"
            " WHERE q.run_id = ? AND l.undone_at IS NULL AND (? IS NULL OR q.session = ?)"
            " AND (? OR q.copy_of IS NULL) ORDER BY l.id",
            [run_id, session, session, checks],
        )
        return [_to_labelled(row) for row in rows]

    def labels_for_session(self, run_id: str, session: int) -> list[Label]:
        """The labels of one feedback session, skips included."""
        return [labelled.label for labelled in self.labelled_queries(run_id, session)]

    def answered_pairs(self, run_id: str) -> list[AnsweredPair]:
        """Every labelled pair of the run that reward training can use (skips left out)."""
        return [
            AnsweredPair(lq.query.id, lq.query.segment0_id, lq.query.segment1_id, value)
            for lq in self.labelled_queries(run_id)
            if (value := lq.label.value) is not None
        ]

    def count_labels(self, run_id: str, skips: bool = True) -> int:
        """How many queries of the run have a label (checks are not counted): with `skips`, the
        feedback spent; without, `len(answered_pairs(run_id))`, the labels the budget counts, which
        the trainer asks every step, so this reads no rows."""
        row = self._one(
            "SELECT count(*) FROM labels l JOIN queries q ON q.id = l.query_id"
            " WHERE q.run_id = ? AND l.undone_at IS NULL AND q.copy_of IS NULL AND (? OR l.choice != 'skip')",
            [run_id, skips],
        )
        assert row is not None
        return int(row[0])

    # Checks of the labellers, and labellers excluded from training.

    def plan_checks(self, plans: Mapping[int, CheckKind]) -> None:
        """Plan a check for each of these original queries: `overlap` or `repeat`."""
        with self.transaction():
            for query_id, kind in plans.items():
                if kind not in PLANNED_CHECKS:
                    raise StoreError(f"a query plans an overlap or a repeat, not {kind!r}")
                if (
                    self._write(
                        "UPDATE queries SET planned_check = ? WHERE id = ? AND copy_of IS NULL",
                        [kind, query_id],
                    ).rowcount
                    == 0
                ):
                    raise StoreError(f"no original query {query_id} in {self.path} to plan a check for")

    def set_truth(self, query_id: int, truth: float | None) -> None:
        """Make an original query a gold pair whose true answer is `truth` (0 left, 1 right), or,
        with None, an ordinary pair again. The truth is never shown to a labeller."""
        if truth not in (None, 0.0, 1.0):
            raise StoreError(f"a gold pair's truth is 0 (left better) or 1 (right better), not {truth}")
        with self.transaction():
            if (
                self._write(
                    "UPDATE queries SET truth = ?, planned_check = NULL WHERE id = ? AND copy_of IS NULL",
                    [truth, query_id],
                ).rowcount
                == 0
            ):
                raise StoreError(f"no original query {query_id} in {self.path} to make a gold pair")

    def gold_count(self, run_id: str) -> int:
        """How many of the run's pairs are gold pairs."""
        row = self._one("SELECT count(*) FROM queries WHERE run_id = ? AND truth IS NOT NULL", [run_id])
        assert row is not None
        return int(row[0])

    def query_checks(self, run_id: str) -> dict[int, QueryCheck]:
        """What each query of the run is to the checks, by query id."""
        rows = self._all(
            "SELECT q.id, q.copy_of, q.check_kind, q.planned_check, o.truth, q.segment0_id, o.segment0_id AS"
            " original0 FROM queries q JOIN queries o ON o.id = coalesce(q.copy_of, q.id) WHERE q.run_id = ?",
            [run_id],
        )
        return {
            row["id"]: QueryCheck(
                query_id=row["id"],
                pair=row["copy_of"] if row["copy_of"] is not None else row["id"],
                check=row["check_kind"] if row["check_kind"] in CHECK_KINDS else None,
                planned=row["planned_check"] if row["planned_check"] in PLANNED_CHECKS else None,
                truth=None if row["truth"] is None else float(row["truth"]),
                swapped=row["segment0_id"] != row["original0"],
            )
            for row in rows
        }

    def set_excluded(self, run_id: str, annotator: str, excluded: bool) -> None:
        """Exclude a labeller's labels from the run's reward training, or take them back in; the
        labels stay in the store (and in exports, flagged)."""
        name = _annotator(annotator)
        with self.transaction():
            self._require_run(run_id)
            if excluded:
                self._write(
                    "INSERT INTO exclusions (run_id, annotator, excluded_at) VALUES (?, ?, ?)"
                    " ON CONFLICT DO NOTHING",
                    [run_id, name, _iso(time.time())],
                )
            else:
                self._write("DELETE FROM exclusions WHERE run_id = ? AND annotator = ?", [run_id, name])

    def excluded(self, run_id: str) -> frozenset[str]:
        """The labellers whose labels the run's reward training leaves out."""
        rows = self._all("SELECT annotator FROM exclusions WHERE run_id = ?", [run_id])
        return frozenset(row[0] for row in rows)

    # Metrics and events.

    def add_metrics(self, run_id: str, step: int, values: Mapping[str, float]) -> None:
        """Log scalars measured at environment step `step`."""
        now = _iso(time.time())
        with self.transaction():
            self._require_run(run_id)
            self._conn.executemany(
                "INSERT INTO metrics (run_id, step, name, value, created_at) VALUES (?, ?, ?, ?, ?)",
                [(run_id, step, name, float(value), now) for name, value in values.items()],
            )

    def metrics(self, run_id: str, name: str) -> list[Metric]:
        """One metric's history, by step."""
        rows = self._all(
            "SELECT run_id, step, name, value, created_at FROM metrics WHERE run_id = ? AND name = ?"
            " ORDER BY step, id",
            [run_id, name],
        )
        return [Metric(**{**dict(row), "value": _real(row["value"])}) for row in rows]

    def add_event(self, run_id: str, kind: str, message: str) -> int:
        """Log an event (`phase`, `error`, ...); returns its id."""
        with self.transaction():
            self._require_run(run_id)
            cursor = self._write(
                "INSERT INTO events (run_id, kind, message, created_at) VALUES (?, ?, ?, ?)",
                [run_id, kind, message, _iso(time.time())],
            )
        assert cursor.lastrowid is not None
        return cursor.lastrowid

    def events(self, run_id: str, kind: str | None = None, after: int = 0) -> list[Event]:
        """The run's events in order, optionally of one kind and only those with id > `after`."""
        rows = self._all(
            "SELECT id, run_id, kind, message, created_at FROM events"
            " WHERE run_id = ? AND (? IS NULL OR kind = ?) AND id > ? ORDER BY id",
            [run_id, kind, kind, after],
        )
        return [Event(**dict(row)) for row in rows]
