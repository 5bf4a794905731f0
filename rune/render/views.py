"""How each task is shown to labellers: its camera and its question, from assets/tasks.json."""

from __future__ import annotations

import dataclasses
import json
from functools import cache
from pathlib import Path
from typing import Any

_PACKAGE = Path(__file__).resolve().parents[1]
_PLACES = (_PACKAGE.parent / "assets" / "tasks.json", _PACKAGE / "assets" / "tasks.json")
TASKS_JSON = next((path for path in _PLACES if path.exists()), _PLACES[0])
"""Per-task cameras and instructions: one entry per MetaWorld task, plus `default`. It lives in the
repository's assets/ folder, which a wheel carries as rune/assets."""

UPSIDE_DOWN_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})
"""MetaWorld cameras whose images come out rotated by 180 degrees."""

FALLBACK_CAMERA = "corner4"
"""The camera for a task with no entry when the file has no `default` either."""


@dataclasses.dataclass(frozen=True)
class TaskView:
    """What a labeller sees of one task."""

    camera: str
    """MetaWorld camera name, for example `corner3`."""
    instruction: str
    """The question shown above the pair, for example `Which robot closes the door better?`."""


def task_view(task: str) -> TaskView:
    """The task's camera and instruction; the `default` entry (its `{task}` filled in) if unlisted."""
    entries = _entries()
    entry = entries.get(task)
    if entry is not None:
        return entry
    default = entries.get("default", TaskView(FALLBACK_CAMERA, "Which robot does the {task} task better?"))
    words = task.removesuffix("-v3").replace("-", " ")
    return TaskView(default.camera, default.instruction.replace("{task}", words))


@cache
def _entries() -> dict[str, TaskView]:
    try:
        raw = json.loads(TASKS_JSON.read_text())
    except (OSError, ValueError):
        return {}
    return {name: _parse(name, entry) for name, entry in raw.items()}


def _parse(name: str, entry: Any) -> TaskView:
    if not (isinstance(entry, dict) and isinstance(entry.get("camera"), str)):
        raise ValueError(f"{TASKS_JSON}: entry {name!r} needs a string 'camera'")
    return TaskView(camera=entry["camera"], instruction=str(entry.get("instruction", "")))
