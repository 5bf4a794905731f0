"""Several scripted labellers on one run (`--crowd`), through a real store."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from store_writer import seed_queries

from rune.config import ConfigError, TeacherConfig, TrainConfig, validate
from rune.crowd import RunEstimates
from rune.schedule import advice
from rune.store import Store
from teachers import crowd_teachers, parse_crowd_member, run_crowd

RUN = "run-0"
CROWD = ("oracle", "oracle", "mistake:eps=0.4")


def test_crowd_members_parse_with_their_parameters_and_bad_ones_are_refused() -> None:
    assert parse_crowd_member("oracle") == ("oracle", {})
    assert parse_crowd_member("mistake:eps=0.4,gamma=0.9") == ("mistake", {"eps": 0.4, "gamma": 0.9})
    for spec, message in [
        ("orcale", "unknown --crowd labeller 'orcale'"),
        ("mistake:eps", "write PARAM=VALUE"),
        ("mistake:flips=0.4", "write PARAM=VALUE"),
        ("mistake:eps=lots", "eps must be a number"),
    ]:
        with pytest.raises(ConfigError, match=message):
            parse_crowd_member(spec)
    with pytest.raises(ConfigError, match="eps_mistake must lie in"):
        crowd_teachers(TrainConfig(crowd=("mistake:eps=2",)))


def test_crowd_teachers_are_named_by_preset_and_place() -> None:
    teachers = crowd_teachers(TrainConfig(crowd=("oracle", "oracle", "mistake:eps=0.4")))
    assert [t.name for t in teachers] == ["oracle-1", "oracle-2", "mistake-3"]
    assert teachers[2].model.eps_mistake == 0.4 and teachers[0].model.eps_mistake == 0.0


def test_the_crowd_shares_the_pairs_and_answers_each_others_overlaps(tmp_path: Path) -> None:
    with Store.open(tmp_path) as store:
        store.create_run(RUN, {})
        ids = seed_queries(store, RUN, 30, np.random.default_rng(0))
        store.plan_checks({q: "overlap" for q in ids[::3]})
        teachers = crowd_teachers(TrainConfig(crowd=("oracle", "oracle", "mistake:eps=0.4")))
        given = run_crowd(store, RUN, teachers, np.random.default_rng(1))
        labelled = store.labelled_queries(RUN, checks=True)
        checks = store.query_checks(RUN)
    assert given == len(labelled) == 40  # 30 pairs and their 10 overlaps
    share = Counter(lq.label.annotator for lq in labelled if checks[lq.query.id].check is None)
    assert (
        set(share) == {"oracle-1", "oracle-2", "mistake-3"} and max(share.values()) - min(share.values()) <= 3
    )
    first = {lq.query.id: lq.label.annotator for lq in labelled if checks[lq.query.id].check is None}
    for lq in labelled:
        info = checks[lq.query.id]
        if info.check == "overlap":
            assert lq.label.annotator != first[info.pair]


def test_the_checks_options_are_validated() -> None:
    for options, message in [
        ({"overlap": -0.1}, "--overlap must lie in"),
        ({"repeat": 1.5}, "--repeat must lie in"),
        ({"overlap": 0.6, "repeat": 0.6}, "add up to more than 1"),
        ({"gold": -1}, "--gold must not be negative"),
        ({"crowd": ("oracle",), "teacher": TeacherConfig("human")}, "--crowd names scripted labellers"),
        ({"exclude": ("mistake-3", " ")}, "--exclude names labellers"),
    ]:
        with pytest.raises(ConfigError, match=message):
            validate(TrainConfig(**options))  # type: ignore[arg-type]
    assert any("no overlap is asked" in note for note in advice(TrainConfig(overlap=0.1)))
    assert not any("overlap" in note for note in advice(TrainConfig(overlap=0.1, crowd=("oracle", "oracle"))))


def test_the_monitors_estimate_follows_new_labels_and_exclusions_only(tmp_path: Path) -> None:
    with Store.open(tmp_path) as store:
        store.create_run(RUN, {})
        seed_queries(store, RUN, 6, np.random.default_rng(2))
        estimates = RunEstimates(store, RUN)
        assert estimates.read() is None
        query = store.claim_next(RUN, "tab", annotator="ada")
        assert query is not None
        store.submit_label(query.id, "tab", "left", "ada", "human")
        first = estimates.read()
        assert first is not None and first.get("ada") is not None
        assert estimates.read() is first  # nothing changed: not computed again
        store.set_excluded(RUN, "ada", True)
        excluded = estimates.read()
        assert excluded is not first and excluded is not None and excluded.labellers[0].excluded
        store.undo_last("tab")
        store.submit_label(query.id, "tab", "right", "ada", "human")  # the same count, a new answer
        assert estimates.read() is not excluded


def test_a_new_run_starts_with_its_excluded_labellers_switched_off(tmp_path: Path) -> None:
    from rune.train import _open_run

    config = TrainConfig(run_dir=tmp_path / "run", crowd=CROWD, exclude=("mistake-3",))
    with Store.open(tmp_path / "run") as store:
        run_id, _ = _open_run(config, store)
        assert store.excluded(run_id) == {"mistake-3"}
