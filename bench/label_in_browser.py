"""The headline benchmark: `rune serve`'s default run, labelled in Chromium by a simulated person.

    .venv/bin/python bench/label_in_browser.py --out experiments/browser-run --seeds 0 1 2 [-- SERVE OPTIONS]

For each seed it starts `rune serve --seed SEED` as a user would (the default run unless options
follow `--`), opens the printed URL in headless Chromium at 1280x800, types a name, and then
labels every pair the page shows: it looks at the pair for `--look` seconds (3 by default), then
clicks "Left is better", "Right is better" or "Equally good" as the oracle would, from the
segments' true returns (read from the run's store; the page never shows them). Every label goes
through the page, the viser server and the store, as a person's would. It stops when the trainer
reports the run finished.

Reported per seed (the figures are declared here, before the runs):

- seconds from `rune serve` printing its URL to the first clickable pair (clip on screen,
  buttons enabled);
- the no-pair share: of the time from the first pair to the click that spends the budget, the
  share with no clickable pair on screen (from each click to the next clip playing, measured
  by polling the page every 0.1 s, so it includes the page's own latency); and the same share
  while a pair is due, leaving out the time the page says the pace holds the next pair back
  ("The labels are paced over the run ...");
- the person's labelling minutes: the time with a pair on screen or being answered (each label's
  look and click), summed up to the last label; and the labelling span, from the first pair to
  the last label;
- labels used; the trainer's env-step rate while the person labels, and after the budget (from
  the first evaluation with every label in to the run's end, evaluations left out); wall time
  from the command to the end of the run;
- the final success rate in the results protocol: the mean of the last 3 evaluations of 10
  deterministic episodes.

Written to `--out/seed-N/`: `labels.csv` (per label: query id, choice, seconds on screen, seconds
from the previous click to this pair being clickable), the run's `metrics.csv`, screenshots, and to
`--out/summary.md` the table over seeds. Each seed's figures are kept in `seed-N/result.json`; a
seed that has one is read back rather than run again, so a benchmark cut short goes on where it
stopped (delete the file to run that seed again).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_app import CHROMIUM_ARGS, start_labelling  # bench/ is on the path of a bench script

from rune import metrics
from rune.store import Store
from teachers import make_teacher

SHOWN = """(() => {
  const pair = document.querySelector('.rune-pair[data-query-id]');
  if (!pair || !pair.querySelector('video, img')) return null;
  const left = [...document.querySelectorAll('button')].find(b => b.textContent.trim() === 'Left is better');
  return left && !left.disabled ? Number(pair.dataset.queryId) : null;
})()"""
"""The query whose clip is on screen with the buttons enabled, or null."""
PACED = "document.body.innerText.includes('The labels are paced over the run')"
"""Whether the page says the pace holds the next pair back (no pair is due)."""
BUTTONS = {
    "left": "Left is better", "right": "Right is better", "equal": "Equally good", "skip": "Can't tell",
}  # fmt: skip
POLL_SECONDS = 0.1


@dataclasses.dataclass(frozen=True)
class SeedResult:
    """One seed's figures."""

    seed: int
    first_pair: float
    """Seconds from the URL to the first clickable pair."""
    no_pair_share: float
    """Share of the labelling span with no clickable pair."""
    no_pair_share_due: float
    """The same share, of the span less the time the pace held the next pair back."""
    labelling_minutes: float
    """Time with a pair on screen or being answered, up to the last label."""
    span_minutes: float
    """From the first pair to the last label."""
    labels: int
    steps_per_second: float
    """The trainer's env-step rate while the person labelled."""
    steps_per_second_after: float
    """Its rate from the first evaluation with the whole budget in to the end, evaluations left out."""
    wall_minutes: float
    """From the command to the run's end."""
    final_success: float
    """Mean of the last 3 evaluations."""
    evaluations: list[tuple[int, float]]
    held_minutes: float = 0.0
    """Wall minutes training held for labels that trailed the pace (`--hold-behind`)."""


def start_serve(out: Path, port: int, options: list[str]) -> tuple[subprocess.Popen[bytes], str, str]:
    """`rune serve` in a subprocess logging to `out/serve.log`; returns it, its URL and the run's id."""
    command = [sys.executable, "-m", "app", "serve", "--port", str(port), "--run-dir", str(out / "run")]
    log = (out / "serve.log").open("wb")
    serve = subprocess.Popen([*command, *options], stdout=log, stderr=subprocess.STDOUT)
    while serve.poll() is None:
        if match := re.search(r"rune serve: (http://\S+)\s+\(run (\S+) in", (out / "serve.log").read_text()):
            return serve, match.group(1), match.group(2)
        time.sleep(0.05)
    raise RuntimeError(f"rune serve exited with {serve.returncode}: see {out / 'serve.log'}")


def run_seed(browser: Any, out: Path, seed: int, port: int, look: float, options: list[str]) -> SeedResult:
    """One whole run of the default app, labelled in the page; its figures."""
    run_dir = out / "run"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    teacher = make_teacher("oracle", rng=np.random.default_rng(seed), episode_length=500)
    rows: list[tuple[int, str, float, float]] = []
    start = time.monotonic()
    serve, url, run_id = start_serve(out, port, ["--seed", str(seed), *options])
    url_at = time.monotonic()
    try:
        with Store.open(run_dir) as store:
            page = start_labelling(browser, url, f"oracle {seed}", timeout=120)
            while store.get_run(run_id) is None:  # the trainer process creates it
                time.sleep(POLL_SECONDS)
            budget = int(store.get_run(run_id).config["feedback"])  # type: ignore[union-attr]
            first_pair = spent_at = last_label = None
            wall_first = wall_spent = 0.0
            no_pair = paced = 0.0
            since = tick = time.monotonic()
            while store.get_run(run_id).status not in ("finished", "failed"):  # type: ignore[union-attr]
                query_id = None if spent_at is not None else page.evaluate(SHOWN)
                now = time.monotonic()
                if query_id is None or (rows and query_id == rows[-1][0]):  # the page not yet updated
                    if first_pair is not None and spent_at is None and page.evaluate(PACED):
                        paced += now - tick
                    tick = now
                    page.wait_for_timeout(POLL_SECONDS * 1000 if spent_at is None else 2000)
                    continue
                if first_pair is None:
                    first_pair, wall_first = now, time.time()
                    page.screenshot(path=str(out / "first-pair.png"))
                elif spent_at is None:
                    no_pair += now - since
                query = store.get_query(query_id)
                left, right = (store.get_segment(i) for i in (query.segment0_id, query.segment1_id))
                choice = teacher.choose(left.true_reward, right.true_reward)
                waited = now - since if rows else 0.0
                page.wait_for_timeout(look * 1000)
                page.get_by_role("button", name=BUTTONS[choice], exact=True).click()
                since = tick = last_label = time.monotonic()
                rows.append((query_id, choice, since - now, waited))
                if choice != "skip" and sum(r[1] != "skip" for r in rows) >= budget:
                    spent_at, wall_spent = since, time.time()
                if len(rows) % 50 == 1:
                    page.screenshot(path=str(out / f"labelling-{len(rows):04d}.png"))
                    print(f"seed {seed}: {len(rows)} labels after {since - start:.0f} s", flush=True)
            end = time.monotonic()
            page.wait_for_timeout(3000)
            page.screenshot(path=str(out / "done.png"), full_page=True)
            page.context.close()
            rate = _step_rate(store, run_id, wall_first, wall_spent or time.time())
    finally:
        serve.terminate()
        serve.wait(timeout=60)
    shutil.copy(run_dir / "metrics.csv", out / "metrics.csv")
    _write_labels(out, rows)
    span = (spent_at or end) - (first_pair or end)
    due = span - paced
    evaluations = _evaluations(out / "metrics.csv")
    return SeedResult(
        seed=seed,
        first_pair=(first_pair or end) - url_at,
        no_pair_share=no_pair / span if span > 0 else float("nan"),
        no_pair_share_due=(no_pair - paced) / due if due > 0 else float("nan"),
        labelling_minutes=sum(r[2] for r in rows) / 60,
        span_minutes=((last_label or end) - (first_pair or end)) / 60,
        labels=sum(r[1] != "skip" for r in rows),
        steps_per_second=rate,
        steps_per_second_after=_rate_after_budget(out / "metrics.csv", budget),
        wall_minutes=(end - start) / 60,
        final_success=float(np.mean([s for _, s in evaluations[-3:]])) if evaluations else float("nan"),
        evaluations=evaluations,
        held_minutes=_last(out / "metrics.csv", metrics.HELD_SECONDS) / 60,
    )


def _read_result(path: Path) -> SeedResult:
    kept = json.loads(path.read_text())
    return SeedResult(**{**kept, "evaluations": [tuple(e) for e in kept["evaluations"]]})


def _step_rate(store: Store, run_id: str, t0: float, t1: float) -> float:
    """Env steps per second between two wall-clock times, from the episodes' end points."""
    points = [
        (datetime.datetime.fromisoformat(p.created_at).timestamp(), p.step)
        for p in store.metrics(run_id, metrics.TRAIN_RETURN)
    ]
    inside = [(t, step) for t, step in points if t0 <= t <= t1]
    if len(inside) < 2:
        return float("nan")
    return (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0])


def _rate_after_budget(path: Path, budget: int) -> float:
    """Env steps per second of training from the first evaluation at which the run had `budget`
    labels to its last, from the cumulative wall and evaluation seconds logged at each."""
    logged: dict[str, dict[int, float]] = {}
    with path.open() as f:
        for r in csv.DictReader(f):
            logged.setdefault(r["name"], {})[int(r["step"])] = float(r["value"])
    seconds, evals = logged.get(metrics.SECONDS, {}), logged.get(metrics.EVAL_SECONDS, {})
    spent = sorted(step for step, labels in logged.get(metrics.LABELS, {}).items() if labels >= budget)
    if len(spent) < 2 or any(step not in seconds or step not in evals for step in (spent[0], spent[-1])):
        return float("nan")
    first, last = spent[0], spent[-1]
    training = (seconds[last] - seconds[first]) - (evals[last] - evals[first])
    return (last - first) / training if training > 0 else float("nan")


def _logged(path: Path, name: str) -> list[tuple[int, float]]:
    """(step, value) of every point logged under `name` in a metrics.csv, by step."""
    with path.open() as f:
        return sorted((int(r["step"]), float(r["value"])) for r in csv.DictReader(f) if r["name"] == name)


def _last(path: Path, name: str) -> float:
    """The last value logged under `name` (0 if none was)."""
    values = _logged(path, name)
    return values[-1][1] if values else 0.0


def _evaluations(path: Path) -> list[tuple[int, float]]:
    return _logged(path, metrics.EVAL_SUCCESS)


def _write_labels(out: Path, rows: list[tuple[int, str, float, float]]) -> None:
    with (out / "labels.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["query", "choice", "seconds_on_screen", "seconds_without_a_pair_before"])
        writer.writerows(rows)


def summary(results: list[SeedResult], look: float, options: list[str]) -> str:
    """The per-seed table as markdown."""

    def mean_std(values: list[float]) -> str:
        a = np.array(values)
        return f"{a.mean():.2f} ± {a.std(ddof=1):.2f}" if len(a) > 1 else f"{a.mean():.2f}"

    lines = [
        f"`{' '.join(['rune serve', *options])}` labelled in Chromium by the oracle after {look:g} s a pair.",
        "",
        "| seed | URL to first pair (s) | no-pair share | no-pair share while due | labels"
        " | labelling (min) | labelling span (min) | steps/s while labelling | steps/s after the budget"
        " | held for labels (min) | wall time (min) | final success (last 3 evals) | evaluations |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        evals = ", ".join(f"{s:.1f}" for _, s in r.evaluations)
        lines.append(
            f"| {r.seed} | {r.first_pair:.1f} | {100 * r.no_pair_share:.1f}%"
            f" | {100 * r.no_pair_share_due:.1f}% | {r.labels} | {r.labelling_minutes:.1f}"
            f" | {r.span_minutes:.1f} | {r.steps_per_second:.1f} | {r.steps_per_second_after:.1f}"
            f" | {r.held_minutes:.1f} | {r.wall_minutes:.1f}"
            f" | {r.final_success:.2f} | {evals} |"
        )
    columns = [
        mean_std([r.first_pair for r in results]),
        mean_std([100 * r.no_pair_share for r in results]) + "%",
        mean_std([100 * r.no_pair_share_due for r in results]) + "%",
        "",
        mean_std([r.labelling_minutes for r in results]),
        mean_std([r.span_minutes for r in results]),
        mean_std([r.steps_per_second for r in results]),
        mean_std([r.steps_per_second_after for r in results]),
        mean_std([r.held_minutes for r in results]),
        mean_std([r.wall_minutes for r in results]),
        mean_std([r.final_success for r in results]),
        "",
    ]
    lines.append("| mean ± std | " + " | ".join(columns) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("experiments/browser-run"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--port", type=int, default=8093)
    parser.add_argument("--look", type=float, default=3.0, help="seconds the person watches a pair")
    parser.add_argument("serve_options", nargs="*", help="options for rune serve, after --")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    results = []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        for seed in args.seeds:
            out = args.out / f"seed-{seed}"
            kept = out / "result.json"
            if kept.exists():
                results.append(_read_result(kept))
                print(f"seed {seed}: read back from {kept}", flush=True)
            else:
                results.append(run_seed(browser, out, seed, args.port, args.look, args.serve_options))
                kept.write_text(json.dumps(dataclasses.asdict(results[-1]), indent=1) + "\n")
            # Written after every seed, so a benchmark cut short still has the table of those done.
            (args.out / "summary.md").write_text(summary(results, args.look, args.serve_options))
        browser.close()
    print(summary(results, args.look, args.serve_options), flush=True)


if __name__ == "__main__":
    main()
