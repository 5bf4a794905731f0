"""A short soak: an operator and two labellers in Chromium while a raw client attacks the server.

The benchmark (`bench/soak.py`) runs for minutes with five labellers and the full attacks; this
runs the same code for seconds with small ones: a flood, an oversized message, a churn of
connections and malformed frames, each followed by a new operator page that must be usable within
three times the first one's time (the test shares its cores with other tests, which slow every page
alike), with no label lost or duplicated and every tab still labelling at the end.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

pytest.importorskip("playwright.sync_api")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from soak import CHROMIUM, Phase, SoakConfig, SoakResult, run_soak

pytestmark = pytest.mark.browser


def test_a_short_soak_loses_no_label_and_keeps_every_tab_usable(tmp_path: Path) -> None:
    if not CHROMIUM.exists():
        pytest.skip("needs Chromium at /usr/bin/chromium")
    config = SoakConfig(
        seconds=5,
        labellers=2,
        flood=3000,
        big=1,
        big_bytes=4 * 2**20,
        churn=150,
        malformed=200,
        pairs=120,
        phase_timeout=60,
        warmup=100,
        page_seconds=30.0,  # usable at all; the 3 s target is the benchmark's, on idle cores
        page_over_baseline=3.0,  # not left slower by an attack: 1.0-1.3 alone or beside a training test
    )
    lines: list[str] = []
    result = run_soak(config, tmp_path, report=lines.append)
    assert [p.name for p in result.phases] == ["flood", "big", "churn", "malformed"], lines
    assert result.problems() == [], lines
    assert result.answered >= 3 and result.stored == result.answered, lines


def test_a_page_slowed_by_an_attack_is_a_problem_and_one_slowed_by_shared_cores_is_not() -> None:
    config = SoakConfig(page_seconds=30.0, page_over_baseline=3.0)

    def result(baseline: float, after: float) -> SoakResult:
        phase = Phase("churn", "150 connects", 1.0, after, rss_mb=600.0, grown_mb=0.0, threads=10)
        return SoakResult(config, first_rss_mb=600.0, baseline_page_seconds=baseline, phases=[phase])

    assert result(baseline=5.4, after=10.4).problems() == []
    assert result(baseline=2.9, after=10.4).problems() == [
        "after churn: a new operator page took 10.4 s, 3.6 times the first one (2.9 s)"
    ]
    assert result(baseline=12.0, after=31.0).problems() == ["after churn: a new operator page took 31.0 s"]
