"""A crowd's labels without a run: labellers of known error rates answering pairs of known truth.

`simulate` gives the `LabelRecord`s a run with these labellers would store, to check the
reliability model (`rune.reliability`) against the truth, in tests and in
`bench/reliability_power.py`, in seconds rather than the hours of a run.
"""

from __future__ import annotations

import numpy as np

from rune.reliability import LabelRecord


def simulate(
    eps: dict[str, float],
    pairs: int,
    rng: np.random.Generator,
    overlap: float = 0.1,
    repeat: float = 0.05,
    gold: int = 0,
    model_eps: float = 0.2,
    model_confident: float = 0.7,
) -> list[LabelRecord]:
    """Labels as a run with these labellers gives them: each pair asked of one labeller in turn, a
    share asked of a second (`overlap`) or of the same one again (`repeat`), `gold` pairs asked of
    everyone; the model predicted each pair wrongly with probability `model_eps`, or not at all."""
    names = list(eps)
    truth = rng.random(pairs) < 0.5
    records = []

    def answer(pair: int, name: str, check: str | None, model_pref: float, known: bool) -> None:
        right = truth[pair] != (rng.random() < eps[name])
        records.append(
            LabelRecord(
                pair=pair,
                annotator=name,
                value=float(right),
                seconds=float(rng.uniform(2, 8)),
                model_pref=model_pref,
                truth=float(truth[pair]) if known else None,
                check=check,  # type: ignore[arg-type]
            )
        )

    for pair in range(pairs):
        if rng.random() < model_confident:
            model_right = truth[pair] != (rng.random() < model_eps)
            model_pref = 0.8 if model_right else 0.2
        else:
            model_pref = 0.5
        first = names[pair % len(names)]
        known = pair < gold
        answer(pair, first, None, model_pref, known)
        draw = rng.random()
        if known:
            for other in names:
                if other != first:
                    answer(pair, other, "gold", model_pref, known)
        elif draw < overlap:
            second = names[(pair + 1 + int(rng.integers(len(names) - 1))) % len(names)]
            answer(pair, second, "overlap", model_pref, known)
        elif draw < overlap + repeat:
            answer(pair, first, "repeat", model_pref, known)
    return records
