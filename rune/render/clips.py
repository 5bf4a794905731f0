"""Clips for labellers: two segments side by side in one H.264 MP4 (GIF as a fallback), cached on disk."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import logging
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Literal, Protocol

import numpy as np

from rune.files import atomic_write
from rune.render.captions import caption_scale, draw_caption
from rune.render.frames import SegmentRenderer, wait_all
from rune.types import Query, Segment

log = logging.getLogger(__name__)

ClipFormat = Literal["mp4", "gif"]
"""`mp4`: H.264, yuv420p, faststart, for a browser `<video>`; `gif`: the fallback."""

MIME_TYPES: dict[ClipFormat, str] = {"mp4": "video/mp4", "gif": "image/gif"}
"""Media type of each clip format, for a `data:` URI."""

H264_CODEC = "libx264"
"""The ffmpeg encoder for MP4 clips."""

H264_OPTIONS = ("-preset", "veryfast", "-crf", "23", "-movflags", "+faststart")
"""x264 settings: fast to encode, small files, playable before the whole file has arrived."""

CAPTIONS = ("Left", "Right")
"""What the two halves of a pair are called, as the labelling buttons say."""


class EncodeError(RuntimeError):
    """ffmpeg could not write the clip."""


@dataclasses.dataclass(frozen=True)
class PairLayout:
    """Where two segments' frames go in one side-by-side frame."""

    width: int
    """Width of one segment's frame."""
    height: int
    """Height of one segment's frame."""
    separator: int = 4
    """Pixels of separator between the two halves (widened by one if the total would be odd)."""
    separator_colour: int = 255
    """Grey level of the separator."""

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the pair frame, both even as yuv420p needs."""
        return _even(2 * self.width + self.separator), _even(self.height)

    def canvas(self, length: int) -> np.ndarray:
        """A blank (length, height, width, 3) uint8 array of pair frames, separator drawn."""
        width, height = self.size
        return np.full((length, height, width, 3), self.separator_colour, np.uint8)

    def left(self, frame: np.ndarray) -> np.ndarray:
        """The view of a pair frame that holds segment 0's frame."""
        return frame[: self.height, : self.width]

    def right(self, frame: np.ndarray) -> np.ndarray:
        """The view of a pair frame that holds segment 1's frame."""
        start = self.size[0] - self.width
        return frame[: self.height, start:]

    def caption(self, frame: np.ndarray) -> None:
        """Write `Left` and `Right` into the top-left corner of each half, in place."""
        scale = caption_scale(self.height)
        margin = 2 * scale
        for half, text in zip((self.left(frame), self.right(frame)), CAPTIONS, strict=True):
            draw_caption(half, text, margin, margin, scale)


def compose_pair(frames0: np.ndarray, frames1: np.ndarray, layout: PairLayout | None = None) -> np.ndarray:
    """Two segments' frames side by side and captioned, (H, height, width, 3); the shorter holds its end."""
    _check_frames(frames0, frames1)
    layout = layout or PairLayout(frames0.shape[2], frames0.shape[1])
    canvas = layout.canvas(max(len(frames0), len(frames1)))
    for t, frame in enumerate(canvas):
        layout.left(frame)[...] = frames0[min(t, len(frames0) - 1)]
        layout.right(frame)[...] = frames1[min(t, len(frames1) - 1)]
        layout.caption(frame)
    return canvas


def encode_pair(frames0: np.ndarray, frames1: np.ndarray, fps: float = 20, fmt: ClipFormat = "mp4") -> bytes:
    """Two segments' frames, (H, h, w, 3) uint8 each, as one side-by-side clip."""
    return encode_frames(compose_pair(frames0, frames1), fps, fmt)


def render_pair_clip(
    renderer: SegmentRenderer, segment0: Segment, segment1: Segment, fps: float = 20, fmt: ClipFormat = "mp4"
) -> bytes:
    """Render two segments side by side and encode them, each pair frame sent to ffmpeg once ready.

    The renderer's threads render both halves of the next frames while ffmpeg, in its own process,
    encodes the finished ones: a pair costs little more than rendering its frames.
    """
    layout = PairLayout(renderer.width, renderer.height)
    canvas = layout.canvas(max(segment0.length, segment1.length))
    halves = [
        [
            renderer.submit(s.task_state, s.physics[min(t, s.length - 1)], out=place(frame))
            for s, place in ((segment0, layout.left), (segment1, layout.right))
        ]
        for t, frame in enumerate(canvas)
    ]

    def frames() -> Iterator[np.ndarray]:
        for frame, pending in zip(canvas, halves, strict=True):
            wait_all(pending)
            layout.caption(frame)
            yield frame

    try:
        return encode_frames(frames(), fps, fmt)
    finally:
        for future in itertools.chain.from_iterable(halves):
            future.cancel()  # after a failure, skip the frames nobody will encode


def render_segment_clip(
    renderer: SegmentRenderer, segment: Segment, stride: int = 1, fps: float = 20, fmt: ClipFormat = "mp4"
) -> bytes:
    """One segment alone, every `stride`-th step (a whole episode at `stride` times the speed)."""
    if stride < 1:
        raise ValueError(f"stride must be at least 1, got {stride}")
    steps = range(0, segment.length, stride)
    pending = [renderer.submit(segment.task_state, segment.physics[t]) for t in steps]
    try:
        return encode_frames((future.result() for future in pending), fps, fmt)
    finally:
        for future in pending:
            future.cancel()


def encode_frames(frames: Iterable[np.ndarray], fps: float = 20, fmt: ClipFormat = "mp4") -> bytes:
    """RGB frames, (h, w, 3) uint8 each, as a clip; an MP4 ffmpeg cannot write becomes a GIF.

    Frames are encoded as they arrive; each must stay unchanged afterwards (for the fallback).
    """
    if fmt not in MIME_TYPES:
        raise ValueError(f"unknown clip format {fmt!r}: choose one of {', '.join(MIME_TYPES)}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    frames = iter(frames)
    if fmt == "gif":
        return encode_gif(list(frames), fps)
    seen: list[np.ndarray] = []
    try:
        return encode_mp4(_remembered(frames, seen), fps)
    except EncodeError as error:
        log.warning("H.264 encoding failed (%s); writing a GIF instead", error)
        return encode_gif([*seen, *frames], fps)


def encode_mp4(frames: Iterable[np.ndarray], fps: float = 20) -> bytes:
    """RGB frames as an H.264 MP4 (yuv420p, faststart) through imageio-ffmpeg; odd sizes are padded."""
    import imageio_ffmpeg

    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError("a clip needs at least one frame")
    height, width = first.shape[:2]
    pad = ["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2"] if width % 2 or height % 2 else []
    with tempfile.TemporaryDirectory(prefix="rune-clip-") as tmp:
        path = Path(tmp) / "clip.mp4"
        writer = imageio_ffmpeg.write_frames(
            str(path),
            (width, height),
            fps=fps,
            codec=H264_CODEC,
            quality=None,
            pix_fmt_out="yuv420p",
            macro_block_size=1,
            ffmpeg_log_level="error",
            output_params=[*pad, *H264_OPTIONS],
        )
        try:
            writer.send(None)
            for frame in itertools.chain([first], frames):
                writer.send(np.ascontiguousarray(frame))
        except OSError as error:  # ffmpeg died: missing encoder, bad options
            raise EncodeError(str(error).strip().splitlines()[0]) from None
        finally:
            writer.close()
        data = path.read_bytes() if path.exists() else b""
    if clip_format(data) != "mp4":
        raise EncodeError(f"ffmpeg wrote no MP4 with {H264_CODEC}")
    return data


def encode_gif(frames: list[np.ndarray], fps: float = 20) -> bytes:
    """RGB frames as a looping GIF (large and slow next to MP4: the fallback)."""
    import imageio.v3 as iio

    if not frames:
        raise ValueError("a clip needs at least one frame")
    data: bytes = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=1000 / fps, loop=0)
    return data


def clip_format(data: bytes) -> ClipFormat | None:
    """`mp4` or `gif` from a clip's first bytes; None for anything else."""
    if data[4:8] == b"ftyp":
        return "mp4"
    if data[:4] == b"GIF8":
        return "gif"
    return None


class ClipCache:
    """Encoded clips on disk, one per query (`query-<id>.mp4`, or `.gif` after a fallback).

    Writes are atomic (a temporary file, then `os.replace`), so a reader never sees half a clip.
    """

    def __init__(self, directory: Path) -> None:
        """Keep clips in `directory` (usually `run_dir / "clips"`), created on the first write."""
        self.directory = Path(directory)

    def path(self, query_id: int) -> Path | None:
        """The cached clip's file, or None if the query has none yet."""
        for fmt in MIME_TYPES:
            candidate = self.directory / f"query-{query_id}.{fmt}"
            if candidate.is_file():
                return candidate
        return None

    def __contains__(self, query_id: object) -> bool:
        return isinstance(query_id, int) and self.path(query_id) is not None

    def get(self, query_id: int) -> bytes | None:
        """The cached clip, or None."""
        path = self.path(query_id)
        if path is None:
            return None
        with contextlib.suppress(FileNotFoundError):
            return path.read_bytes()
        return None

    def put(self, query_id: int, clip: bytes) -> Path:
        """Store a clip (its format read from its bytes) atomically; returns its file."""
        fmt = clip_format(clip)
        if fmt is None:
            raise ValueError("not an MP4 or GIF clip")
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / f"query-{query_id}.{fmt}"
        write_atomic(path, clip)
        return path

    def get_or_render(self, query_id: int, render: Callable[[], bytes]) -> bytes:
        """The cached clip; on a miss, `render()` it, store it and return it."""
        clip = self.get(query_id)
        if clip is None:
            clip = render()
            self.put(query_id, clip)
        return clip


class SegmentSource(Protocol):
    """Where queries and their segments are read from (a `rune.store.Store`)."""

    def get_query(self, query_id: int) -> Query: ...

    def get_segment(self, segment_id: int) -> Segment: ...


def query_clip(
    source: SegmentSource, query_id: int, renderer: SegmentRenderer, cache: ClipCache, fps: float = 20
) -> bytes:
    """A query's side-by-side clip from the cache, rendered and cached first if missing."""

    def render() -> bytes:
        query = source.get_query(query_id)
        segments = source.get_segment(query.segment0_id), source.get_segment(query.segment1_id)
        return render_pair_clip(renderer, *segments, fps=fps)

    return cache.get_or_render(query_id, render)


def write_atomic(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically (`rune.files.atomic_write`)."""
    atomic_write(path, lambda tmp: tmp.write_bytes(data))


def _remembered(frames: Iterator[np.ndarray], seen: list[np.ndarray]) -> Iterator[np.ndarray]:
    for frame in frames:
        seen.append(frame)
        yield frame


def _check_frames(*stacks: np.ndarray) -> None:
    shapes = {stack.shape[1:] for stack in stacks}
    for stack in stacks:
        if stack.ndim != 4 or stack.shape[-1] != 3 or stack.dtype != np.uint8 or len(stack) == 0:
            raise ValueError(
                f"frames must be a non-empty (H, h, w, 3) uint8 array, got {stack.shape} {stack.dtype}"
            )
    if len(shapes) != 1:
        raise ValueError(f"the two segments' frames differ in size: {sorted(shapes)}")


def _even(n: int) -> int:
    return n + n % 2
