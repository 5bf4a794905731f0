"""The Run tab's labellers: how careful each one is, and a switch to leave one out of training.

The monitor reads the run's reliability estimate into its snapshot (`rune.crowd.RunEstimates`,
recomputed only when a label or an exclusion changed), and each operator's tab draws it with a
`LabellersView`: per labeller the labels given, agreement with the others, with
themselves and with gold pairs, the estimated reliability with its 90% interval, the median
seconds per pair, and a checkbox that keeps their labels in training or leaves them out (they
stay in the store and in exports, flagged). A form makes a pair whose answer the operator knows
a gold pair (or an ordinary one again). A labeller whose interval lies wholly below
`CAREFUL_ENOUGH` is pointed out, and one more often wrong than a coin as answering reversed.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import viser

from app.messages import ProblemLog, plain
from rune.reliability import Estimate, LabellerReliability, Rate
from rune.store import Store, StoreError

if TYPE_CHECKING:
    from collections.abc import Callable

CAREFUL_ENOUGH = 0.8
"""Reliability (share of right answers) under which, with 95% certainty, a labeller is pointed out
as careless: their interval's upper end lies below it."""

GOLD_PAIR, GOLD_TRUTH, GOLD_BUTTON = "Gold pair #", "Its true answer", "Set the gold pair"
"""The gold-pair form: a pair the operator knows the answer to is asked of every labeller once."""

TRUTHS: dict[str, float | None] = {"Left is better": 0.0, "Right is better": 1.0, "Not a gold pair": None}
"""The form's answers, as the store keeps a gold pair's truth."""

USE_LABEL = "Train on {name}'s labels"
"""The exclusion switch's label (checked: the labels train the reward model)."""


def _rate(rate: Rate) -> str:
    value = rate.rate
    return "—" if value is None else f"{rate.agreed}/{rate.compared} ({100 * value:.0f}%)"


def _seconds(seconds: float) -> str:
    return "—" if math.isnan(seconds) else f"{seconds:.1f} s"


def careless(entry: LabellerReliability) -> bool:
    """The labeller is right less often than `CAREFUL_ENOUGH`, with 95% certainty."""
    return 1.0 - entry.eps_low < CAREFUL_ENOUGH


def labeller_text(entry: LabellerReliability) -> str:
    """One labeller's lines of the Run tab, as markdown."""
    low, high = 1.0 - entry.eps_high, 1.0 - entry.eps_low
    flag = " — **answers look careless**" if careless(entry) else ""
    if entry.eps_low > 0.5:  # more often wrong than a coin: the opposite answer, on purpose or not
        flag = " — **answers look reversed: was the question misread?**"
    out = " — *left out of training*" if entry.excluded else ""
    return (
        f"**{plain(entry.annotator)}**{flag}{out}  \n"
        f"{entry.labels} labels · {_seconds(entry.median_seconds)} per pair (median)  \n"
        f"Reliability {100 * entry.reliability:.0f}% (90% interval {100 * low:.0f}–{100 * high:.0f}%)  \n"
        f"Agrees with others {_rate(entry.others)} · with self {_rate(entry.repeats)} · "
        f"gold {_rate(entry.gold)} · reward model {_rate(entry.model)}"
    )


def labellers_text(estimate: Estimate | None) -> str:
    """The whole list as markdown, with how the reliability is measured."""
    if estimate is None or not estimate.labellers:
        return "*No labels yet: each labeller appears here with their first.*"
    blocks = [labeller_text(entry) for entry in estimate.labellers]
    if estimate.model_eps is not None:
        model = 100 * (1 - estimate.model_eps)
        blocks.append(f"*The reward model's own held-out reliability: {model:.0f}%.*")
    blocks.append(
        "*Reliability is the estimated share of right answers, from agreement with the others on "
        "shared pairs, with oneself on repeated ones, with gold pairs and with the reward model's "
        "prediction made before the pair was labelled.*"
    )
    return "\n\n".join(blocks)


class LabellersView:
    """The Run tab's labellers folder of one operator's tab."""

    def __init__(
        self,
        gui: viser.GuiApi,
        store: Callable[[], tuple[Store, str]],
        problems: ProblemLog,
    ) -> None:
        """Build the folder; `store()` names the run the switches act on (the app's active one)."""
        self._gui, self._store, self._problems = gui, store, problems
        self._folder = gui.add_folder("Labellers", expand_by_default=True)
        with self._folder:
            self._list = gui.add_markdown(labellers_text(None))
            self._message = gui.add_markdown("")
            self._gold_pair = gui.add_number(
                GOLD_PAIR, 1, min=1, step=1, hint="The number the labelling area shows as Pair #"
            )
            self._gold_truth = gui.add_dropdown(GOLD_TRUTH, tuple(TRUTHS), initial_value="Left is better")
            gui.add_button(GOLD_BUTTON).on_click(lambda _: self._on_gold())
        self._switches: dict[str, viser.GuiCheckboxHandle] = {}

    def render(self, estimate: Estimate | None) -> None:
        """Show the estimate, adding a switch for each new labeller (viser sends only changes)."""
        self._list.content = labellers_text(estimate)
        for entry in () if estimate is None else estimate.labellers:
            switch = self._switches.get(entry.annotator)
            if switch is None:
                with self._folder:
                    switch = self._gui.add_checkbox(
                        USE_LABEL.format(name=entry.annotator[:40]),
                        not entry.excluded,
                        hint="Unchecked: the labels stay in the store and in exports, flagged, but the "
                        "reward model no longer trains on them",
                    )
                switch.on_update(self._switch_handler(entry.annotator))
                self._switches[entry.annotator] = switch
            elif switch.value == entry.excluded:  # another operator's tab changed it
                switch.value = not entry.excluded  # type: ignore[misc]  # viser's setter is typed wider

    def _switch_handler(self, name: str) -> Callable[[viser.GuiEvent], None]:
        def handle(event: viser.GuiEvent) -> None:
            if event.client is not None:  # not `render` following another tab's change
                self._on_switch(name, bool(self._switches[name].value))

        return handle

    def _on_gold(self) -> None:
        store, run_id = self._store()
        query_id, truth = int(self._gold_pair.value), TRUTHS[self._gold_truth.value]
        try:
            if store.get_query(query_id).run_id != run_id:
                raise StoreError(f"pair #{query_id} belongs to another run: give a pair of this one")
            store.set_truth(query_id, truth)
        except StoreError as error:
            self._message.content = f"**Not set:** {plain(error)}"
            return
        self._message.content = (
            f"Pair #{query_id} is an ordinary pair again."
            if truth is None
            else f"Pair #{query_id} is a gold pair: each labeller who has not answered it is asked it "
            "once, and their answers are measured against yours; nobody is told."
        )

    def _on_switch(self, name: str, use: bool) -> None:
        store, run_id = self._store()
        try:
            store.set_excluded(run_id, name, not use)
        except StoreError as error:
            self._message.content = f"**Not changed:** {plain(error)}"
            self._problems.report(str(error))
            return
        self._message.content = (
            f"The reward model trains on {plain(name)}'s labels again from its next training."
            if use
            else f"{plain(name)}'s labels are left out of the reward model's training from its next "
            "training on; they stay in the store and in exports, flagged."
        )
