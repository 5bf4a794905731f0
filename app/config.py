"""Configuration of `rune serve`: the labelling web app and the trainer it runs."""

from __future__ import annotations

import dataclasses
from typing import Annotated

import tyro

from rune.config import TeacherConfig, TrainConfig

SITTING_RUN = TrainConfig(
    feedback=500,
    teacher=TeacherConfig("human"),
    steps=30_000,
    unsup_steps=4000,
    session_interval=2500,
    eval_every=2500,
    checkpoint_every=2500,
)
"""`rune serve`'s default run: one person can label it in a sitting on a laptop's CPU (ten sessions
of 50 pairs, a couple of minutes of training apart) and see the success rate rise."""


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    """Serve the labelling app: people label clips in the browser while RUNE trains on their labels."""

    host: str = "127.0.0.1"
    """Address to listen on; keep 127.0.0.1 unless others on your network should reach it (anyone
    who can reach it may then open the page; labelling still needs the printed token)."""
    port: int = 8080
    """Port to listen on (0 picks a free one)."""
    train: Annotated[TrainConfig, tyro.conf.arg(name="", prefix_name=False)] = dataclasses.field(
        default_factory=lambda: SITTING_RUN
    )
    """The run the app trains (default: door-close-v3, RUNE, 500 labels over 30k steps, people as
    the teacher; `--steps 500000 --unsup-steps 9000 --session-interval 10000` is the paper's length)."""
    lease_seconds: float = 300.0
    """A shown pair returns to the queue this long after the tab's last click or key press."""
    prerender: int = 3
    """Upcoming pairs kept rendered ahead of the labellers."""
    clip_width: int = 320
    """Width of one segment in the clip, in pixels (the pair is twice as wide)."""
    clip_height: int = 320
    """Height of the clip, in pixels."""
    open_browser: bool = False
    """Open the app in the default browser once it is listening."""
