"""Overlap, repeats and gold pairs on a real SQLite store: who is asked what, and what it costs.

A check asks an answered pair again; these tests hold it to the guarantees the rest of the queue
keeps: no pair leased to two tabs at once, each original answered once, nothing counted twice
against the label budget, and nothing handed out to a labeller it does not suit.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import sqlite_utils
from store_writer import seed_queries

from rune.store import SCHEMA_VERSION, Store, StoreError
from rune.store.checks import GOLD_GAP, REPEAT_GAP
from rune.store.schema import migrations, schema_version

RUN = "run-0"


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    with Store.open(tmp_path / "run") as store:
        store.create_run(RUN, {"task": "door-close-v3", "seed": 0})
        yield store


def answer(store: Store, holder: str, annotator: str, choice: str = "left") -> int | None:
    """Claim as `annotator` in tab `holder` and answer; the query id, or None if none came."""
    query = store.claim_next(RUN, holder, annotator=annotator)
    if query is None:
        return None
    store.submit_label(query.id, holder, choice, annotator=annotator, source="scripted")  # type: ignore[arg-type]
    return query.id


def test_an_overlap_goes_to_a_second_labeller_once_and_costs_no_budget(store: Store) -> None:
    seed_queries(store, RUN, 3, np.random.default_rng(0))
    first = store.claim_next(RUN, "tab-a", annotator="ada")
    assert first is not None
    store.plan_checks({first.id: "overlap"})
    store.submit_label(first.id, "tab-a", "left", annotator="ada", source="human")
    # ada is never shown her own pair again as an overlap; bo is, at once.
    mine = store.claim_next(RUN, "tab-a", annotator="ada")
    assert mine is not None and store.query_checks(RUN)[mine.id].check is None
    copy = store.claim_next(RUN, "tab-b", annotator="bo")
    assert copy is not None
    info = store.query_checks(RUN)[copy.id]
    assert (info.check, info.pair, info.swapped) == ("overlap", first.id, False)
    assert (copy.segment0_id, copy.segment1_id) == (first.segment0_id, first.segment1_id)
    store.submit_label(copy.id, "tab-b", "right", annotator="bo", source="human")
    # Nobody gets a second overlap of that pair: cy gets the last fresh one, then nothing.
    last = store.claim_next(RUN, "tab-c", annotator="cy")
    assert last is not None and store.query_checks(RUN)[last.id].check is None
    store.release("tab-c")
    store.release("tab-a")
    assert store.count_labels(RUN) == len(store.answered_pairs(RUN)) == 1
    assert store.pending_count(RUN) == 2
    assert len(store.labelled_queries(RUN, checks=True)) == 2


def test_a_repeat_comes_back_to_the_same_labeller_later_with_sides_swapped(store: Store) -> None:
    ids = seed_queries(store, RUN, REPEAT_GAP + 3, np.random.default_rng(1))
    store.plan_checks({ids[0]: "repeat"})
    while store.get_query(ids[0]).status != "answered":
        assert answer(store, "tab-a", "ada") is not None
    original = store.get_query(ids[0])
    seen = []
    for _ in range(REPEAT_GAP):
        query = store.claim_next(RUN, "tab-b", annotator="bo")  # bo never gets ada's repeat
        assert query is not None and store.query_checks(RUN)[query.id].check is None
        store.release("tab-b")
        query_id = answer(store, "tab-a", "ada")
        assert query_id is not None
        seen.append(store.query_checks(RUN)[query_id].check)
    assert seen == [None] * REPEAT_GAP  # not before REPEAT_GAP of her labels have passed
    repeat = store.claim_next(RUN, "tab-a", annotator="ada")
    assert repeat is not None
    info = store.query_checks(RUN)[repeat.id]
    assert (info.check, info.pair, info.swapped) == ("repeat", ids[0], True)
    assert (repeat.segment0_id, repeat.segment1_id) == (original.segment1_id, original.segment0_id)
    assert repeat.mean_pref == pytest.approx(1 - original.mean_pref)


def test_gold_pairs_reach_every_labeller_once_spaced_out(store: Store) -> None:
    ids = seed_queries(store, RUN, 20, np.random.default_rng(2))
    store.set_truth(ids[0], 1.0)
    store.set_truth(ids[1], 0.0)
    assert store.gold_count(RUN) == 2
    given: dict[str, list[int]] = {"ada": [], "bo": []}
    for _ in range(12):
        for name in given:
            query_id = answer(store, f"tab-{name}", name)
            if query_id is not None:
                given[name].append(query_id)
    checks = store.query_checks(RUN)
    for name, queries in given.items():
        gold_at = [i for i, q in enumerate(queries) if checks[q].truth is not None]
        pairs = [checks[queries[i]].pair for i in gold_at]
        assert sorted(pairs) == sorted(ids[:2]), (name, pairs)  # each gold pair once
        copies = [i for i in gold_at if checks[queries[i]].check == "gold"]
        previous = [-1, *gold_at]
        for i in copies:  # a gold check waits GOLD_GAP labels after the last gold pair
            assert i - previous[previous.index(i) - 1] - 1 >= GOLD_GAP
    assert store.count_labels(RUN) == 20


def test_one_labeller_in_two_tabs_never_holds_one_gold_pair_twice(store: Store) -> None:
    ids = seed_queries(store, RUN, 20, np.random.default_rng(3))
    store.set_truth(ids[0], 1.0)
    while store.get_query(ids[0]).status != "answered":
        assert answer(store, "tab-x", "ada") is not None
    for _ in range(GOLD_GAP):
        answer(store, "tab-b1", "bo")
    one = store.claim_next(RUN, "tab-b1", annotator="bo")
    two = store.claim_next(RUN, "tab-b2", annotator="bo")
    assert one is not None and two is not None
    checks = store.query_checks(RUN)
    assert [checks[one.id].check, checks[two.id].check].count("gold") == 1


def test_without_an_annotator_or_an_open_session_no_check_is_handed_out(store: Store) -> None:
    ids = seed_queries(store, RUN, 4, np.random.default_rng(4))
    store.plan_checks({q: "overlap" for q in ids})
    store.set_truth(ids[0], 1.0)
    while answer(store, "tab-a", "ada") is not None:
        pass
    assert store.claim_next(RUN, "tab-b") is None  # no name: the queue as it always was
    assert store.pending_count(RUN) == 0
    store.close_session(RUN, 0)
    assert store.claim_next(RUN, "tab-b", annotator="bo") is None
    seed_queries(store, RUN, 1, np.random.default_rng(5), session=1)
    query = store.claim_next(RUN, "tab-b", annotator="bo")
    assert query is not None and query.session == 1
    assert store.query_checks(RUN)[query.id].check == "overlap"  # checks go to the open session


def test_a_check_whose_lease_ended_waits_for_a_labeller_it_suits(store: Store) -> None:
    ids = seed_queries(store, RUN, 1, np.random.default_rng(6))
    store.plan_checks({ids[0]: "overlap"})
    assert answer(store, "tab-a", "ada") == ids[0]
    copy = store.claim_next(RUN, "tab-b", annotator="bo")
    assert copy is not None
    store.release("tab-b")
    assert store.claim_next(RUN, "tab-a", annotator="ada") is None  # her own pair: never
    again = store.claim_next(RUN, "tab-c", annotator="cy")
    assert again is not None and again.id == copy.id  # the same check, not a new one
    assert len(store.query_checks(RUN)) == 2


def test_many_labellers_keep_every_guarantee(store: Store) -> None:
    """Three labellers in five tabs claim, answer, release and undo at random; then the books balance."""
    rng = np.random.default_rng(7)
    ids = seed_queries(store, RUN, 60, rng)
    store.plan_checks({q: ("overlap", "repeat")[i % 2] for i, q in enumerate(ids[:16])})
    for q in ids[20:23]:
        store.set_truth(q, 1.0)
    tabs = {"t1": "ada", "t2": "ada", "t3": "bo", "t4": "cy", "t5": "cy"}
    for _ in range(400):
        holder = str(rng.choice(list(tabs)))
        query = store.claim_next(RUN, holder, annotator=tabs[holder])
        action = rng.random()
        if query is not None and action < 0.8:
            store.submit_label(query.id, holder, "left", annotator=tabs[holder], source="human")
        elif query is not None and action < 0.9:
            store.release(holder)
        elif action < 0.95:
            store.undo_last(holder)
    checks = store.query_checks(RUN)
    by_pair: dict[int, list[tuple[str, str | None]]] = {}
    for item in store.labelled_queries(RUN, checks=True):
        info = checks[item.query.id]
        by_pair.setdefault(info.pair, []).append((item.label.annotator, info.check))
    for pair, answers in by_pair.items():
        first = [name for name, check in answers if check is None]  # none: its label was undone
        assert len(first) <= 1, (pair, answers)
        overlaps = [name for name, check in answers if check == "overlap"]
        repeats = [name for name, check in answers if check == "repeat"]
        gold = [name for name, check in answers if check == "gold"]
        assert len(overlaps) <= 1 and not set(first) & set(overlaps)
        assert len(repeats) <= 1
        names = first + overlaps + gold
        assert len(names) == len(set(names)), (pair, answers)  # nobody twice but by a repeat
    assert any(check == "overlap" for a in by_pair.values() for _, check in a)
    assert any(check == "gold" for a in by_pair.values() for _, check in a)
    originals = sum(check is None for a in by_pair.values() for _, check in a)
    assert store.count_labels(RUN) == len(store.labelled_queries(RUN)) == originals
    assert store.count_labels(RUN) <= len(ids)


def test_plans_and_truths_are_checked(store: Store) -> None:
    ids = seed_queries(store, RUN, 1, np.random.default_rng(8))
    with pytest.raises(StoreError, match="overlap or a repeat"):
        store.plan_checks({ids[0]: "gold"})
    with pytest.raises(StoreError, match="truth is 0"):
        store.set_truth(ids[0], 0.5)
    with pytest.raises(StoreError, match="no original query 999"):
        store.set_truth(999, 1.0)


def test_exclusions_are_kept_per_run_and_can_be_undone(store: Store) -> None:
    store.set_excluded(RUN, "  ada ", True)
    store.set_excluded(RUN, "ada", True)
    assert store.excluded(RUN) == {"ada"}
    store.set_excluded(RUN, "ada", False)
    assert store.excluded(RUN) == frozenset()
    with pytest.raises(StoreError, match="no run"):
        store.set_excluded("other", "ada", True)


def test_a_version_2_store_is_upgraded_with_every_label_kept(tmp_path: Path) -> None:
    file = tmp_path / "old" / "store.sqlite"
    file.parent.mkdir()
    db = sqlite_utils.Database(file)
    migrations.apply(db, stop_before="m003_labeller_checks")
    assert schema_version(db) == 2
    db.close()
    # The rows of a run labelled by this version, less the columns version 2 did not have.
    with Store.open(tmp_path / "donor") as donor:
        donor.create_run(RUN, {})
        ids = seed_queries(donor, RUN, 3, np.random.default_rng(9))
        for _ in ids[:2]:
            answer(donor, "tab", "ada")
        tables = {
            t: [dict(r) for r in donor._all(f"SELECT * FROM {t}")]
            for t in ("runs", "segments", "sessions", "annotators")
        }
        tables["queries"] = [
            {k: r[k] for k in r.keys() if k not in ("planned_check", "truth", "copy_of", "check_kind")}  # noqa: SIM118 (a Row iterates over its values)
            for r in donor._all("SELECT * FROM queries")
        ]
        tables["labels"] = [dict(r) for r in donor._all("SELECT * FROM labels")]
    old = sqlite_utils.Database(file)
    for table, rows in tables.items():
        old.table(table).insert_all(rows)
    old.close()
    with Store.open(file.parent) as store:
        assert schema_version(sqlite_utils.Database(store._conn)) == SCHEMA_VERSION == 3
        assert store.count_labels(RUN) == 2
        assert [lq.label.annotator for lq in store.labelled_queries(RUN, checks=True)] == ["ada", "ada"]
        assert all(c.check is None and c.truth is None for c in store.query_checks(RUN).values())
        assert store.claim_next(RUN, "tab", annotator="bo") is not None
