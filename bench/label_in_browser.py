"""A whole `rune serve` run labelled in Chromium by a simulated person who answers like the oracle.

    .venv/bin/python bench/label_in_browser.py --out experiments/browser-run [-- SERVE OPTIONS]

It starts `rune serve` as a user would (the default run unless options follow `--`), opens the
app in headless Chromium, types a name and then labels every pair the app shows by clicking
"Left is better", "Right is better" or "Equally good", choosing from the segments' true returns
(read from the run's store, which the page never shows), until the trainer reports "done". Every
label goes through the page, the viser server and the store, as a person's would.

Written to `--out`: `labels.csv` (per label: query id, choice, seconds the pair was on screen
before the click, seconds from the click to what came next, and what that was: the next pair's
clip, or the notice that nothing is pending until the trainer asks again), `metrics.csv` (the
run's own), screenshots of the labelling and progress views along the way, and `summary.md`.
"""

from __future__ import annotations

import argparse
import csv
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_app import CHROMIUM_ARGS, start_labelling  # bench/ is on the path of a bench script

from rune.store import Store
from teachers import make_teacher

NEXT = """(() => {
  const pair = document.querySelector('.rune-pair[data-query-id]');
  if (pair && pair.dataset.queryId !== '%d' && pair.querySelector('video, img')) return 'clip';
  const notice = document.querySelector('.rune-notice');
  return notice && !notice.dataset.queryId ? 'nothing pending' : false;
})()"""
"""What follows a click on query %d: the next pair's clip, the idle notice, or not yet (false)."""
BUTTONS = {
    "left": "Left is better", "right": "Right is better", "equal": "Equally good", "skip": "Can't tell",
}  # fmt: skip


def start_serve(out: Path, port: int, options: list[str]) -> tuple[subprocess.Popen[bytes], str, str]:
    """`rune serve` in a subprocess logging to `out/serve.log`; returns it, its URL and the run's id."""
    command = [sys.executable, "-m", "app", "serve", "--port", str(port), "--run-dir", str(out / "run")]
    log = (out / "serve.log").open("wb")
    serve = subprocess.Popen([*command, *options], stdout=log, stderr=subprocess.STDOUT)
    while serve.poll() is None:
        if match := re.search(r"rune serve: (http://\S+)\s+\(run (\S+) in", (out / "serve.log").read_text()):
            return serve, match.group(1), match.group(2)
        time.sleep(0.5)
    raise RuntimeError(f"rune serve exited with {serve.returncode}: see {out / 'serve.log'}")


def shown_query(page: Any) -> int | None:
    """The query on screen, or None while the app says there is nothing to label."""
    pair = page.locator(".rune-pair[data-query-id]")
    return int(pair.get_attribute("data-query-id")) if pair.count() else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("experiments/browser-run"))
    parser.add_argument("--port", type=int, default=8093)
    parser.add_argument("--look", type=float, default=1.0, help="seconds the person watches a pair")
    parser.add_argument("--screenshot-every", type=int, default=100, help="labels between screenshots")
    parser.add_argument("serve_options", nargs="*", help="options for rune serve, after --")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    out: Path = args.out
    run_dir = out / "run"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    teacher = make_teacher("oracle", rng=np.random.default_rng(0), episode_length=500)
    rows: list[tuple[int, str, float, float, str]] = []
    start = time.monotonic()
    serve, url, run_id = start_serve(out, args.port, args.serve_options)
    try:
        with sync_playwright() as playwright, Store.open(run_dir) as store:
            browser = playwright.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            page = start_labelling(browser, url, "oracle in the browser", timeout=120)
            close = page.locator(".mantine-Notification-closeButton")  # headless Chromium's WebGL notice
            if close.count():
                close.first.click()
            while store.get_run(run_id) is None:  # the trainer process creates it
                time.sleep(0.5)
            shown_at = time.monotonic()
            while store.get_run(run_id).status not in ("finished", "failed"):  # type: ignore[union-attr]
                query_id = shown_query(page)
                if query_id is None:
                    page.wait_for_timeout(500)
                    shown_at = time.monotonic()
                    continue
                query = store.get_query(query_id)
                left, right = (store.get_segment(i) for i in (query.segment0_id, query.segment1_id))
                choice = teacher.choose(left.true_reward, right.true_reward)
                page.wait_for_timeout(args.look * 1000)
                looked = time.monotonic() - shown_at
                clicked = time.monotonic()
                page.get_by_role("button", name=BUTTONS[choice], exact=True).click()
                after = page.wait_for_function(NEXT % query_id, timeout=600_000).json_value()
                shown_at = time.monotonic()
                rows.append((query_id, choice, looked, shown_at - clicked, after))
                if len(rows) % args.screenshot_every == 1:
                    page.screenshot(path=str(out / f"labelling-{len(rows):04d}.png"))
                    print(f"{len(rows)} labels after {time.monotonic() - start:.0f} s", flush=True)
            page.wait_for_timeout(3000)
            page.screenshot(path=str(out / "done.png"), full_page=True)
            browser.close()
    finally:
        serve.terminate()
        serve.wait(timeout=60)
    wall = time.monotonic() - start
    write_results(out, run_dir, rows, wall)


def write_results(
    out: Path, run_dir: Path, rows: list[tuple[int, str, float, float, str]], wall: float
) -> None:
    with (out / "labels.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["query", "choice", "seconds_on_screen", "seconds_click_to_next", "next"])
        writer.writerows(rows)
    shutil.copy(run_dir / "metrics.csv", out / "metrics.csv")
    with Store.open(run_dir) as store:
        run_id = store.runs()[0].id
        stored = store.count_labels(run_id)
        curve = [
            (step, values["eval/success_rate"], values["eval/return"])
            for step, values in sorted(_eval_rows(out / "metrics.csv").items())
        ]
    waits = np.array([r[3] for r in rows if r[4] == "clip"] or [np.nan])
    idle = sum(r[4] != "clip" for r in rows)
    lines = [
        "# A whole run labelled in the browser",
        "",
        f"{len(rows)} labels clicked in Chromium, {stored} in the store; {wall / 60:.0f} min in all.",
        f"Click to the next pair's clip on screen: median {np.median(waits):.2f} s, 95th percentile"
        f" {np.percentile(waits, 95):.2f} s, over the {len(waits)} labels that had a next pair; after"
        f" the other {idle} the page said nothing was pending until the trainer's next session.",
        "",
        "| env steps | eval success rate | eval return |",
        "| --- | --- | --- |",
        *(f"| {step} | {success:.2f} | {ret:.0f} |" for step, success, ret in curve),
    ]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def _eval_rows(path: Path) -> dict[int, dict[str, float]]:
    rows: dict[int, dict[str, float]] = {}
    with path.open() as f:
        for row in csv.DictReader(f):
            if row["name"].startswith("eval/"):
                rows.setdefault(int(row["step"]), {})[row["name"]] = float(row["value"])
    return {step: v for step, v in rows.items() if "eval/success_rate" in v and "eval/return" in v}


if __name__ == "__main__":
    main()
