"""End to end: tiny `rune train` runs through the real store, MetaWorld and a scripted teacher."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from rune.store import Store

TINY = [
    "--task", "reach-v3", "--teacher", "oracle", "--feedback", "40", "--steps", "2200",
    "--seed-steps", "200", "--unsup-steps", "300", "--session-interval", "500", "--session-size", "10",
    "--segment-length", "10", "--max-episode-steps", "100", "--eval-every", "1000", "--eval-episodes", "1",
    "--checkpoint-every", "250", "--sac.hidden", "32", "--sac.batch-size", "64", "--ensemble-size", "2",
    "--no-progress", "--threads", "1", "--epic-samples", "200",
]  # fmt: skip


def _train(rune_cli: Callable[..., Any], run_dir: Path, *extra: str, check: bool = True) -> Any:
    """`rune train` on the tiny run, in this process (the kill and the determinism check start
    processes of their own)."""
    result = rune_cli("train", *TINY, "--run-dir", str(run_dir), *extra)
    assert not check or result.returncode == 0, result.stderr
    return result


def _labels(run_dir: Path) -> list[tuple[int, int, str]]:
    with Store.open(run_dir) as store:
        run_id = store.runs()[0].id
        return [(lq.query.session, lq.query.id, lq.label.choice) for lq in store.labelled_queries(run_id)]


def test_tiny_run_learns_from_40_labels_and_is_deterministic(tmp_path: Path) -> None:
    # The two runs go at once: each is one thread, and they share nothing but the machine. What
    # they print goes to files (an unread pipe could fill and block one).
    runs = []
    # Sessions every 250 steps: the 40 labels are in by 1250 steps.
    faster = ["--session-interval", "250", "--steps", "1300"]
    for name, extra in [("a", faster), ("b", [*faster, "--seed", "0"])]:
        with (tmp_path / f"{name}.err").open("wb") as err:
            command = [sys.executable, "-m", "app", "train", *TINY, "--run-dir", str(tmp_path / name), *extra]
            runs.append((name, subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=err)))
    for name, run in runs:
        assert run.wait(timeout=600) == 0, (tmp_path / f"{name}.err").read_text()
    labels_a, labels_b = _labels(tmp_path / "a"), _labels(tmp_path / "b")
    assert len(labels_a) == 40
    assert [c for *_, c in labels_a] == [c for *_, c in labels_b]
    metrics = (tmp_path / "a" / "metrics.csv").read_text()
    assert "eval/success_rate" in metrics and "reward/accuracy" in metrics
    with Store.open(tmp_path / "a") as store:
        run = store.runs()[0]
        assert run.status == "finished"
        assert [e.message for e in store.events(run.id, kind="phase")][-1] == "done"


def test_task_reward_run_asks_for_no_labels_and_skips_pre_training(
    rune_cli: Callable[..., Any], tmp_path: Path
) -> None:
    _train(rune_cli, tmp_path / "sac", "--method", "task-reward", "--steps", "700")
    with Store.open(tmp_path / "sac") as store:
        run = store.runs()[0]
        assert run.status == "finished" and store.last_session(run.id) is None
        phases = {e.message for e in store.events(run.id, kind="phase")}
    assert phases == {"collecting", "learning", "done"}
    assert "eval/success_rate" in (tmp_path / "sac" / "metrics.csv").read_text()


def test_task_reward_run_can_pre_train_first_as_pebble_does(
    rune_cli: Callable[..., Any], tmp_path: Path
) -> None:
    _train(rune_cli, tmp_path / "sac", "--method", "task-reward", "--task-reward-pretrain", "--steps", "700")
    with Store.open(tmp_path / "sac") as store:
        run = store.runs()[0]
        assert run.status == "finished" and store.last_session(run.id) is None
        phases = [e.message for e in store.events(run.id, kind="phase")]
    assert phases == ["collecting", "pre-training", "learning", "done"]


def test_an_observation_only_reward_run_learns_and_exports_r_of_s(
    rune_cli: Callable[..., Any], tmp_path: Path
) -> None:
    from rune.offline import export_reward, read_reward

    _train(rune_cli, tmp_path / "obs", "--reward-inputs", "obs", "--steps", "700")
    info = export_reward(tmp_path / "obs", tmp_path / "reward.safetensors")
    ensemble, _ = read_reward(tmp_path / "reward.safetensors")
    assert not info.actions and info.labels and ensemble.net.weights[0].shape[1] == info.obs_dim == 39
    assert "reward/accuracy" in (tmp_path / "obs" / "metrics.csv").read_text()


def test_the_session_that_spends_the_budget_refits_the_reward_cold(
    rune_cli: Callable[..., Any], tmp_path: Path
) -> None:
    # Sessions at 500 and 600 steps; the second spends the 20 labels. No early stop: each training
    # runs the epochs it was given.
    refit = ["--feedback", "20", "--session-interval", "100", "--refit-epochs", "30"]
    _train(rune_cli, tmp_path / "refit", *refit, "--reward-accuracy-stop", "1.01", "--steps", "700")
    with Store.open(tmp_path / "refit") as store:
        run_id = store.runs()[0].id
        epochs = [(p.step, p.value) for p in store.metrics(run_id, "reward/epochs")]
    assert epochs == [(500, 10.0), (600, 30.0)]


def test_killed_run_resumes_without_losing_or_repeating_a_label(
    rune_cli: Callable[..., Any], tmp_path: Path
) -> None:
    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "app", "train", *TINY, "--run-dir", str(run_dir)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and process.poll() is None:
        if (run_dir / "checkpoint.pt").exists() and (run_dir / "store.sqlite").exists():
            with Store.open(run_dir) as store:
                if store.runs() and store.count_labels(store.runs()[0].id) >= 20:
                    break
        time.sleep(0.2)
    assert process.poll() is None, process.stderr.read() if process.stderr else ""
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    before = _labels(run_dir)
    _train(rune_cli, run_dir, "--resume")
    after = _labels(run_dir)
    assert after[: len(before)] == before
    assert len(after) == 40 and len({query for _, query, _ in after}) == 40
    with Store.open(run_dir) as store:
        run_id = store.runs()[0].id
        assert store.get_run(run_id).status == "finished"  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--task", "door-clsoe-v3"], "door-close-v3"),
        (["--session-size", "0"], "--session-size must be positive"),
        (["--refit-epochs", "-1"], "--refit-epochs must not be negative"),
        (["--teacher", "human"], "rune serve"),
        (["--task-reward-pretrain"], "needs --method task-reward"),
        (["--entropy-dims", "4", "4"], "--entropy-dims must be distinct"),
        (["--entropy-dims", "4", "39"], "have 39 entries, numbered 0-38"),
    ],
)
def test_bad_options_get_one_line_errors(
    rune_cli: Callable[..., Any], tmp_path: Path, args: list[str], message: str
) -> None:
    result = _train(rune_cli, tmp_path / "bad", *args, check=False)
    assert result.returncode != 0
    assert message in result.stderr and "Traceback" not in result.stderr


def test_resume_of_nothing_says_what_to_do(rune_cli: Callable[..., Any], tmp_path: Path) -> None:
    result = _train(rune_cli, tmp_path / "empty", "--resume", check=False)
    assert result.returncode != 0 and "without --resume" in result.stderr and "Traceback" not in result.stderr
