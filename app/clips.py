"""Clips ahead of the labellers: background threads render queried segment pairs into the clip cache.

The worker follows one run at a time. It keeps every query that a tab holds without a clip, and
the next `prerender` pending ones in the order `Store.claim_next` hands them out (then those held
back until the pace opens them, `--ask-ahead`), rendered in the cache, so that after a choice the
next pair is already there. Rendering (EGL; each render thread opens and uses its own renderers)
and encoding never run in a UI callback.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import errno
import html
import logging
import threading
from collections.abc import Callable

from app.messages import ProblemLog
from app.runs import ActiveRun
from rune.config import one_line
from rune.render import (
    MIME_TYPES,
    ClipCache,
    SegmentRenderer,
    clip_format,
    render_pair_clip,
    render_segment_clip,
)
from rune.store import Store, StoreError
from rune.train import EVAL_CLIP_EVENT
from rune.types import Query

log = logging.getLogger(__name__)

POLL_SECONDS = 0.1
"""How often the worker looks for new queries when nobody wakes it."""

RETRY_SECONDS = 2.0
"""How often the worker tries again to save a clip the disk refused (full, or gone)."""

CLIP_DIR = "clips"
"""The clip cache's folder inside a run directory."""


EVAL_STRIDE = 5
"""An evaluation episode is shown every this many steps: 500 steps become 100 frames, a 5 s clip at
5x speed that costs a pair's render time, not five."""


@dataclasses.dataclass(frozen=True)
class EvalClip:
    """The latest evaluation episode of the deterministic policy, rendered."""

    segment_id: int
    """Its segment in the store."""
    env_step: int
    """The env step of the evaluation."""
    outcome: str
    """How the episode went, for its caption: `solved the task`, `did not solve the task`, or (for a
    task without a success flag) `returned 123.4`."""
    clip: bytes
    """The clip (MP4, or GIF as the fallback)."""


def parse_eval_event(message: str) -> tuple[int, int, str] | None:
    """`"<segment id> <env step> solved|not solved|return R"` -> (segment id, env step, the caption's
    outcome); None if malformed."""
    parts = message.split(" ", 2)
    if len(parts) != 3 or not parts[0].isdigit() or not parts[1].isdigit():
        return None
    if parts[2].startswith("return "):
        outcome = f"returned {parts[2].removeprefix('return ')}"
    else:
        outcome = "solved the task" if parts[2] == "solved" else "did not solve the task"
    return int(parts[0]), int(parts[1]), outcome


class OpenQueries:
    """A run's unanswered queries that may still be shown, in claim order (session, score, id).

    Queries are found by id: ids count up from 1 and queries are never deleted, so probing the
    id after the last one seen finds the new ones with the store's public reads. A pending query
    of a closed session is dropped: its clip would never be shown. (The `continuous` schedule
    keeps several sessions open at once, as batches of one queue.)
    """

    def __init__(self, store: Store, run_id: str) -> None:
        self.store, self.run_id = store, run_id
        self._next_id = 1
        self._open: dict[int, Query] = {}
        self._closed: set[int] = set()  # sessions seen closed: closing is for good

    def refresh(self) -> list[Query]:
        """Pick up new queries, drop answered and stale ones; the rest in claim order."""
        while True:
            try:
                query = self.store.get_query(self._next_id)
            except StoreError:
                break
            self._next_id += 1
            if query.run_id == self.run_id and query.status != "answered":
                self._open[query.id] = query
        for query_id in list(self._open):
            query = self.store.get_query(query_id)
            stale = query.status in ("pending", "ahead") and self._is_closed(query.session)
            if query.status == "answered" or stale:
                del self._open[query_id]
            else:
                self._open[query_id] = query
        return sorted(self._open.values(), key=lambda q: (q.session, -q.score, q.id))

    def _is_closed(self, session: int) -> bool:
        if session not in self._closed and self.store.session_closed(self.run_id, session):
            self._closed.add(session)
        return session in self._closed


def wanted(open_queries: list[Query], have: Callable[[int], bool], prerender: int) -> list[Query]:
    """What to render next: leased queries without a clip, then the first `prerender` of the
    pending ones and, after them, of those held back until the pace opens them (`--ask-ahead`)."""
    leased = [q for q in open_queries if q.status == "leased" and not have(q.id)]
    pending = [q for q in open_queries if q.status == "pending"]
    ahead = [q for q in open_queries if q.status == "ahead"]
    return leased + [q for q in (pending + ahead)[:prerender] if not have(q.id)]


@dataclasses.dataclass(frozen=True)
class ClipTarget:
    """The run the worker renders for."""

    store: Store
    """The run's store."""
    run_id: str
    """The run."""
    task: str
    """Its task, of any family (picks the renderer)."""
    cache: ClipCache
    """Where its clips go."""


RENDER_THREADS = 1
"""Render threads per task. The software rasteriser renders in the calling thread, so each thread
takes a core while ffmpeg encodes the finished frames. `rune serve` renders on one thread and
trains on one (its `--threads 1`): on two cores the trainer and the clips each keep a core while
a person labels, rather than contending for both (`--render-threads 2` halves a pair's latency
where the trainer waits for labels anyway, as in `--schedule sessions`)."""


class ClipWorker:
    """Pending queries' clips into the cache before anyone claims them, in background threads.

    A dispatcher thread picks the next query and has `render_pair_clip` render its two segments
    over the task's render threads while ffmpeg encodes the finished frames; it stores the clip and
    then runs `on_ready(query_id)`. With no pair to render, it renders the run's latest evaluation
    episode (`eval_clip`), so people see what the policy does now.

    The thread never dies silently. A clip the disk will not take (full, or the folder gone) is
    kept and saved again every `RETRY_SECONDS` until it goes in, and meanwhile `stalled` says why
    (the tabs show it, the terminal gets it once); a pair whose segments cannot be rendered is that
    pair's `failure`. Anything else (a bug, a renderer that broke) would fail every later pair too:
    the thread logs it in one line and calls `on_fatal`, and the app stops.
    """

    def __init__(
        self,
        width: int,
        height: int,
        prerender: int,
        on_ready: Callable[[int], None] = lambda query_id: None,
        fps: int = 20,
        threads: int = RENDER_THREADS,
        problems: ProblemLog | None = None,
        on_fatal: Callable[[str], None] = lambda reason: None,
    ) -> None:
        """Render `width` x `height` per segment, keeping `prerender` pending pairs ready; store
        and disk faults go to `problems` (printed once), as it meets them ten times a second;
        `on_fatal(reason)` when the thread cannot go on."""
        self.width, self.height, self.prerender, self.fps, self.threads = (
            width,
            height,
            prerender,
            fps,
            threads,
        )
        self.on_ready, self.on_fatal = on_ready, on_fatal
        self._problems = ProblemLog(log) if problems is None else problems
        self.broken: str | None = None
        """Why no clip can be rendered at all (no GL here, or the thread stopped), or None."""
        self.stalled: str | None = None
        """Why clips are not being saved just now (a full disk); they go on by themselves once it
        is fixed. None while they are."""
        self._unsaved: tuple[ClipTarget, int, bytes] | None = None
        self._target: ClipTarget | None = None
        self._feed: OpenQueries | None = None
        self._failed: dict[int, str] = {}
        self._made: dict[tuple[str, int, int], int] = {}
        """(run, left segment, right segment) -> the query whose clip shows them: a pair asked
        again (an overlap, a gold pair) shows the clip already made."""
        self._eval: EvalClip | None = None
        self._eval_seen: tuple[Store | None, int] = (None, 0)  # (store, the last evaluation event read)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rune-clips", daemon=True)

    def follow(self, run: ActiveRun | None) -> None:
        """Render for this run from now on (its clips go to `run_dir/clips`); None: render nothing."""
        target = None
        if run is not None:
            target = ClipTarget(run.store, run.run_id, run.config.task, ClipCache(run.run_dir / CLIP_DIR))
        with self._lock:
            self._target, self._failed, self._eval = target, {}, None
        self.wake()

    def start(self) -> None:
        """Start the threads."""
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Finish the clip in hand and end the threads."""
        self._stopping.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def wake(self) -> None:
        """Look for work now (a query was claimed, answered or asked)."""
        self._wake.set()

    def clip(self, query_id: int) -> bytes | None:
        """The query's rendered clip (MP4, or GIF if ffmpeg could not write H.264), or None."""
        target = self._target
        return None if target is None else target.cache.get(query_id)

    def eval_clip(self) -> EvalClip | None:
        """The followed run's latest evaluation episode, rendered (None before the first)."""
        return self._eval

    def failure(self, query_id: int) -> str | None:
        """Why the query's clip could not be rendered (that pair, or every pair), or None."""
        return self._failed.get(query_id) or self.broken

    # The dispatcher thread.

    def _run(self) -> None:
        with contextlib.ExitStack() as stack:
            renderers: dict[str, SegmentRenderer | None] = {}
            while not self._stopping.is_set():
                try:
                    busy = self._step(stack, renderers)
                except Exception as error:  # it would fail every later pair too
                    self._give_up(error)
                    return
                if not busy:
                    self._wake.wait(RETRY_SECONDS if self._unsaved is not None else POLL_SECONDS)
                    self._wake.clear()

    def _step(self, stack: contextlib.ExitStack, renderers: dict[str, SegmentRenderer | None]) -> bool:
        """Save the clip the disk refused, else render what is wanted next; whether that got done."""
        target = self._target
        if self._unsaved is not None:
            if self._unsaved[0] is target:
                return self._save(*self._unsaved)
            self._unsaved = None  # a run nobody follows any more
        if target is not None and target.task not in renderers:
            # Opened as soon as a run is followed: the first pair of a session then costs
            # only its own frames, not the renderers' start-up too.
            renderers[target.task] = self._open(stack, target.task)
        renderer = None if target is None else renderers[target.task]
        return target is not None and renderer is not None and self._work(target, renderer)

    def _save(self, target: ClipTarget, query_id: int, clip: bytes) -> bool:
        """Put the clip in the cache; if the disk refuses, keep it and say why (once). Whether it went in."""
        try:
            target.cache.put(query_id, clip)
        except OSError as error:
            self._unsaved = (target, query_id, clip)
            then = (
                "once there is room" if error.errno in (errno.ENOSPC, errno.EDQUOT) else "once that is fixed"
            )
            self.stalled = (
                f"clips cannot be saved in {target.cache.directory} ({error.strerror or error}): they go on "
                f"by themselves {then}"
            )
            self._problems.report(self.stalled)
            return False
        self._unsaved = None
        if self.stalled is not None:
            self.stalled = None
            self._problems.clear()  # so the next fault is said again
            log.info("clips are saved again")
        self._ready(query_id)
        return True

    def _ready(self, query_id: int) -> None:
        try:
            self.on_ready(query_id)
        except Exception as error:  # one tab's trouble must not stop every tab's clips
            self._problems.report(f"a tab could not take clip {query_id}: {error!r}", error)

    def _give_up(self, error: Exception) -> None:
        """Say in one line why no clip will be rendered any more (its traceback only when debugging)."""
        self.broken = f"the clip renderer stopped: {one_line(error)}"
        log.error("%s", self.broken, exc_info=error if log.isEnabledFor(logging.DEBUG) else None)
        self.on_fatal(self.broken)

    def _open(self, stack: contextlib.ExitStack, task: str) -> SegmentRenderer | None:
        """The task's renderer with all its threads up, or None (no GL here: every pair says why)."""
        try:
            renderer = SegmentRenderer(task, self.width, self.height, threads=self.threads)
        except Exception as error:
            self.broken = f"clips cannot be rendered here: {error}"
            log.error("%s", self.broken)
            return None
        stack.enter_context(renderer)
        renderer.wait_ready()
        self.broken = None
        return renderer

    def _next_job(self, target: ClipTarget) -> Query | None:
        try:
            open_queries = self._open_queries(target).refresh()
        except StoreError as error:
            self._problems.report(f"the clip worker cannot read the store: {error}")
            return None

        def done(query_id: int) -> bool:
            return query_id in self._failed or query_id in target.cache

        todo = wanted(open_queries, done, self.prerender)
        return todo[0] if todo else None

    def _open_queries(self, target: ClipTarget) -> OpenQueries:
        if self._feed is None or self._feed.store is not target.store or self._feed.run_id != target.run_id:
            self._feed = OpenQueries(target.store, target.run_id)
        return self._feed

    def _work(self, target: ClipTarget, renderer: SegmentRenderer) -> bool:
        """Render the next pair, or else a new evaluation episode; whether there was anything."""
        job = self._next_job(target)
        if job is not None:
            self._render(target, job, renderer)
            return True
        return self._render_eval(target, renderer)

    def _render_eval(self, target: ClipTarget, renderer: SegmentRenderer) -> bool:
        """Render the run's newest evaluation episode if it is new; whether there was one."""
        store, after = self._eval_seen
        if store is not target.store:
            after = 0
        try:
            events = target.store.events(target.run_id, EVAL_CLIP_EVENT, after=after)
        except StoreError as error:
            self._problems.report(f"the clip worker cannot read the store: {error}")
            return False
        if not events:
            return False
        self._eval_seen = (target.store, events[-1].id)
        parsed = parse_eval_event(events[-1].message)
        if parsed is None:
            return False
        segment_id, env_step, outcome = parsed
        try:
            segment = target.store.get_segment(segment_id)
            clip = render_segment_clip(renderer, segment, stride=EVAL_STRIDE, fps=self.fps)
        except Exception:  # the pairs matter more: a failed evaluation clip is only logged
            log.exception("cannot render the evaluation episode (segment %d)", segment_id)
            return True
        if self._target is target:
            self._eval = EvalClip(segment_id, env_step, outcome, clip)
        return True

    def _render(self, target: ClipTarget, query: Query, renderer: SegmentRenderer) -> None:
        pair = (target.run_id, query.segment0_id, query.segment1_id)
        made = self._made.get(pair)
        clip = None if made is None else target.cache.get(made)
        if clip is not None:
            self._save(target, query.id, clip)
            return
        try:
            left, right = (target.store.get_segment(i) for i in (query.segment0_id, query.segment1_id))
            clip = render_pair_clip(renderer, left, right, fps=self.fps)
        except Exception as error:  # one bad segment must not stop the clips of every other query
            log.exception("cannot render query %d", query.id)
            self._failed[query.id] = f"{type(error).__name__}: {error}"
            self._ready(query.id)
        else:
            self._made[pair] = query.id
            self._save(target, query.id, clip)


SPEEDS = {"0.5x": 0.5, "1x": 1.0, "2x": 2.0}
"""Playback speeds offered, by button label."""

NOTE_COLOUR = "#495057"
"""Grey of the small notes under a clip: 7.9:1 on white (WCAG AA asks 4.5:1 of small text)."""


def _media(clip: bytes, css_class: str, alt: str, video_attributes: str = "") -> tuple[str, bool]:
    """A clip inline as a data URI: a looping, muted, autoplaying `<video>` (with
    `video_attributes`), or an `<img>` for a GIF; and whether it is a video. `alt` (plain text) is
    what a screen reader says of it."""
    fmt = clip_format(clip) or "mp4"
    source = f"data:{MIME_TYPES[fmt]};base64,{base64.b64encode(clip).decode('ascii')}"
    style = "width:100%;display:block;border-radius:6px;background:#111"
    said = html.escape(alt, quote=True)
    if fmt == "gif":
        return f'<img class="{css_class}" src="{source}" alt="{said}" style="{style}">', False
    attributes = " ".join(filter(None, ["autoplay loop muted playsinline", video_attributes]))
    video = f'<video class="{css_class}" src="{source}" {attributes} aria-label="{said}" style="{style}">'
    return f"{video}</video>", True


def clip_html(query_id: int, clip: bytes, speed: float, nonce: int, alt: str) -> str:
    """A pair's clip inline as a data URI: a looping, muted, autoplaying `<video>` at `speed`, which
    a screen reader describes as `alt` (plain text: which two segments, the question).

    Viser inserts the HTML as `innerHTML`, where `<script>` never runs but inline event handlers
    do: `onloadedmetadata` sets the playback rate. A new `nonce` makes new HTML, so the browser
    builds a new element and the clip restarts (replay). A GIF (the renderer's fallback when
    ffmpeg cannot write H.264) shows as an image, at its own speed.
    """
    video = f'disablepictureinpicture onloadedmetadata="this.playbackRate={speed:g}"'
    media, is_video = _media(clip, "rune-clip", alt, video)
    speed_note = f"playing at {speed:g}x" if is_video else ""
    note_style = f"text-align:center;color:{NOTE_COLOUR};font-size:0.85em;margin-top:2px"
    return (
        f'<div class="rune-pair" data-query-id="{query_id}" data-nonce="{nonce}">{media}'
        f'<div style="{note_style}">{speed_note}</div></div>'
    )


def eval_clip_html(clip: EvalClip) -> str:
    """The latest evaluation episode as a looping, muted `<video>` (or GIF) with a caption."""
    alt = f"The robot's latest evaluation episode, at environment step {clip.env_step:,}: it {clip.outcome}."
    media, _ = _media(clip.clip, "rune-eval", alt)
    note = f"evaluation at step {clip.env_step:,}: {clip.outcome} (shown at {EVAL_STRIDE}x)"
    note_style = f"color:{NOTE_COLOUR};font-size:0.85em;margin-top:2px"
    caption = f'<div style="{note_style}">{html.escape(note)}</div>'
    return f'<div data-segment-id="{clip.segment_id}">{media}{caption}</div>'


def notice_html(text: str, query_id: int | None = None) -> str:
    """The clip area with a message instead of a clip (rendering, nothing to label, ...), which a
    screen reader takes as the page's status."""
    data = "" if query_id is None else f' data-query-id="{query_id}"'
    return (
        f'<div class="rune-notice" role="status"{data} style="aspect-ratio:2/1;display:flex;'
        "align-items:center;justify-content:center;text-align:center;padding:0 2em;border-radius:6px;"
        f'background:#f1f3f5;color:#495057;font-size:1.05em">{html.escape(text)}</div>'
    )
