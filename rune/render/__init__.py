"""Off-screen rendering of stored segments, and the side-by-side clips labellers compare.

    with SegmentRenderer("door-close-v3", 224, 224) as renderer:
        clip = render_pair_clip(renderer, segment0, segment1)  # H.264 MP4 bytes
    ClipCache(run_dir / "clips").put(query_id, clip)

Importing this package imports neither mujoco nor MetaWorld: the GL backend (`MUJOCO_GL`, EGL by
default) is chosen when the first renderer opens.
"""

from rune.render.backend import INSTALL_HINTS, RenderError, active_backend, select_backend
from rune.render.captions import draw_caption
from rune.render.clips import (
    CAPTIONS,
    MIME_TYPES,
    ClipCache,
    ClipFormat,
    EncodeError,
    PairLayout,
    clip_format,
    compose_pair,
    encode_frames,
    encode_gif,
    encode_mp4,
    encode_pair,
    query_clip,
    render_pair_clip,
    render_segment_clip,
)
from rune.render.frames import FrameRenderer, SegmentRenderer
from rune.render.main import render_main
from rune.render.views import TaskView, task_view

__all__ = [
    "CAPTIONS",
    "INSTALL_HINTS",
    "MIME_TYPES",
    "ClipCache",
    "ClipFormat",
    "EncodeError",
    "FrameRenderer",
    "PairLayout",
    "RenderError",
    "SegmentRenderer",
    "TaskView",
    "active_backend",
    "clip_format",
    "compose_pair",
    "draw_caption",
    "encode_frames",
    "encode_gif",
    "encode_mp4",
    "encode_pair",
    "query_clip",
    "render_main",
    "render_pair_clip",
    "render_segment_clip",
    "select_backend",
    "task_view",
]
