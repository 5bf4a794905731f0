"""A person's tab is asked the checks due to them, like any pair and without being told, and sees
the clip already made of the pair."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from test_app import make_run, rollout_segments, wait_until
from test_session import LOOK, Clips, Clock, open_run, waiting

from app.session import LabellingSession
from rune.store import Store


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


def test_a_check_shows_the_clip_already_made_of_its_pair(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import app.clips
    from app.clips import ClipWorker
    from app.runs import ActiveRun

    rendered: list[int] = []
    render = app.clips.render_pair_clip

    def counted(*args: Any, **kwargs: Any) -> bytes:  # the real renderer, counted
        rendered.append(1)
        return render(*args, **kwargs)

    monkeypatch.setattr(app.clips, "render_pair_clip", counted)

    config = make_run(tmp_path / "run", rollout_segments(steps=20), queries=1)
    ready: list[int] = []
    with Store.open(tmp_path / "run") as store:
        store.plan_checks({1: "overlap"})
        worker = ClipWorker(64, 64, prerender=1, on_ready=ready.append)
        worker.follow(ActiveRun(config, store))
        worker.start()
        try:
            wait_until(lambda: 1 in ready, timeout=60)
            first = store.claim_next(config.resolved_run_dir().name, "tab-a", annotator="ada")
            assert first is not None and first.id == 1
            store.submit_label(1, "tab-a", "left", "ada", "human")
            check = store.claim_next(config.resolved_run_dir().name, "tab-b", annotator="bo")
            assert check is not None and check.id == 2
            worker.wake()
            wait_until(lambda: 2 in ready, timeout=10)
            assert worker.clip(2) == worker.clip(1) is not None
            assert len(rendered) == 1  # made once, shown twice
        finally:
            worker.stop()
