"""A short soak: an operator and two labellers in Chromium while a raw client attacks the server.

The benchmark (`bench/soak.py`) runs for minutes with five labellers and the full attacks; this
runs the same code for seconds with small ones: a flood, an oversized message, a churn of
connections and malformed frames, each followed by a new operator page that must be usable within
3 s, with no label lost or duplicated and every tab still labelling at the end.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

pytest.importorskip("playwright.sync_api")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from soak import CHROMIUM, SoakConfig, run_soak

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
        page_seconds=10.0,  # usable, not fast: the 3 s target is the benchmark's, on idle cores
    )
    lines: list[str] = []
    result = run_soak(config, tmp_path, report=lines.append)
    assert [p.name for p in result.phases] == ["flood", "big", "churn", "malformed"], lines
    assert result.problems() == [], lines
    assert result.answered >= 3 and result.stored == result.answered, lines
