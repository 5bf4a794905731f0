"""Labelling latency of the app on localhost, measured in a real Chromium page.

    .venv/bin/python bench/bench_app.py [--labels 50] [--dwell 2.5] [--sessions 5] [--size 320]

Rows:

- click -> next clip playing: from a click on "Left is better" to the `playing` event of the next
  pair's `<video>` (timed inside the page), p50 / p95 / max over `--labels` labels. The simulated
  person watches each clip for `--dwell` seconds (a 50-step clip at 20 fps lasts 2.5 s) while the
  clip worker renders ahead (`--prerender`, 3 as in `rune serve`), as it would for a person; the
  clicks start once that many clips are ready, and clicks that found the next clip not rendered
  yet are counted (a person faster than the renderer waits for it).
- first pair after a session opens: from `Store.add_queries` to the first pair's clip (a) in the
  clip cache and (b) playing in a tab that had nothing to label, median and max over `--sessions`.

The run is a real MetaWorld rollout (door-close-v3, random actions, 50-step segments); no trainer
runs, so the numbers are the app's own.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from rune.render import select_backend

select_backend()  # before MetaWorld imports mujoco

from app.clips import OpenQueries  # noqa: E402
from app.config import ServeConfig  # noqa: E402
from app.server import App  # noqa: E402
from rune.config import TeacherConfig, TrainConfig  # noqa: E402
from rune.envs import MetaWorldEnv  # noqa: E402
from rune.store import NewQuery, Store  # noqa: E402
from rune.types import Segment  # noqa: E402

TASK, LENGTH = "door-close-v3", 50
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--no-first-run",
]  # fmt: skip
NAME_INPUT = "xpath=//label[text()='Your name']/ancestor::div[contains(@class,'mantine-Flex-root')][1]//input"

CLICK_TO_PLAYING = """(button) => new Promise((resolve) => {
  const old = document.querySelector('.rune-pair video');
  const observer = new MutationObserver(() => {
    const video = document.querySelector('.rune-pair video');
    if (video && video !== old && !video.dataset.timed) {
      video.dataset.timed = '1';
      observer.disconnect();
      video.addEventListener('playing', () => resolve(performance.now() - start), {once: true});
    }
  });
  observer.observe(document.body, {childList: true, subtree: true});
  const start = performance.now();
  button.click();
})"""

WATCH_FOR_PAIR = """() => { window.__playingAt = null;
  const observer = new MutationObserver(() => {
    const video = document.querySelector('.rune-pair video');
    if (video && !video.dataset.timed) {
      video.dataset.timed = '1';
      observer.disconnect();
      video.addEventListener('playing', () => { window.__playingAt = Date.now(); }, {once: true});
    }
  });
  observer.observe(document.body, {childList: true, subtree: true});
}"""


def rollout(episodes: int, seed: int = 0) -> list[Segment]:
    """The 50-step segments of `episodes` random-action episodes of 500 steps."""
    rng, segments = np.random.default_rng(seed), []
    with MetaWorldEnv(TASK, seed=seed) as env:
        for episode in range(episodes):
            obs, rows = env.reset(), []
            for _ in range(env.max_episode_steps):
                physics, action = env.physics_state(), rng.uniform(-1, 1, env.act_dim).astype(np.float32)
                step = env.step(action)
                rows.append((obs, action, step.reward, physics))
                obs = step.obs
            assert env.task_state is not None
            for start in range(0, len(rows), LENGTH):
                obs_, act, rew, phys = (
                    np.stack(column) for column in zip(*rows[start : start + LENGTH], strict=True)
                )
                segments.append(
                    Segment(obs_, act, rew.astype(np.float32), phys, env.task_state, episode, start)
                )
    return segments


def make_run(run_dir: Path, queries: int) -> tuple[TrainConfig, list[int]]:
    """A run with one open session of `queries` pairs; returns its config and its segment ids."""
    config = TrainConfig(
        task=TASK, teacher=TeacherConfig("human"), feedback=10_000, segment_length=LENGTH, run_dir=run_dir
    )
    with Store.open(run_dir) as store:
        store.create_run(run_dir.name, json.loads(json.dumps(dataclasses.asdict(config), default=str)))
        store.set_run_status(run_dir.name, "running")
        ids = [store.add_segment(run_dir.name, s) for s in rollout(episodes=2)]
        pairs = list(itertools.islice(itertools.combinations(ids, 2), queries))
        store.add_queries(
            run_dir.name, 0, [NewQuery(a, b, float(queries - i)) for i, (a, b) in enumerate(pairs)]
        )
    return config, ids


def start_labelling(browser: Any, url: str, name: str, timeout: float = 60.0) -> Any:
    """A new 1280x800 tab on the app, labelling as `name`."""
    page = browser.new_context(viewport={"width": 1280, "height": 800}).new_page()
    page.goto(url)
    page.get_by_role("button", name="Start labelling", exact=True).wait_for(timeout=timeout * 1000)
    page.locator(NAME_INPUT).fill(name)
    page.locator(NAME_INPUT).blur()
    page.wait_for_timeout(300)  # the typed name reaches the server before the click does
    page.get_by_role("button", name="Start labelling", exact=True).click()
    return page


def open_tab(browser: Any, url: str) -> Any:
    page = start_labelling(browser, url, "bench")
    page.wait_for_function("document.querySelector('.rune-pair video') !== null", timeout=60_000)
    return page


def wait_for_clips(app: App, count: int, timeout: float = 600.0) -> None:
    """Wait until the first `count` queries (the shown one and those ahead) have their clips."""
    deadline = time.monotonic() + timeout
    while any(app.clips.clip(query_id) is None for query_id in range(1, count + 1)):
        if time.monotonic() > deadline:
            raise TimeoutError(f"the first {count} clips were not rendered in {timeout:.0f} s")
        time.sleep(0.1)


def click_latencies(app: App, page: Any, labels: int, dwell: float) -> tuple[list[float], int]:
    """Milliseconds from each click to the next clip playing; and how many found it unrendered."""
    button = page.get_by_role("button", name="Left is better", exact=True).element_handle()
    feed = OpenQueries(app.active.store, app.active.run_id)
    latencies, late = [], 0
    for _ in range(labels):
        page.wait_for_timeout(dwell * 1000)
        upcoming = [q for q in feed.refresh() if q.status == "pending"]
        late += bool(upcoming) and app.clips.clip(upcoming[0].id) is None
        latencies.append(page.evaluate(CLICK_TO_PLAYING, button))
    return latencies, late


def first_pair_waits(
    app: App, page: Any, segment_ids: list[int], sessions: int
) -> tuple[list[float], list[float]]:
    """Seconds from add_queries to the first pair (a) in the cache and (b) playing in an idle tab."""
    run_id, cached, playing = app.active.run_id, [], []
    with Store.open(app.active.run_dir) as store:
        store.close_session(run_id, 0)  # what is left of session 0 is never shown
        page.wait_for_timeout(500)
        page.get_by_role("button", name="Can't tell", exact=True).click()  # leave the tab idle
        page.wait_for_function("document.querySelector('.rune-notice') !== null", timeout=10_000)
        rng = np.random.default_rng(1)
        for session in range(1, sessions + 1):
            time.sleep(1.0)
            pairs = [tuple(int(i) for i in rng.choice(segment_ids, 2, replace=False)) for _ in range(3)]
            page.evaluate(WATCH_FOR_PAIR)
            start = time.time()
            first = store.add_queries(
                run_id, session, [NewQuery(a, b, 3.0 - k) for k, (a, b) in enumerate(pairs)]
            )[0]
            while app.clips.clip(first) is None:
                time.sleep(0.002)
            cached.append(time.time() - start)
            page.wait_for_function("window.__playingAt !== null", timeout=30_000)
            playing.append(page.evaluate("window.__playingAt") / 1000 - start)
            page.wait_for_timeout(300)
            store.close_session(run_id, session)
            page.get_by_role("button", name="Can't tell", exact=True).click()
            page.wait_for_function("document.querySelector('.rune-notice') !== null", timeout=10_000)
    return cached, playing


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--labels", type=int, default=50, help="labels timed from click to playing")
    parser.add_argument(
        "--dwell", type=float, default=2.5, help="seconds the simulated person watches a pair"
    )
    parser.add_argument("--sessions", type=int, default=5, help="feedback sessions opened and timed")
    parser.add_argument("--size", type=int, default=320, help="clip width and height of one segment, pixels")
    parser.add_argument(
        "--prerender", type=int, default=3, help="pairs kept rendered ahead; the clicks start once they are"
    )
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        config, segment_ids = make_run(Path(tmp) / "bench", queries=args.labels + 5)
        serve = ServeConfig(
            port=0, train=config, clip_width=args.size, clip_height=args.size, prerender=args.prerender
        )
        app = App(serve, launcher=None)
        app.start()
        try:
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
                page = open_tab(browser, app.url)
                wait_for_clips(app, min(args.prerender, args.labels) + 1)
                latencies, late = click_latencies(app, page, args.labels, args.dwell)
                cached, playing = first_pair_waits(app, page, segment_ids, args.sessions)
                browser.close()
        finally:
            app.stop()
    pair = f"{2 * args.size}x{args.size}, {LENGTH} frames"
    print(
        f"bench_app: door-close-v3, clips {pair}, dwell {args.dwell:g} s, prerender {args.prerender},"
        " localhost, headless Chromium"
    )
    print(f"{'measure':<46} {'p50':>8} {'p95':>8} {'max':>8}")
    p50, p95, top = (percentile(latencies, q) for q in (50, 95, 100))
    unrendered = f"({late} of {args.labels} found the next clip unrendered)"
    print(f"{'click -> next clip playing (ms)':<46} {p50:8.0f} {p95:8.0f} {top:8.0f}   {unrendered}")
    for name, values in (
        ("session opens -> first clip cached (s)", cached),
        ("session opens -> first clip playing (s)", playing),
    ):
        print(f"{name:<46} {statistics.median(values):8.2f} {'':>8} {max(values):8.2f}")


if __name__ == "__main__":
    main()
