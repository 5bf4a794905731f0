"""What the store hands back besides the shared types: runs, metrics, events, answered pairs."""

from __future__ import annotations

import dataclasses
import unicodedata
from collections.abc import Mapping
from typing import Any, Literal, NamedTuple, get_args

from rune.types import Label, Query

RunStatus = Literal["created", "running", "paused", "finished", "failed"]
"""Where a run stands; the trainer moves it along, `set_error` marks it `failed`."""

RUN_STATUSES: tuple[RunStatus, ...] = get_args(RunStatus)


class StoreError(Exception):
    """A store operation refused; the message is one line naming the problem and the fix."""


MAX_ANNOTATOR_LENGTH = 100
"""Characters of an annotator's name the store keeps; the rest is cut off."""


def clean_annotator(name: str) -> str:
    """An annotator's name as the store keeps it: plain text of at most `MAX_ANNOTATOR_LENGTH`.

    Names come from people (a browser's text box) and from scripts and are shown back to
    everyone, so control characters (Unicode category Cc) and format characters (Cf: bidi
    overrides that reverse the text around them, zero-width characters) are dropped, every run of
    whitespace becomes one space, and the name is cut at `MAX_ANNOTATOR_LENGTH` characters. The
    result may be empty.
    """
    visible = "".join(c for c in " ".join(name.split()) if unicodedata.category(c) not in ("Cc", "Cf"))
    return " ".join(visible.split())[:MAX_ANNOTATOR_LENGTH].rstrip()


@dataclasses.dataclass(frozen=True)
class Run:
    """One training run recorded in the store."""

    id: str
    """The run's name, unique in its store."""
    config: Mapping[str, Any]
    """The configuration the run was started with, as stored (JSON)."""
    status: RunStatus
    """Where the run stands."""
    heartbeat: str | None
    """ISO 8601 UTC time of the trainer's last sign of life; None before the first."""
    last_error: str | None
    """The last error the trainer reported; None if none."""
    created_at: str
    """ISO 8601 UTC time the run was created."""


class NewQuery(NamedTuple):
    """A segment pair the selector wants asked; a plain 5-tuple works too."""

    segment0_id: int
    """Left segment's row id."""
    segment1_id: int
    """Right segment's row id."""
    score: float
    """The selector's score."""
    mean_pref: float = 0.5
    """Ensemble mean of P[segment 1 preferred]."""
    disagreement: float = 0.0
    """Ensemble std of P[segment 1 preferred]."""


@dataclasses.dataclass(frozen=True)
class LabelledQuery:
    """An answered query together with its (live, not undone) label."""

    query: Query
    """The query, status `answered`."""
    label: Label
    """The answer it got."""


@dataclasses.dataclass(frozen=True)
class AnsweredPair:
    """What reward-model training needs of one answered query; skips never appear."""

    query_id: int
    """The query answered."""
    segment0_id: int
    """Left segment's row id."""
    segment1_id: int
    """Right segment's row id."""
    label: float
    """P[segment 1 preferred]: 0.0, 0.5 or 1.0."""


CheckKind = Literal["overlap", "repeat", "gold"]
"""Why a pair is asked again: of a second labeller, of the same one later, or as a gold pair."""

CHECK_KINDS: tuple[CheckKind, ...] = get_args(CheckKind)

PLANNED_CHECKS: tuple[CheckKind, ...] = ("overlap", "repeat")
"""The checks a new query may plan (gold pairs are marked with their truth instead)."""


@dataclasses.dataclass(frozen=True)
class QueryCheck:
    """What a query is to the labellers' checks: an original (maybe planning one) or a check."""

    query_id: int
    """The query."""
    pair: int
    """The original query of its pair: its own id, or `copy_of` for a check."""
    check: CheckKind | None
    """The check this query is; None for an original."""
    planned: CheckKind | None
    """An original's planned check (`overlap` or `repeat`); None if none or for a check."""
    truth: float | None
    """The pair's true preference, P[right better] in the original's orientation (a gold pair:
    0 or 1); None if unknown."""
    swapped: bool
    """This query shows the original's segments the other way round (a repeat)."""


@dataclasses.dataclass(frozen=True)
class Metric:
    """One logged scalar."""

    run_id: str
    """The run that logged it."""
    step: int
    """Environment step it refers to."""
    name: str
    """What it measures, for example `reward/accuracy`."""
    value: float
    """Its value."""
    created_at: str
    """ISO 8601 UTC time it was logged."""


@dataclasses.dataclass(frozen=True)
class Event:
    """One line of a run's history: a phase change, an error, a note."""

    id: int
    """Row id, increasing: poll with `events(run_id, after=last_id)`."""
    run_id: str
    """The run it belongs to."""
    kind: str
    """`phase`, `error` or another short word."""
    message: str
    """What happened, one line."""
    created_at: str
    """ISO 8601 UTC time it happened."""
