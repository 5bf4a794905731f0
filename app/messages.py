"""What the app shows and prints: other people's text as plain characters, and each problem once.

viser renders `add_markdown` content as markdown *with raw HTML* (and `add_html` as HTML), so a
name such as `<img src=x onerror=...>` typed in one tab would run in every tab that shows it.
Everything that did not come from this code (names, task names typed into the form, error
messages, paths) goes through `plain` before it is put into markdown.
"""

from __future__ import annotations

import logging
import string
import threading

_MARKDOWN_ESCAPES = {ord(c): "\\" + c for c in string.punctuation}
"""CommonMark lets a backslash escape any ASCII punctuation: escaped, `<`, `*`, `[`, `` ` ``, `&`
and the rest are plain characters, so no tag, entity, emphasis, link or code span can start."""


def plain(value: object) -> str:
    """`value` as markdown that shows exactly its characters, on one line."""
    return " ".join(str(value).split()).translate(_MARKDOWN_ESCAPES)


def counted(n: int, noun: str) -> str:
    """`1 pair`, `3 pairs`: `n` with `noun`, made plural by an `s` unless `n` is 1."""
    return f"{n:,} {noun}" if n == 1 else f"{n:,} {noun}s"


class ProblemLog:
    """Prints each problem once, however often the tabs and the app's threads run into it.

    A full disk fails every claim and every read of the monitor, twice a second; the terminal gets
    one line per distinct message, and the message again only after `clear` (things worked since).
    """

    def __init__(self, logger: logging.Logger) -> None:
        self._logger = logger
        self._seen: set[str] = set()
        self._lock = threading.Lock()

    def report(self, message: str, bug: BaseException | None = None) -> None:
        """Print `message` unless it was printed since the last `clear`.

        Args:
            message: One line; a store fault's message already says what to do.
            bug: An exception nobody expected, printed once as an error with its traceback.
        """
        with self._lock:
            if message in self._seen:
                return
            self._seen.add(message)
        if bug is None:
            self._logger.warning("%s", message)
        else:
            self._logger.error("%s", message, exc_info=bug)

    def clear(self) -> None:
        """Things work again: print the next problem even if it was seen before."""
        with self._lock:
            self._seen.clear()
