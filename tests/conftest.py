"""Shared test setup: off-screen rendering through EGL, small torch thread pools, and the browser
tests' screenshots."""

import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import pytest
import torch

torch.set_num_threads(2)

SCREENSHOTS_ENV = "RUNE_SCREENSHOTS"
"""A folder to copy the browser tests' screenshots into, as small PNGs (the repository keeps its
set in docs/screenshots: `RUNE_SCREENSHOTS=docs/screenshots` regenerates it); unset, they stay in
pytest's temporary folder only."""

PALETTE_COLOURS = 64
"""Colours of a copied screenshot: the page's flat widgets need few, and the PNG gets 3-5x smaller."""


class Screenshots:
    """Where the browser tests keep what the page looked like in each state they check."""

    def __init__(self, folder: Path, copy_to: Path | None) -> None:
        self.folder, self.copy_to = folder, copy_to

    def take(self, page: Any, name: str) -> Path:
        """Save the page as `name`.png in the test run's folder, and a small copy in `copy_to`."""
        path = self.folder / f"{name}.png"
        page.screenshot(path=str(path))
        if self.copy_to is not None:
            from PIL import Image

            self.copy_to.mkdir(parents=True, exist_ok=True)
            with Image.open(path) as image:
                small = image.convert("RGB").quantize(PALETTE_COLOURS)
                small.save(self.copy_to / path.name, optimize=True)
        return path


@pytest.fixture(scope="session")
def screenshots(tmp_path_factory: pytest.TempPathFactory) -> Screenshots:
    """The session's screenshot folder under pytest's temporary folder (and the copy, if asked)."""
    copy_to = os.environ.get(SCREENSHOTS_ENV)
    return Screenshots(tmp_path_factory.mktemp("screenshots"), Path(copy_to) if copy_to else None)


@pytest.fixture
def trainers(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every SAC trainer `run_training` builds in the test, kept (in order) to look into afterwards."""
    from rune.train import TRAINERS, Trainer

    kept: list[Trainer] = []

    def keep(*args: Any) -> Trainer:
        kept.append(Trainer(*args))
        return kept[-1]

    monkeypatch.setitem(TRAINERS, "sac", keep)
    return kept
