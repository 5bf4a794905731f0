"""What the Run tab says of each labeller (the text; the browser test shows it in a page)."""

from __future__ import annotations

import dataclasses

from app.labellers import careless, labeller_text, labellers_text
from rune.reliability import Estimate, LabellerReliability, Rate

CAREFUL = LabellerReliability(
    annotator="ada <b>",
    labels=40,
    decisive=38,
    others=Rate(9, 10),
    repeats=Rate(2, 2),
    gold=Rate(0, 0),
    model=Rate(30, 35),
    eps=0.05,
    eps_low=0.01,
    eps_high=0.12,
    weight=0.8,
    median_seconds=4.25,
)


def test_a_careful_labeller_is_listed_with_every_measure_and_not_flagged() -> None:
    text = labeller_text(CAREFUL)
    assert text.startswith("**ada \\<b\\>**")  # the name as typed, never as HTML
    assert "40 labels · 4.2 s per pair (median)" in text
    assert "Reliability 95% (90% interval 88–99%)" in text
    assert "Agrees with others 9/10 (90%) · with self 2/2 (100%) · gold — · reward model 30/35 (86%)" in text
    assert not careless(CAREFUL) and "careless" not in text and "left out" not in text


def test_careless_reversed_and_excluded_labellers_are_pointed_out() -> None:
    sloppy = dataclasses.replace(CAREFUL, annotator="cy", eps=0.4, eps_low=0.3, eps_high=0.5, excluded=True)
    assert careless(sloppy)
    assert "answers look careless" in labeller_text(sloppy) and "left out of training" in labeller_text(
        sloppy
    )
    reversed_ = dataclasses.replace(CAREFUL, annotator="zed", eps=0.9, eps_low=0.8, eps_high=0.95)
    assert "answers look reversed" in labeller_text(reversed_)


def test_the_list_explains_itself_and_waits_for_the_first_label() -> None:
    assert "No labels yet" in labellers_text(None)
    text = labellers_text(Estimate((CAREFUL,), model_eps=0.2))
    assert "reward model's own held-out reliability: 80%" in text and "share of right answers" in text
