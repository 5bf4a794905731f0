"""Soak: an operator and five labellers in Chromium for minutes while a raw client attacks the server.

    .venv/bin/python bench/soak.py [--minutes 4] [--labellers 5] [--seed 0]

The app runs in a process of its own (as `rune serve` does, without a trainer: the run's pairs are
in its store, clips rendered for real at 64x64), so its memory is measured alone. One operator tab
and `--labellers` labeller tabs, each in its own Chromium context, act at random, each at most once
a second (one to four seconds apart): a choice by button or hotkey, now and then "Undo last
label", and for the operator now and then Pause and Continue in the Run tab. Meanwhile a raw
websocket client with the labeller token (in a process of its own) runs, in turn and for as long as
the soak lasts:

- flood: 20,000 small `GuiFormDirtyMessage`s, reconnecting whenever the server cuts it off;
- big: five messages of 20 MB, each on a fresh connection;
- churn: 1,500 connects and disconnects, every other one with the handshake that builds a tab;
- malformed: random bytes, text frames, truncated msgpack, msgpack that is not a map, unknown
  types and wrong fields, 400 frames, reconnecting when cut off.

Before the first phase the raw client churns 1,500 connections once as a warm-up, reported apart:
the first tabs that come and go leave the server about 11 MB larger, once, and every later 1,500
next to nothing, while the Python objects a connection leaves behind come to a few hundred bytes
(`tests/test_websocket.py` counts them with tracemalloc): the allocators' pools reaching their
working size, not what connections keep. After each phase a new operator page is opened and timed
until its Run tab shows "Pause training" (target: 3 s), and the server's resident memory is read
(target: within 50 MB of where it was before the warm-up; and 1,500 churns add at most 10 MB). At
the end every tab must still label, every label a tab saw accepted must be in the store with its
choice and name, the store must hold no other, no pair may have been answered by two tabs, and the
server must have dropped nothing a browser tab sent (its log names the address of every tab it
drops from). A short version runs in the test suite (`tests/test_soak.py`).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import itertools
import json
import logging
import multiprocessing
import os
import re
import tempfile
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

# Light imports only up to here: the attacker's process imports this module too.

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--no-first-run",
]  # fmt: skip
VIEWPORT = {"width": 1280, "height": 800}
NAME_INPUT = "xpath=//label[text()='Your name']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"
TASK, LENGTH = "door-close-v3", 10
CHOICES = {"left": ("Left is better", "1"), "right": ("Right is better", "2"),
           "equal": ("Equally good", "3"), "skip": ("Can't tell", "4")}  # fmt: skip
SHOWN = """(() => {
  const pair = document.querySelector('.rune-pair[data-query-id]');
  if (!pair || !pair.querySelector('video, img')) return null;
  const left = [...document.querySelectorAll('button')].find(b => b.textContent.trim() === 'Left is better');
  return left && !left.disabled ? Number(pair.dataset.queryId) : null;
})()"""
"""The query whose clip is on screen with the buttons enabled, or null."""
SHOWN_ID = "(document.querySelector('[data-query-id]') || {dataset: {}}).dataset.queryId"
PHASES = ("flood", "big", "churn", "malformed")


@dataclasses.dataclass(frozen=True)
class SoakConfig:
    """How long, how many tabs, and how hard the raw client attacks."""

    seconds: float = 240.0
    """How long the tabs label (the attack phases repeat until then; the last one ends after)."""
    labellers: int = 5
    """Labeller tabs beside the operator's."""
    flood: int = 20_000
    """Small messages of one flood phase."""
    big: int = 5
    """Oversized messages of one big phase."""
    big_bytes: int = 20 * 2**20
    """The size of each."""
    churn: int = 1_500
    """Connects and disconnects of one churn phase."""
    malformed: int = 400
    """Malformed frames of one malformed phase."""
    warmup: int = 1_500
    """Connects and disconnects before the first measurement (see the module docstring)."""
    pairs: int = 780
    """Pending pairs in the store (enough that the tabs never run out)."""
    seed: int = 0
    """Seeds the tabs' choices and timing and the rollout."""
    page_seconds: float = 3.0
    """Target: a new operator page usable within this after each phase."""
    page_over_baseline: float | None = None
    """Target, if set: a new operator page after each phase within this many times the first one
    (measured before the first phase, in the same run), so that cores shared with other work slow
    both alike."""
    memory_mb: float = 50.0
    """Target: the server's memory within this of where it was before the first phase."""
    phase_timeout: float = 300.0
    """An attack phase that takes longer stops the soak (the server could not keep up)."""
    churn_mb: float = 10.0
    """Target: what one churn phase (up to 1,500 connections) may add to the server's memory."""


@dataclasses.dataclass(frozen=True)
class Phase:
    """One attack phase and what was measured after it."""

    name: str
    detail: str
    """What the raw client did."""
    seconds: float
    """How long it took."""
    page_seconds: float
    """A new operator page: from opening to usable."""
    rss_mb: float
    """The server's resident memory afterwards."""
    grown_mb: float
    """How much this phase added to it."""
    threads: int
    """The server's threads afterwards."""


@dataclasses.dataclass
class SoakResult:
    """Everything the soak measured; `problems` holds it against the targets."""

    config: SoakConfig
    first_rss_mb: float = 0.0
    """The server's memory with every tab open, before the warm-up: where it started."""
    start_rss_mb: float = 0.0
    """The server's memory after the warm-up."""
    warmup_mb: float = 0.0
    """What the warm-up added."""
    threads: int = 0
    """The server's threads after the warm-up."""
    end_rss_mb: float = 0.0
    baseline_page_seconds: float = 0.0
    phases: list[Phase] = dataclasses.field(default_factory=list)
    answered: int = 0
    """Labels the tabs saw accepted (undone ones not counted)."""
    undone: int = 0
    stored: int = 0
    lost: list[int] = dataclasses.field(default_factory=list)
    """Queries a tab saw answered that the store lacks (or holds with another choice or name)."""
    extra: list[int] = dataclasses.field(default_factory=list)
    """Queries the store holds a label for that no tab saw accepted."""
    twice: list[int] = dataclasses.field(default_factory=list)
    """Queries two tabs answered."""
    stalls: list[str] = dataclasses.field(default_factory=list)
    """Tabs that did not do what they were asked in time, and when."""
    unusable: list[str] = dataclasses.field(default_factory=list)
    """Tabs that could not label at the end."""
    browser_drops: list[str] = dataclasses.field(default_factory=list)
    """Log lines of the server dropping something a browser tab sent."""
    unfinished: str | None = None
    """The attack phase that did not end within `phase_timeout`, if one did not."""
    tracebacks: int = 0
    """Tracebacks in what the server printed."""

    def problems(self) -> list[str]:
        """Every target missed, in one line each."""
        config, found = self.config, []
        for phase in self.phases:
            if phase.page_seconds > config.page_seconds:
                found.append(f"after {phase.name}: a new operator page took {phase.page_seconds:.1f} s")
            ratio = phase.page_seconds / max(self.baseline_page_seconds, 1e-9)
            if config.page_over_baseline is not None and ratio > config.page_over_baseline:
                found.append(
                    f"after {phase.name}: a new operator page took {phase.page_seconds:.1f} s,"
                    f" {ratio:.1f} times the first one ({self.baseline_page_seconds:.1f} s)"
                )
            if phase.rss_mb - self.first_rss_mb > config.memory_mb:
                found.append(f"after {phase.name}: server memory {phase.rss_mb - self.first_rss_mb:+.0f} MB")
            if phase.name == "churn" and phase.grown_mb > config.churn_mb:
                found.append(f"churn added {phase.grown_mb:.1f} MB for {config.churn} connections")
        for what, values in (("lost", self.lost), ("not seen", self.extra), ("answered twice", self.twice)):
            if values:
                found.append(f"labels {what}: {values[:10]}")
        found += [f"stalled: {s}" for s in self.stalls] + [f"unusable at the end: {t}" for t in self.unusable]
        found += [f"dropped from a browser tab: {line}" for line in self.browser_drops[:5]]
        if self.tracebacks:
            found.append(f"the server printed {self.tracebacks} tracebacks")
        if self.unfinished is not None:
            found.append(f"the {self.unfinished} phase did not end in {config.phase_timeout:.0f} s")
        elif not self.phases:
            found.append("no attack phase completed")
        return found


# The server, in its own process.


def _serve(serve: Any, log_file: str, conn: Connection) -> None:
    """Start the app for `serve` (no trainer), send its addresses, and stop when told."""
    from rune.render import select_backend

    select_backend()
    with open(log_file, "a") as log:  # everything the server prints, tracebacks included, goes there
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    from app.server import App

    app = App(serve, launcher=None)
    app.start()
    try:
        conn.send((app.url, app.operator_url, app.tokens.labeller))
        conn.recv()
    finally:
        app.stop()


def make_run(run_dir: Path, pairs: int, seed: int) -> Any:
    """A human-labelled run whose store holds `pairs` pending pairs of a real MetaWorld rollout."""
    import numpy as np

    from rune.config import TeacherConfig, TrainConfig
    from rune.envs import MetaWorldEnv
    from rune.rundir import new_run_record
    from rune.store import NewQuery, Store
    from rune.types import Segment

    segments_needed = next(n for n in itertools.count(2) if n * (n - 1) // 2 >= pairs)
    rng, rows = np.random.default_rng(seed), []
    with MetaWorldEnv(TASK, seed=seed) as env:
        obs = env.reset()
        for _ in range(segments_needed * LENGTH):
            physics, action = env.physics_state(), rng.uniform(-1, 1, env.act_dim).astype(np.float32)
            step = env.step(action)
            rows.append((obs, action, step.reward, physics))
            obs = step.obs
        assert env.task_state is not None
        task_state = env.task_state
    config = TrainConfig(
        task=TASK, teacher=TeacherConfig("human"), feedback=100_000, segment_length=LENGTH, run_dir=run_dir
    )
    with Store.open(run_dir) as store:
        store.create_run(run_dir.name, new_run_record(config))
        store.set_run_status(run_dir.name, "running")
        ids = []
        for start in range(0, len(rows), LENGTH):
            o, a, r, p = (np.stack(column) for column in zip(*rows[start : start + LENGTH], strict=True))
            ids.append(
                store.add_segment(run_dir.name, Segment(o, a, r.astype(np.float32), p, task_state, 0, start))
            )
        chosen = list(itertools.islice(itertools.combinations(ids, 2), pairs))
        store.add_queries(
            run_dir.name, 0, [NewQuery(a, b, float(pairs - i)) for i, (a, b) in enumerate(chosen)]
        )
    return config


# The raw client, in its own process.

CAMERA = {
    "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 3.0],
    "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 600, "image_width": 800,
    "look_at": [0.0, 0.0, 0.0], "up_direction": [0.0, 0.0, 1.0],
}  # fmt: skip


def _attack(port: int, token: str, config: SoakConfig, conn: Connection) -> None:
    """Run the phase each message names, and answer with what it did and the local ports it used."""
    while (name := conn.recv()) is not None:
        ports: list[int] = []
        started = time.monotonic()
        detail = ATTACKS[name](port, token, config, ports)
        conn.send((detail, time.monotonic() - started, ports))


def _connect(port: int, token: str, ports: list[int], handshake: bool = True) -> Any:
    import msgspec
    import viser
    from websockets.sync.client import connect

    client = connect(
        f"ws://127.0.0.1:{port}/?token={token}", origin=f"http://127.0.0.1:{port}",
        subprotocols=[f"viser-v{viser.__version__}"], open_timeout=30, close_timeout=5,  # type: ignore[list-item]
    )  # fmt: skip
    ports.append(client.socket.getsockname()[1])
    if handshake:
        client.send(msgspec.msgpack.encode(CAMERA))
    return client


def _send_all(
    port: int, token: str, frames: Callable[[int], bytes | str], count: int, ports: list[int]
) -> str:
    """Send `frames(i)` for i < count, reconnecting whenever the server cuts the connection."""
    import websockets.exceptions

    sent = cut = 0
    while sent < count:
        try:
            with _connect(port, token, ports) as client:
                while sent < count:
                    client.send(frames(sent))
                    sent += 1
        except (websockets.exceptions.ConnectionClosed, OSError):
            cut += 1
    return f"{sent} sent, cut off {cut} times"


def _flood(port: int, token: str, config: SoakConfig, ports: list[int]) -> str:
    import msgspec

    encode = msgspec.msgpack.encode
    return _send_all(
        port,
        token,
        lambda i: encode({"type": "GuiFormDirtyMessage", "uuid": f"flood-{i}"}),
        config.flood,
        ports,
    )


def _big(port: int, token: str, config: SoakConfig, ports: list[int]) -> str:
    import msgspec
    import websockets.exceptions

    payload = msgspec.msgpack.encode({"type": "GuiFormDirtyMessage", "uuid": "x" * config.big_bytes})
    codes: list[int | str] = []
    for _ in range(config.big):
        try:
            with _connect(port, token, ports) as client:
                client.send(payload)
                deadline = time.monotonic() + 10
                while time.monotonic() < deadline:  # what the server sends the tab, until it closes
                    client.recv(timeout=max(deadline - time.monotonic(), 0.01))
                codes.append("kept open")
        except websockets.exceptions.ConnectionClosed as closed:
            codes.append(closed.rcvd.code if closed.rcvd else 1006)
        except TimeoutError:
            codes.append("kept open")
        except OSError:
            codes.append("reset")
    return f"{config.big} x {config.big_bytes / 2**20:.0f} MB, closed with {sorted(set(map(str, codes)))}"


def _churn(port: int, token: str, config: SoakConfig, ports: list[int]) -> str:
    for i in range(config.churn):
        with _connect(port, token, ports, handshake=i % 2 == 0):
            pass
    return f"{config.churn} connects and disconnects, half of them building a tab"


def _malformed(port: int, token: str, config: SoakConfig, ports: list[int]) -> str:
    import msgspec

    encode = msgspec.msgpack.encode
    kinds: list[Callable[[int], bytes | str]] = [
        lambda i: os.urandom(64),
        lambda i: f"a text frame {i}",
        lambda i: encode({"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0]})[:-3],
        lambda i: encode([i, 2, 3]),
        lambda i: encode({"no": "type"}),
        lambda i: encode({"type": "NoSuchMessage", "i": i}),
        lambda i: encode({"type": "ViewerCameraMessage", "wxyz": "north"}),
        lambda i: encode({"type": "GuiUpdateMessage", "uuid": i, "updates": []}),
    ]
    return _send_all(port, token, lambda i: kinds[i % len(kinds)](i), config.malformed, ports)


def _warmup(port: int, token: str, config: SoakConfig, ports: list[int]) -> str:
    return _churn(port, token, dataclasses.replace(config, churn=config.warmup), ports)


ATTACKS: dict[str, Callable[[int, str, SoakConfig, list[int]], str]] = {
    "warmup": _warmup, "flood": _flood, "big": _big, "churn": _churn, "malformed": _malformed,
}  # fmt: skip


# The tabs, in Chromium.


@dataclasses.dataclass
class Tab:
    """One browser tab and the labels it saw accepted."""

    page: Any
    name: str
    operator: bool
    answered: list[tuple[int, str]] = dataclasses.field(default_factory=list)
    next_at: float = 0.0
    undone: int = 0


def _open_tab(browser: Any, url: str, name: str) -> Any:
    page = browser.new_context(viewport=VIEWPORT).new_page()
    page.goto(url)
    page.get_by_role("button", name="Start labelling", exact=True).wait_for(timeout=60_000)
    page.locator(NAME_INPUT).fill(name)
    page.locator(NAME_INPUT).blur()
    page.wait_for_timeout(300)  # the typed name reaches the server before the click does
    page.get_by_role("button", name="Start labelling", exact=True).click()
    return page


def _open_run_tab(page: Any, timeout: float) -> None:
    """Click the Run tab until it shows "Pause training", closing what lies over it.

    viser's page notes that headless Chromium renders WebGL in software, in a notification over
    the side panel's tabs, a moment after it connects; a person would close it too.
    """
    deadline = time.monotonic() + timeout
    pause = page.get_by_role("button", name="Pause training", exact=True)
    while not pause.is_visible():
        if time.monotonic() > deadline:
            raise TimeoutError(f"the Run tab did not show its controls in {timeout:.0f} s")
        try:
            close = page.locator(".mantine-Notification-closeButton")
            if close.count():
                close.first.click(timeout=500)
            page.get_by_role("tab", name="Run").click(timeout=500)
        except Exception:  # not there yet, covered, or gone meanwhile: try again
            continue
        try:
            pause.wait_for(timeout=500)
        except Exception:
            continue


def _operator_page_seconds(browser: Any, url: str) -> float:
    """Open a new operator page; seconds until its Run tab shows "Pause training"."""
    started = time.monotonic()
    context = browser.new_context(viewport=VIEWPORT)
    try:
        page = context.new_page()
        page.goto(url)
        _open_run_tab(page, timeout=60.0)
        return time.monotonic() - started
    finally:
        context.close()


def _act(tab: Tab, rng: Any, result: SoakResult) -> None:
    """Whatever a person might do next in `tab` (nothing, if no pair is on screen)."""
    page = tab.page
    shown = page.evaluate(SHOWN)
    if shown is None:
        return
    page.wait_for_timeout(int(rng.uniform(200, 600)))  # people look before they choose
    roll = rng.random()
    if tab.operator and roll < 0.05:
        _open_run_tab(page, timeout=10.0)
        for button in ("Pause training", "Continue training"):
            page.get_by_role("button", name=button, exact=True).click(timeout=10_000)
        return
    if tab.answered and roll < 0.15:
        last = tab.answered[-1][0]
        page.keyboard.press("U")
        try:
            page.wait_for_function(f"{SHOWN_ID} === '{last}'", timeout=15_000)
        except Exception:  # not undone (the app refuses an undo it cannot do): the label stands
            return
        tab.answered.pop()
        tab.undone += 1
        return
    choice = str(rng.choice(list(CHOICES)))
    button, key = CHOICES[choice]
    if rng.random() < 0.5:
        page.get_by_role("button", name=button, exact=True).click(timeout=10_000)
    else:
        page.keyboard.press(key)
    try:
        page.wait_for_function(f"{SHOWN_ID} !== '{shown}'", timeout=15_000)
    except Exception:
        result.stalls.append(f"{tab.name}: pair {shown} still on screen 15 s after {choice}")
        return
    tab.answered.append((shown, choice))


def _step(tabs: list[Tab], rng: Any, result: SoakResult) -> None:
    """Let every tab whose time has come act once; sleep a little if none has."""
    now = time.monotonic()
    due = [tab for tab in tabs if tab.next_at <= now]
    for tab in due:
        _act(tab, rng, result)
        tab.next_at = time.monotonic() + rng.uniform(1.0, 4.0)
    if not due:
        time.sleep(0.05)


def _usable_at_the_end(tab: Tab, result: SoakResult) -> None:
    """One more label in `tab`, or the notice that nothing is left to label."""
    page = tab.page
    try:
        page.wait_for_function(
            f"({SHOWN}) !== null || document.querySelector('.rune-notice') !== null", timeout=30_000
        )
        shown = page.evaluate(SHOWN)
        if shown is None:
            return
        page.wait_for_timeout(500)
        page.keyboard.press("1")
        page.wait_for_function(f"{SHOWN_ID} !== '{shown}'", timeout=15_000)
        tab.answered.append((shown, "left"))
    except Exception as error:
        result.unusable.append(f"{tab.name}: {str(error).splitlines()[0]}")


# The soak.


class _Processes:
    """The server and the raw client, each in a process of its own (spawned: fresh interpreters)."""

    def __init__(self, config: SoakConfig, serve: Any, log_file: Path) -> None:
        spawn = multiprocessing.get_context("spawn")
        self._server_pipe, end = spawn.Pipe()
        self.server = spawn.Process(target=_serve, args=(serve, str(log_file), end), name="soak-server")
        self.server.start()
        self._client_pipe: Connection | None = None
        self.client: Any = None
        if not self._server_pipe.poll(120):
            self.close()
            raise RuntimeError("the server did not start in 120 s")
        self.url, self.operator_url, token = self._server_pipe.recv()
        port = int(re.findall(r":(\d+)/", self.url)[0])
        self._client_pipe, end = spawn.Pipe()
        self.client = spawn.Process(target=_attack, args=(port, token, config, end), name="soak-client")
        self.client.start()
        self.ports: set[int] = set()
        """Every local port the raw client connected from."""

    def memory(self) -> tuple[float, int]:
        """The server's resident memory (MB) and threads."""
        fields = dict(
            line.split(":", 1) for line in Path(f"/proc/{self.server.pid}/status").read_text().splitlines()
        )
        return int(fields["VmRSS"].split()[0]) / 1024, int(fields["Threads"])

    def attack(self, name: str, meanwhile: Callable[[], None], timeout: float) -> tuple[str, float] | None:
        """Have the raw client run phase `name`, calling `meanwhile` until it is done; None if it is not."""
        assert self._client_pipe is not None
        self._client_pipe.send(name)
        deadline = time.monotonic() + timeout
        while not self._client_pipe.poll():
            if time.monotonic() > deadline:
                return None
            meanwhile()
        detail, seconds, ports = self._client_pipe.recv()
        self.ports.update(ports)
        return detail, seconds

    def close(self) -> None:
        if self.client is not None:
            self.client.kill()  # between phases, or stuck in one: nothing of it is wanted
            self.client.join()
        self._server_pipe.send(None)
        self.server.join(60)
        if self.server.is_alive():
            self.server.kill()


def run_soak(
    config: SoakConfig, workdir: Path, report: Callable[[str], None] = lambda line: None
) -> SoakResult:
    """Run the soak in `workdir` (the run directory and the server's log go there)."""
    import numpy as np
    from playwright.sync_api import sync_playwright

    from app.config import ServeConfig

    run_dir = workdir / "soak"
    serve = ServeConfig(
        port=0, train=make_run(run_dir, config.pairs, config.seed), clip_width=64, clip_height=64
    )
    result = SoakResult(config)
    processes = _Processes(config, serve, workdir / "server.log")
    try:
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            tabs = [Tab(_open_tab(browser, processes.operator_url, "operator"), "operator", True)]
            for i in range(1, config.labellers + 1):
                tabs.append(Tab(_open_tab(browser, processes.url, f"labeller-{i}"), f"labeller-{i}", False))
            _phases(config, result, processes, browser, tabs, np.random.default_rng(config.seed), report)
            for tab in tabs:
                _usable_at_the_end(tab, result)
            result.end_rss_mb = processes.memory()[0]
            browser.close()
    finally:
        processes.close()
    _check_labels(result, tabs, run_dir)
    _check_drops(result, workdir / "server.log", processes.ports)
    return result


def _phases(
    config: SoakConfig,
    result: SoakResult,
    processes: _Processes,
    browser: Any,
    tabs: list[Tab],
    rng: Any,
    report: Callable[[str], None],
) -> None:
    """The warm-up, then the attack phases in turn until `config.seconds` have passed, each timed."""
    labelling = lambda: _step(tabs, rng, result)  # noqa: E731
    memory, threads = processes.memory()
    if processes.attack("warmup", labelling, config.phase_timeout) is None:
        result.unfinished = "warmup"
        return
    result.start_rss_mb, result.threads = processes.memory()
    result.first_rss_mb, result.warmup_mb = memory, result.start_rss_mb - memory
    result.baseline_page_seconds = page = _operator_page_seconds(browser, processes.operator_url)
    report(
        f"{len(tabs)} tabs open; warm-up of {config.warmup} connections: server {memory:.0f} ->"
        f" {result.start_rss_mb:.0f} MB, {threads} -> {result.threads} threads;"
        f" a new operator page in {page:.2f} s"
    )
    before, deadline = result.start_rss_mb, time.monotonic() + config.seconds
    for name in itertools.cycle(PHASES):
        done = processes.attack(name, labelling, config.phase_timeout)
        if done is None:
            result.unfinished = name
            return
        detail, seconds = done
        page = _operator_page_seconds(browser, processes.operator_url)
        rss, threads = processes.memory()
        result.phases.append(Phase(name, detail, seconds, page, rss, rss - before, threads))
        report(
            f"{name}: {detail} in {seconds:.1f} s; a new operator page in {page:.2f} s;"
            f" server {rss:.0f} MB ({rss - before:+.1f}), {threads} threads"
        )
        before = rss
        if name == PHASES[-1] and time.monotonic() > deadline:  # every phase at least once
            return


def _check_labels(result: SoakResult, tabs: list[Tab], run_dir: Path) -> None:
    from rune.store import Store

    seen: dict[int, tuple[str, str]] = {}
    for tab in tabs:
        for query, choice in tab.answered:
            if query in seen:
                result.twice.append(query)
            seen[query] = (choice, tab.name)
        result.undone += tab.undone
    with Store.open(run_dir, create=False) as store:
        stored = {
            lq.query.id: (lq.label.choice, lq.label.annotator) for lq in store.labelled_queries(run_dir.name)
        }
    result.answered, result.stored = len(seen), len(stored)
    result.lost = sorted(q for q, label in seen.items() if stored.get(q) != label)
    result.extra = sorted(q for q in stored if q not in seen)


def _check_drops(result: SoakResult, log_file: Path, attacker_ports: set[int]) -> None:
    pattern = re.compile(r"(?:dropped a message from|disconnected) the \w+ tab at [\d.]+:(\d+)")
    printed = log_file.read_text()
    result.tracebacks = printed.count("Traceback (most recent call last)")
    for line in printed.splitlines():
        match = pattern.search(line)
        if match and int(match.group(1)) not in attacker_ports:
            result.browser_drops.append(line)


def _machine() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return f"{line.split(':', 1)[1].strip()}, {os.cpu_count()} cores"
    return "unknown"


def summary(result: SoakResult, started: datetime.datetime) -> list[str]:
    """The soak's table (one row per kind of phase, over its runs) and figures, as printed at the end."""
    import statistics

    minutes = (datetime.datetime.now() - started).total_seconds() / 60
    lines = [
        f"soak: {started:%Y-%m-%d %H:%M}, {minutes:.1f} min, {_machine()}",
        f"{'phase':<10} {'runs':>4}  {'what one run did (the last)':<58} {'s, max':>6}"
        f" {'new operator page, median / max':>32} {'server MB added, max':>21}",
    ]
    for name in PHASES:
        runs = [p for p in result.phases if p.name == name]
        if not runs:
            continue
        pages = [p.page_seconds for p in runs]
        page = f"{statistics.median(pages):.2f} / {max(pages):.2f} s"
        lines.append(
            f"{name:<10} {len(runs):>4}  {runs[-1].detail:<58} {max(p.seconds for p in runs):6.1f}"
            f" {page:>32} {max(p.grown_mb for p in runs):+21.1f}"
        )
    figures = {
        "first_rss_mb": round(result.first_rss_mb, 1),
        "warmup_mb": round(result.warmup_mb, 1),
        "threads": result.threads,
        "start_rss_mb": round(result.start_rss_mb, 1),
        "peak_rss_mb": round(max([p.rss_mb for p in result.phases] + [result.start_rss_mb]), 1),
        "end_rss_mb": round(result.end_rss_mb, 1),
        "baseline_page_seconds": round(result.baseline_page_seconds, 2),
        "labels_answered": result.answered,
        "labels_stored": result.stored,
        "undone": result.undone,
    }
    problems = result.problems()
    lines.append(json.dumps(figures))
    lines += ["soak: every target met"] if not problems else [f"soak: MISSED {p}" for p in problems]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=4.0, help="how long the tabs label")
    parser.add_argument("--labellers", type=int, default=5, help="labeller tabs beside the operator's")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    config = SoakConfig(seconds=args.minutes * 60, labellers=args.labellers, seed=args.seed)
    started = datetime.datetime.now()
    with tempfile.TemporaryDirectory() as tmp:
        result = run_soak(config, Path(tmp), report=lambda line: print(f"soak: {line}", flush=True))
    print("\n".join(summary(result, started)))
    raise SystemExit(1 if result.problems() else 0)


if __name__ == "__main__":
    main()
