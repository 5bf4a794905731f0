"""A tab's views are refreshed by one thread at a time: a new tab's first refresh and the monitor's
tick can come at once, and viser lets a folder be entered by one `with` block at a time."""

from __future__ import annotations

import threading
import time
from typing import Any

from app.server import Tab


class _View:
    """Stands in for the tab's views; counts how many threads are inside a render at once."""

    annotator, labelled = "", 0

    def __init__(self) -> None:
        self.inside, self.most = 0, 0
        self._count = threading.Lock()

    def _render(self, *_: Any) -> None:
        with self._count:
            self.inside += 1
            self.most = max(self.most, self.inside)
        time.sleep(0.05)
        with self._count:
            self.inside -= 1

    refresh = render = _render


def test_two_refreshes_of_one_tab_never_overlap() -> None:
    view = _View()
    tab = Tab("tab-1", "operator", view, view, view)  # type: ignore[arg-type]
    threads = [threading.Thread(target=tab.refresh, args=(None, None)) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert view.most == 1
