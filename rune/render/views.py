"""How each task is shown to labellers: its camera and its question, from assets/tasks.json.

A task the file does not list takes its family's default: MetaWorld's `default` entry, for the
other families the model's first camera and a generic question. A user's own environment
(`module:...`) may name both in its class's `metadata` (`rune_camera`, `rune_question`).
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

from rune.tasks import TaskView

__all__ = ["FALLBACK_CAMERA", "TASKS_JSON", "UPSIDE_DOWN_CAMERAS", "TaskView", "task_view"]

_PACKAGE = Path(__file__).resolve().parents[1]
_PLACES = (_PACKAGE.parent / "assets" / "tasks.json", _PACKAGE / "assets" / "tasks.json")
TASKS_JSON = next((path for path in _PLACES if path.exists()), _PLACES[0])
"""Per-task cameras and instructions: one entry per MetaWorld task, plus `default`, and entries for
the gymnasium and DeepMind Control tasks people label most. It lives in the repository's assets/
folder, which a wheel carries as rune/assets."""

UPSIDE_DOWN_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})
"""MetaWorld cameras whose images come out rotated by 180 degrees."""

FALLBACK_CAMERA = "corner4"
"""The camera for a task with no entry when the file has no `default` either."""


OTHER_FAMILIES_CAMERA = "default"
"""The camera of an unlisted task outside MetaWorld: its model's first camera (gymnasium's and the
suite's locomotion models call it `track` or `side`, and it follows the robot), else the free one."""


def task_view(task: str) -> TaskView:
    """The task's camera and instruction; its family's default (the `{task}` filled in) if unlisted."""
    entries = _entries()
    entry = entries.get(task)
    if entry is not None:
        return entry
    prefix, colon, name = task.partition(":")
    if colon:
        return _other_family_view(prefix, name)
    default = entries.get("default", TaskView(FALLBACK_CAMERA, "Which robot does the {task} task better?"))
    words = task.removesuffix("-v3").replace("-", " ")
    return TaskView(default.camera, default.instruction.replace("{task}", words))


def _other_family_view(prefix: str, name: str) -> TaskView:
    words = name.rsplit(":", 1)[-1] if prefix == "module" else name.rsplit("-v", 1)[0].replace("-", " ")
    view = TaskView(OTHER_FAMILIES_CAMERA, f"Which robot does the {words} task better?")
    if prefix != "module":
        return view
    from rune.gym_envs import module_metadata
    from rune.tasks import UnknownTaskError

    try:
        metadata = module_metadata(name)
    except UnknownTaskError:
        return view
    return TaskView(
        camera=str(metadata.get("rune_camera", view.camera)),
        instruction=str(metadata.get("rune_question", view.instruction)),
    )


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
