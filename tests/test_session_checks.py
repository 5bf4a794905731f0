"""A person's tab is asked the checks due to them, like any pair and without being told."""

from __future__ import annotations

from pathlib import Path

from test_session import LOOK, Clips, Clock, open_run, waiting

from app.session import LabellingSession


def test_an_overlap_reaches_the_second_person_as_an_ordinary_pair(tmp_path: Path) -> None:
    run = open_run(tmp_path / "run", queries=1)
    try:
        run.store.plan_checks({1: "overlap"})
        clock = Clock()
        ada = LabellingSession(lambda: run, "tab-a", 300.0, Clips(), clock=clock)
        bo = LabellingSession(lambda: run, "tab-b", 300.0, Clips(), clock=clock)
        first = ada.start("ada")
        assert first is not None and first.screen is not None and first.screen.query is not None
        clock.advance(LOOK)
        ada.choose("left")
        assert ada.current is None  # her own pair is never asked of her again as an overlap
        shown = bo.start("bo")
        assert shown is not None and shown.screen is not None and shown.screen.query is not None
        check = shown.screen.query
        assert check.id != 1 and (check.segment0_id, check.segment1_id) == (
            run.store.get_query(1).segment0_id,
            run.store.get_query(1).segment1_id,
        )
        assert "overlap" not in (shown.note or "") and shown.screen.clip is not None
        clock.advance(LOOK)
        after = bo.choose("right")
        assert after is not None and "Saved" in (after.note or "")
        assert run.store.count_labels(run.run_id) == 1  # the check cost no budget
        assert len(run.store.labelled_queries(run.run_id, checks=True)) == 2
        assert bo.tick(waiting(run, 0)) is not None and bo.current is None
    finally:
        run.store.close()
