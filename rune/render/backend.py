"""Which OpenGL backend MuJoCo renders off-screen with, and a one-line error when none works.

MuJoCo fixes its GL backend when `mujoco` is first imported (from `MUJOCO_GL`), so the choice must
come before anything imports it, MetaWorld included.
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
from collections.abc import Iterator
from types import ModuleType
from typing import Any

from rune.envs import default_gl_backend

INSTALL_HINTS: dict[str, str] = {
    "egl": "apt-get install -y libegl1 libgl1-mesa-dri",
    "osmesa": "apt-get install -y libosmesa6",
}
"""Off-screen backends rune renders with, and the Debian packages each one needs."""


class RenderError(RuntimeError):
    """Rendering cannot run here; the one-line message says what to install or change."""


def active_backend() -> str | None:
    """The GL backend mujoco was imported with (`egl`, `osmesa`, `glfw`, ...), or None before."""
    gl_context = sys.modules.get("mujoco.gl_context")
    if gl_context is None:
        return None
    context_class = getattr(gl_context, "GLContext", None)
    return "disabled" if context_class is None else str(context_class.__module__).rsplit(".", 1)[-1]


def select_backend(backend: str | None = None) -> str:
    """Choose the GL backend before mujoco's first import (None: `MUJOCO_GL`, else EGL); return it."""
    if backend is not None and backend not in INSTALL_HINTS:
        raise RenderError(f"unknown GL backend {backend!r}: choose one of {', '.join(INSTALL_HINTS)}")
    # Mesa's software rasteriser (llvmpipe) then rasterises in the rendering thread itself: its
    # helper threads only add hand-offs, and cost throughput when several threads render.
    os.environ.setdefault("LP_NUM_THREADS", "0")
    active = active_backend()
    if active is not None:
        if backend is not None and backend != active:
            raise RenderError(
                f"mujoco was already imported with the {active} GL backend, so {backend} cannot be used"
                f" in this process: set MUJOCO_GL={backend} before Python starts"
            )
        return active
    if backend is None:
        default_gl_backend()
    else:
        os.environ["MUJOCO_GL"] = backend
        os.environ["PYOPENGL_PLATFORM"] = backend
    return os.environ["MUJOCO_GL"]


def import_mujoco(backend: str | None = None) -> ModuleType:
    """`import mujoco` with the chosen backend, failing as a RenderError if its GL libraries are missing."""
    chosen = select_backend(backend)
    try:
        import mujoco
    except (ImportError, OSError, RuntimeError, AttributeError) as error:
        raise RenderError(no_gl_message(chosen, error)) from None
    return mujoco


def open_renderer(mujoco: ModuleType, model: Any, width: int, height: int) -> Any:
    """A `mujoco.Renderer` for `model`, or a RenderError that says what to install."""
    failure: str | None = None
    # A Renderer (and its GL context) whose constructor failed complains from `__del__` once
    # collected; the RenderError below already says what went wrong.
    with _unraisable_ignored():
        try:
            return mujoco.Renderer(model, height=height, width=width)
        except Exception as error:  # EGL and OSMesa fail with ImportError, RuntimeError or GLError
            failure = _first_line(error)
        gc.collect()
    raise RenderError(no_gl_message(active_backend() or "unknown", failure))


def no_gl_message(backend: str, error: BaseException | str | None) -> str:
    """One line: which backend failed, why, and what to install or set instead."""
    detail = error if isinstance(error, str) else _first_line(error)
    if backend not in INSTALL_HINTS:
        return (
            f"cannot render off-screen with the {backend} GL backend ({detail}): mujoco was imported"
            " before MUJOCO_GL was set; set MUJOCO_GL=egl (or osmesa) before Python starts"
        )
    other = next(name for name in INSTALL_HINTS if name != backend)
    return (
        f"cannot open an off-screen {backend} GL context ({detail}); on Debian install it with"
        f" `{INSTALL_HINTS[backend]}`, or use MUJOCO_GL={other} (`{INSTALL_HINTS[other]}`)"
    )


def _first_line(error: BaseException | None) -> str:
    if error is None:
        return "unknown error"
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


@contextlib.contextmanager
def _unraisable_ignored() -> Iterator[None]:
    previous = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        yield
    finally:
        sys.unraisablehook = previous
