"""Configuration of `rune serve`: the labelling web app and the trainer it runs."""

from __future__ import annotations

import dataclasses
from typing import Annotated

import tyro

from rune.config import TrainConfig


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    """Serve the labelling app: people label clips in the browser while RUNE trains on their labels."""

    host: str = "127.0.0.1"
    """Address to listen on; keep 127.0.0.1 unless others on your network should reach it."""
    port: int = 8080
    """Port to listen on (0 picks a free one)."""
    train: Annotated[TrainConfig, tyro.conf.arg(name="", prefix_name=False)] = dataclasses.field(
        default_factory=lambda: TrainConfig(feedback=500, teacher="human")
    )
    """The run the app trains (default: door-close-v3, RUNE, 500 labels, people as the teacher)."""
    lease_seconds: float = 300.0
    """A shown pair returns to the queue if not answered within this time."""
    prerender: int = 3
    """Upcoming pairs kept rendered ahead of the labellers."""
    clip_width: int = 320
    """Width of one segment in the clip, in pixels (the pair is twice as wide)."""
    clip_height: int = 320
    """Height of the clip, in pixels."""
    open_browser: bool = False
    """Open the app in the default browser once it is listening."""
