"""Which check, if any, a labeller is due next: the store's side of overlap, repeats and gold pairs.

A check asks an answered pair again, as a query of its own (`copy_of` the original), so leases
and labels work for it exactly as for any query. It is made when a labeller claims, in the run's
latest open feedback session, and only for a labeller it suits:

- `overlap`: an original that planned one, answered by someone else; one overlap per original.
- `repeat`: an original that planned one, answered by this labeller at least `REPEAT_GAP` of
  their labels ago (sooner, the answer is remembered rather than given); shown with its segments
  the other way round, so that a repeat is not told from its original by the side it is on.
- `gold`: a pair whose truth is known, once to every labeller who has not answered it, at most
  one in every `GOLD_GAP` of their labels.

Checks never count against the label budget and are never handed out without an annotator's
name (`Store.claim_next(..., annotator=None)` behaves as before checks existed). A check whose
lease ended goes back to waiting for a labeller it suits, never to anyone else. These functions
run inside the claiming transaction of `Store.claim_next`.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterable
from typing import Any, Protocol


class Store(Protocol):
    """The statement helpers of `rune.store.Store` that the checks run inside its transactions
    (the store calls this module, so this module does not import it)."""

    def _all(self, sql: str, params: Iterable[Any] = ()) -> list[sqlite3.Row]: ...

    def _one(self, sql: str, params: Iterable[Any] = ()) -> sqlite3.Row | None: ...

    def _write(self, sql: str, params: Iterable[Any] = ()) -> sqlite3.Cursor: ...


REPEAT_GAP = 5
"""Labels a labeller gives between a pair and its repeat."""

GOLD_GAP = 3
"""Labels a labeller gives between two gold pairs (and before the first)."""


def open_session(store: Store, run_id: str) -> int | None:
    """The run's latest open feedback session, where new checks go; None if all are closed."""
    row = store._one("SELECT max(session) FROM sessions WHERE run_id = ? AND closed_at IS NULL", [run_id])
    return None if row is None or row[0] is None else int(row[0])


def due_check(store: Store, run_id: str, annotator: str, now: str) -> int | None:
    """A check query for `annotator` to answer now, made (at ISO time `now`) if need be; None when
    none is due."""
    session = open_session(store, run_id)
    if session is None:
        return None
    mine = store._all(
        "SELECT l.id, coalesce(q.copy_of, q.id) AS pair, o.truth FROM labels l"
        " JOIN queries q ON q.id = l.query_id JOIN queries o ON o.id = coalesce(q.copy_of, q.id)"
        " WHERE q.run_id = ? AND l.annotator = ? AND l.undone_at IS NULL ORDER BY l.id",
        [run_id, annotator],
    )
    answered = {row["pair"] for row in mine}
    gold_at = [i for i, row in enumerate(mine) if row["truth"] is not None]
    since_gold = len(mine) - (gold_at[-1] + 1 if gold_at else 0)
    copies = _copies(store, run_id)
    for original in store._all(
        "SELECT o.id, o.planned_check, o.truth, l.id AS label_id, l.annotator FROM queries o"
        " JOIN labels l ON l.query_id = o.id AND l.undone_at IS NULL"
        " WHERE o.run_id = ? AND o.copy_of IS NULL AND (o.planned_check IS NOT NULL OR o.truth IS NOT NULL)"
        " ORDER BY o.id",
        [run_id],
    ):
        own = copies.get(original["id"], [])
        if original["truth"] is not None:
            suits = (
                original["id"] not in answered
                and since_gold >= GOLD_GAP
                and not any(c["leased_to"] == annotator for c in own)
            )
            kind = "gold"
        else:
            kind = original["planned_check"]
            done = any(c["status"] != "pending" for c in own)
            later = sum(row["id"] > original["label_id"] for row in mine)
            same = original["annotator"] == annotator
            suits = not done and (same and later >= REPEAT_GAP if kind == "repeat" else not same)
        if suits:
            waiting = [c["id"] for c in own if c["status"] == "pending"]
            return waiting[0] if waiting else _ask_again(store, original["id"], kind, session, now)
    return None


def _copies(store: Store, run_id: str) -> dict[int, list[sqlite3.Row]]:
    """The run's checks by original, with their status and who holds a lease on them."""
    rows = store._all(
        "SELECT c.id, c.copy_of, c.status, l.annotator AS leased_to FROM queries c"
        " LEFT JOIN leases l ON l.query_id = c.id WHERE c.run_id = ? AND c.copy_of IS NOT NULL",
        [run_id],
    )
    by_original: dict[int, list[sqlite3.Row]] = {}
    for row in rows:
        by_original.setdefault(row["copy_of"], []).append(row)
    return by_original


def _ask_again(store: Store, original: int, kind: str, session: int, now: str) -> int:
    """A new pending check of `original` in `session`; a repeat swaps the segments' sides."""
    swap = kind == "repeat"
    left, right = ("segment1_id", "segment0_id") if swap else ("segment0_id", "segment1_id")
    mean = "1.0 - mean_pref" if swap else "mean_pref"
    cursor = store._write(
        "INSERT INTO queries (run_id, session, segment0_id, segment1_id, score, mean_pref, disagreement,"
        f" status, created_at, copy_of, check_kind) SELECT run_id, ?, {left}, {right}, score, {mean},"
        " disagreement, 'pending', ?, id, ? FROM queries WHERE id = ?",
        [session, now, kind, original],
    )
    assert cursor.lastrowid is not None
    return cursor.lastrowid
