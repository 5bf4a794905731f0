"""`rune render RUN_DIR --query ID --out clip.mp4`: one stored query (or segment) to a video file."""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path
from typing import cast

from rune.render.backend import RenderError
from rune.render.clips import ClipFormat, EncodeError, encode_frames, render_pair_clip, write_atomic
from rune.render.frames import SegmentRenderer
from rune.types import Segment

SUFFIX_FORMATS: dict[str, ClipFormat] = {".mp4": "mp4", ".gif": "gif"}
"""Output file suffixes and the clip format each one writes."""


class UsageError(ValueError):
    """Arguments that cannot work together or point nowhere useful."""


@dataclasses.dataclass(frozen=True)
class ClipSettings:
    """How `rune render` draws and encodes a clip."""

    width: int = 224
    """Frame width of one segment."""
    height: int = 224
    """Frame height."""
    camera: str | None = None
    """Camera name in the task's model (`free`: MuJoCo's free camera); None: the task's camera from
    assets/tasks.json or its family's default."""
    fps: float = 20
    """Playback frames per second."""
    quality: bool = False
    """Keep the model's shadows, reflections, skybox and multisampling (about 10x slower)."""
    backend: str | None = None
    """GL backend, `egl` or `osmesa`; None: `MUJOCO_GL`, else EGL."""


def render_main(
    run_dir: Path,
    out: Path,
    query: int | None = None,
    segment: int | None = None,
    *,
    width: int = 224,
    height: int = 224,
    camera: str | None = None,
    fps: float = 20,
    quality: bool = False,
    backend: str | None = None,
) -> int:
    """Write a query's side-by-side clip (or one segment's clip) to `out`; returns the exit status.

    Bad input is reported as one line on stderr with a non-zero status, never a traceback.
    """
    from rune.store import StoreError

    run_dir, out = Path(run_dir), Path(out)
    settings = ClipSettings(width, height, camera, fps, quality, backend)
    try:
        fmt = _check_paths(run_dir, out, query, segment)
        segments = _read_segments(run_dir, query, segment)
        write_atomic(out, _render(segments, fmt, settings))
    except (UsageError, StoreError, RenderError, EncodeError, ValueError) as error:
        print(f"rune render: error: {error}", file=sys.stderr)
        return 2 if isinstance(error, UsageError) else 1
    except OSError as error:
        print(f"rune render: error: cannot write {out}: {error.strerror or error}", file=sys.stderr)
        return 1
    what = f"query {query}" if query is not None else f"segment {segment}"
    print(f"wrote {what} to {out}")
    return 0


def _check_paths(run_dir: Path, out: Path, query: int | None, segment: int | None) -> ClipFormat:
    """Refuse bad arguments before any rendering; returns the clip format named by `out`."""
    if (query is None) == (segment is None):
        raise UsageError("give exactly one of --query ID or --segment ID")
    if not run_dir.is_dir():
        raise UsageError(f"no run directory at {run_dir}")
    fmt = SUFFIX_FORMATS.get(out.suffix.lower())
    if fmt is None:
        raise UsageError(f"cannot tell the video format of {out}: name it .mp4 or .gif")
    if out.is_dir():
        raise UsageError(f"{out} is a directory: name a file such as {out / 'clip.mp4'}")
    if not out.parent.is_dir() or not os.access(out.parent, os.W_OK):
        raise UsageError(f"cannot write {out}: {out.parent} is not a writable directory")
    return fmt


def _read_segments(run_dir: Path, query: int | None, segment: int | None) -> list[Segment]:
    """The query's two segments, or the one segment, from the run's store."""
    from rune.store import Store

    with Store.open(run_dir, create=False) as store:
        if query is None:
            return [store.get_segment(cast(int, segment))]
        asked = store.get_query(query)
        return [store.get_segment(asked.segment0_id), store.get_segment(asked.segment1_id)]


def _render(segments: list[Segment], fmt: ClipFormat, settings: ClipSettings) -> bytes:
    """The clip of one segment, or of two side by side."""
    renderer = SegmentRenderer(
        segments[0].task_state.task,
        settings.width,
        settings.height,
        settings.camera,
        quality=settings.quality,
        backend=settings.backend,
        threads=1,  # a second thread would take as long to open as this one clip takes to render
    )
    with renderer:
        if len(segments) == 2:
            return render_pair_clip(renderer, segments[0], segments[1], settings.fps, fmt)
        return encode_frames(renderer.render_segment(segments[0]), settings.fps, fmt)
