"""Configuration of `rune serve`: the labelling web app and the trainer it runs."""

from __future__ import annotations

import dataclasses
from typing import Annotated

import tyro

from rune.config import TeacherConfig, TrainConfig

SITTING_RUN = TrainConfig(
    schedule="continuous",
    feedback=200,
    teacher=TeacherConfig("human"),
    steps=30_000,
    unsup_steps=4000,
    eval_every=2500,
    checkpoint_every=2500,
    threads=1,
    threads_when_spent=2,
    show_eval=True,
    learner="crossq",
)
"""`rune serve`'s default run, sized for one person in one sitting on a laptop's two cores: pairs
from the end of the 1k random seed steps, kept ready ahead of the person, 200 labels paced over
the first 35% of 30k steps, the reward model retrained every 10 labels, CrossQ as the learner
(`--learner crossq`: the default-run study, experiments/default-run/); the trainer on one core
and the clips on the other while labels are asked, the trainer on both once the budget is spent;
each evaluation's first episode kept for the page to show."""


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
    """The run the app trains (default: door-close-v3, RUNE, 200 labels over 30k steps on the
    continuous schedule, people as the teacher, CrossQ as the learner; `--schedule sessions
    --feedback 1000 --steps 500000 --unsup-steps 9000 --learner paper` is the paper's run)."""
    lease_seconds: float = 300.0
    """A shown pair returns to the queue this long after the tab's last click or key press."""
    prerender: int = 3
    """Upcoming pairs kept rendered ahead of the labellers."""
    render_threads: int = 1
    """Threads rendering clips (each takes a core while it renders; the trainer has `--threads`)."""
    clip_width: int = 320
    """Width of one segment in the clip, in pixels (the pair is twice as wide)."""
    clip_height: int = 320
    """Height of the clip, in pixels."""
    open_browser: bool = False
    """Open the app in the default browser once it is listening."""
    debug: bool = False
    """Print the tracebacks behind the trainer's and the clip renderer's one-line errors."""
