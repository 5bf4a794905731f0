"""Shared test setup: off-screen rendering through EGL, small torch thread pools, the longest test
files first, and the browser tests' screenshots."""

import collections
import dataclasses
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# Two pytest workers share two cores: one torch thread each, in the tests' processes and in the
# processes they start. Two threads a worker oversubscribe the cores, and torch's idle threads
# spin on the CPU the other worker needs.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest
import torch

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]

DURATIONS = ROOT / "tests" / "durations.json"
"""Each test file's seconds (setup, call and teardown of its tests) in the last run given
`--record-durations` that ran it (a run of some files leaves the others' as they were). The files
are collected longest first, so that the workers, which take whole files in collection order, are
not left waiting on one long file at the end; a file not listed goes last."""


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--record-durations", action="store_true", help=f"write each test file's seconds to {DURATIONS.name}"
    )


def _recorded() -> dict[str, float]:
    return json.loads(DURATIONS.read_text()) if DURATIONS.exists() else {}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    seconds = _recorded()
    # A stable sort: each file's tests stay together, and in their order.
    items.sort(key=lambda item: -seconds.get(_file_of(item.nodeid), 0.0))


_file_seconds: collections.Counter[str] = collections.Counter()


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    _file_seconds[_file_of(report.nodeid)] += report.duration


def pytest_sessionfinish(session: pytest.Session) -> None:
    worker = hasattr(session.config, "workerinput")  # under xdist the controller has every report
    if session.config.getoption("record_durations") and not worker and _file_seconds:
        seconds = _recorded()
        seconds.update({name: round(s, 1) for name, s in _file_seconds.items()})
        ranked = dict(sorted(seconds.items(), key=lambda item: -item[1]))
        DURATIONS.write_text(json.dumps(ranked, indent=1) + "\n")


def _file_of(nodeid: str) -> str:
    return nodeid.split("::")[0]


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


@dataclasses.dataclass(frozen=True)
class Ran:
    """What a `rune` command run in the test's process left: its exit status and what it printed."""

    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def rune_cli(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> Iterator[Callable[..., Ran]]:
    """`rune ARGS` in the test's own process: the console script's `main`, its error handling and
    exit status included, with the repository on the path (where `module:examples...` is found) and
    the torch thread count put back afterwards. A process of its own would spend 4-5 s of the
    test's time importing torch, MuJoCo and viser again; tests whose point is the process (a kill,
    a signal, two launches at once) start `python -m app` instead."""
    from app.cli import main

    monkeypatch.syspath_prepend(str(ROOT))
    threads = torch.get_num_threads()

    def run(*args: str) -> Ran:
        capsys.readouterr()
        try:
            main(list(args))
            code = 0
        except SystemExit as end:
            code = end.code if isinstance(end.code, int) else int(end.code is not None)
        printed = capsys.readouterr()
        return Ran(code, printed.out, printed.err)

    yield run
    torch.set_num_threads(threads)
