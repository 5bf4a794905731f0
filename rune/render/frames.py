"""Upright off-screen frames of any task's MuJoCo scene, live or re-rendered from stored physics states."""

from __future__ import annotations

import atexit
import dataclasses
import queue
import threading
import weakref
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, Protocol

import numpy as np

from rune.families import check_task, open_task
from rune.render.backend import import_mujoco, open_renderer, select_backend
from rune.render.views import UPSIDE_DOWN_CAMERAS, task_view
from rune.tasks import Task
from rune.types import Segment, TaskState

FAST_OFF_FLAGS = ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX")
"""Scene effects the fast path turns off: on a software rasteriser they cost most of a frame."""

_ENV_LOCK = threading.Lock()
"""MetaWorld draws its goal variations from NumPy's global generator: build one env at a time."""


class _Closable(Protocol):
    def close(self) -> None: ...


_open: weakref.WeakSet[_Closable] = weakref.WeakSet()


class FrameRenderer:
    """Frames of one MuJoCo model from one camera, through one reused off-screen renderer.

    Not thread-safe: create and use it in one thread (its GL context is current there).
    """

    def __init__(
        self,
        model: Any,
        width: int,
        height: int,
        camera: str,
        *,
        quality: bool = False,
        backend: str | None = None,
    ) -> None:
        """Render `width` x `height` from `camera`; `quality` keeps shadows, reflections, skybox, MSAA."""
        if width < 1 or height < 1:
            raise ValueError(f"frame size must be positive, got {width}x{height}")
        mujoco = import_mujoco(backend)
        self.width, self.height, self.camera = width, height, camera
        self._camera = _camera(mujoco, model, camera)
        self._rotate = camera in UPSIDE_DOWN_CAMERAS
        self._off_flags = () if quality else tuple(getattr(mujoco.mjtRndFlag, f) for f in FAST_OFF_FLAGS)
        _prepare_model(model, width, height, quality)
        self._renderer = open_renderer(mujoco, model, width, height)
        self._scratch = np.empty((height, width, 3), np.uint8)
        _track(self)

    def render(self, data: Any, out: np.ndarray | None = None) -> np.ndarray:
        """The frame of `data`'s current state, (height, width, 3) uint8, written to `out` if given."""
        renderer = self._renderer
        renderer.update_scene(data, self._camera)
        for flag in self._off_flags:
            renderer.scene.flags[flag] = 0
        renderer.render(out=self._scratch)
        if out is None:
            out = np.empty_like(self._scratch)
        out[...] = self._scratch[::-1, ::-1] if self._rotate else self._scratch
        return out

    def close(self) -> None:
        """Free the GL context; safe to call twice."""
        self._renderer.close()
        _open.discard(self)

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SegmentRenderer:
    """Re-renders stored segments of one task, frames spread over `threads` render threads.

    Each thread owns one environment of the task and one off-screen renderer, both reused for every frame (a
    GL context belongs to the thread that made it), so this object may be called from any thread.
    Any segment of the task renders, whatever episode or goal variation it came from: each frame
    restores the segment's task state and physics. Use it as a context manager.
    """

    def __init__(
        self,
        task: str,
        width: int = 224,
        height: int = 224,
        camera: str | None = None,
        seed: int = 0,
        *,
        quality: bool = False,
        backend: str | None = None,
        threads: int = 2,
    ) -> None:
        """Open the renderer; `camera` None takes the task's camera (`rune.render.views.task_view`).

        The first thread is ready on return; the others open one after another in the
        background and join in as they are ready.
        """
        if threads < 1:
            raise ValueError(f"threads must be at least 1, got {threads}")
        select_backend(backend)  # before any environment imports mujoco
        self.task, self.width, self.height = check_task(task), width, height
        self.camera = camera or task_view(task).camera
        self._seed, self._quality = seed, quality
        self._jobs: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self._closed = False
        self._lanes: list[_Lane] = []
        for _ in range(threads):
            self._lanes.append(_Lane(self._open_lane, self._jobs, self._lanes[-1] if self._lanes else None))
        first = self._lanes[0]
        first.ready.wait()
        if first.error is not None:
            self.close()
            raise first.error
        _track(self)

    def wait_ready(self) -> int:
        """Block until every render thread has opened or failed; returns how many serve frames."""
        for lane in self._lanes:
            lane.ready.wait()
        return sum(lane.error is None for lane in self._lanes)

    def submit(
        self, task_state: TaskState, physics: np.ndarray, out: np.ndarray | None = None
    ) -> Future[np.ndarray]:
        """Queue the frame of one stored step; the future's result is the frame (`out` if given)."""
        if self._closed:
            raise RuntimeError("this SegmentRenderer is closed")
        future: Future[np.ndarray] = Future()
        self._jobs.put(_Job(task_state, np.asarray(physics, np.float64), out, future))
        return future

    def render_state(
        self, task_state: TaskState, physics: np.ndarray, out: np.ndarray | None = None
    ) -> np.ndarray:
        """The frame of one stored step, (height, width, 3) uint8, written to `out` if given."""
        return self.submit(task_state, physics, out).result()

    def render_segment(self, segment: Segment) -> np.ndarray:
        """All of a segment's frames, (H, height, width, 3) uint8."""
        frames = np.empty((segment.length, self.height, self.width, 3), np.uint8)
        pending = [
            self.submit(segment.task_state, p, out=f) for f, p in zip(frames, segment.physics, strict=True)
        ]
        wait_all(pending)
        return frames

    def close(self) -> None:
        """Stop the render threads; each frees its renderer and env. Safe to call twice."""
        if not self._closed:
            self._closed = True
            for _ in self._lanes:
                self._jobs.put(None)
        for lane in self._lanes:
            lane.join()
        _open.discard(self)

    def __enter__(self) -> SegmentRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _open_lane(self) -> tuple[Task, FrameRenderer]:
        with _ENV_LOCK:
            env = open_task(self.task, self._seed)
        try:
            return env, FrameRenderer(env.model, self.width, self.height, self.camera, quality=self._quality)
        except BaseException:
            env.close()
            raise


def wait_all(futures: list[Future[np.ndarray]]) -> None:
    """Wait for every future; on the first failure cancel the rest and raise it."""
    try:
        for future in futures:
            future.result()
    except BaseException:
        for future in futures:
            future.cancel()
        raise


@dataclasses.dataclass(frozen=True)
class _Job:
    """One frame to render: a stored step, where to write it, and who waits for it."""

    task_state: TaskState
    physics: np.ndarray
    out: np.ndarray | None
    future: Future[np.ndarray]

    def run(self, env: Task, frames: FrameRenderer) -> None:
        if not self.future.set_running_or_notify_cancel():
            return
        try:
            env.restore(self.task_state, self.physics)
            self.future.set_result(frames.render(env.data, self.out))
        except Exception as error:  # the caller's thread raises it
            self.future.set_exception(error)


class _Lane:
    """A render thread: opens its env and renderer after the previous lane, then serves jobs."""

    def __init__(
        self,
        open_lane: Callable[[], tuple[Task, FrameRenderer]],
        jobs: queue.SimpleQueue[_Job | None],
        previous: _Lane | None,
    ) -> None:
        self.ready = threading.Event()
        self.error: BaseException | None = None
        # A daemon, so that a renderer nobody closed cannot keep the interpreter from exiting.
        self._thread = threading.Thread(
            target=self._run, args=(open_lane, jobs, previous), name="rune-render", daemon=True
        )
        self._thread.start()

    def join(self) -> None:
        if self._thread is not threading.current_thread():
            self._thread.join()

    def _run(
        self,
        open_lane: Callable[[], tuple[Task, FrameRenderer]],
        jobs: queue.SimpleQueue[_Job | None],
        previous: _Lane | None,
    ) -> None:
        if previous is not None:
            previous.ready.wait()
        try:
            if previous is not None and previous.error is not None:
                raise RuntimeError("an earlier render thread failed to open")
            env, frames = open_lane()
        except BaseException as error:
            self.error = error
            self.ready.set()
            return
        self.ready.set()
        try:
            while (job := jobs.get()) is not None:
                job.run(env, frames)
        finally:
            frames.close()
            env.close()


FREE_CAMERA = "free"
"""MuJoCo's default free camera, looking at the whole model from its centre (`mjv_defaultFreeCamera`)."""

DEFAULT_CAMERA = "default"
"""The model's first camera, or the free camera where the model has none."""


def _camera(mujoco: Any, model: Any, camera: str) -> Any:
    """The camera `update_scene` takes: a named camera's id, or a free `MjvCamera`."""
    if camera == DEFAULT_CAMERA:
        if model.ncam:
            return 0
        camera = FREE_CAMERA
    if camera == FREE_CAMERA:
        free = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(model, free)
        return free
    camera_id = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera))
    if camera_id < 0:
        names = ", ".join([model.camera(i).name for i in range(model.ncam)] + [FREE_CAMERA])
        raise ValueError(f"no camera {camera!r} in this model; it has {names}")
    return camera_id


def _prepare_model(model: Any, width: int, height: int, quality: bool) -> None:
    """Size the off-screen buffer for the frames; without `quality`, no multisampling."""
    visual = model.vis
    visual.global_.offwidth = max(visual.global_.offwidth, width)
    visual.global_.offheight = max(visual.global_.offheight, height)
    if not quality:
        visual.quality.offsamples = 0


def _track(closable: _Closable) -> None:
    """Close renderers left open at exit, before EGL's own exit handler terminates the display."""
    if not _open:
        # atexit runs handlers last-in first-out, and mujoco registers eglTerminate when it makes
        # its first context: registering again keeps this handler ahead of it.
        atexit.unregister(_close_open)
        atexit.register(_close_open)
    _open.add(closable)


def _close_open() -> None:
    # Segment renderers first: their threads close their own frame renderers.
    for closable in sorted(_open, key=lambda c: isinstance(c, FrameRenderer)):
        closable.close()
