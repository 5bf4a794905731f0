"""Task families beyond MetaWorld (`rune.tasks`, `rune.families`): gymnasium MuJoCo ids, DeepMind
Control Suite tasks and one's own environment (the example under examples/), each stepped, stored,
replayed, rendered and trained on for real at tiny scale."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rune.buffer import BufferSpec, ReplayBuffer
from rune.collect import Collector
from rune.experiment import Cell, CellResult, plot_curves, smallest_budgets, summary_table
from rune.families import FAMILIES, check_task, open_task
from rune.render.frames import FrameRenderer
from rune.render.views import task_view
from rune.store.codec import pack_task_state, unpack_task_state
from rune.tasks import Task, UnknownTaskError

EXAMPLE = "module:examples.two_link_arm:TwoLinkArm"
"""The README's own-robot example, importable from the repository's root (pytest's working directory)."""

ROOT = Path(__file__).resolve().parents[1]

needs_dmc = pytest.mark.skipif(not FAMILIES["dmc"].names(), reason="dm_control is not installed")
DMC_WALKER = pytest.param("dmc:walker-walk", marks=needs_dmc)

FAMILY_TASKS = ["gym:HalfCheetah-v5", "gym:Hopper-v5", DMC_WALKER, EXAMPLE]


def _rollout(env: Task, steps: int, rng: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(physics before each step, observation before each step) of one episode's first `steps`."""
    obs, physics, observations = env.reset(), [], []
    for _ in range(steps):
        physics.append(env.physics_state())
        observations.append(obs)
        step = env.step(rng.uniform(-1, 1, env.act_dim))
        obs = step.obs
        if step.terminated:
            break
    return physics, observations


@pytest.mark.parametrize("task", FAMILY_TASKS)
def test_every_family_steps_in_the_projects_dtypes(task: str) -> None:
    with open_task(task, seed=0, max_episode_steps=100) as env:
        obs = env.reset()
        assert obs.dtype == np.float32 and obs.shape == (env.obs_dim,)
        step = env.step(np.full(env.act_dim, 5.0, np.float32))  # clipped to [-1, 1]
        assert step.obs.dtype == np.float32 and step.obs.shape == (env.obs_dim,)
        assert isinstance(step.reward, float) and np.isfinite(step.reward)
        assert env.physics_state().shape == (env.physics_dim,)
        assert env.task_state is not None and env.task_state.task == task
        assert env.max_episode_steps == 100


@pytest.mark.parametrize("task", FAMILY_TASKS)
def test_same_seed_same_episodes(task: str) -> None:
    def episodes(seed: int) -> np.ndarray:
        with open_task(task, seed=seed) as env:
            first = [env.reset() for _ in range(3)]
            return np.concatenate(first + _rollout(env, 10, np.random.default_rng(0))[1])

    np.testing.assert_array_equal(episodes(3), episodes(3))
    assert not np.array_equal(episodes(3), episodes(4))


REPLAYED = [
    "gym:HalfCheetah-v5",  # observation of qpos and qvel only: re-observed exactly
    "gym:Reacher-v5",  # its reset draws the target into qpos
    pytest.param("dmc:reacher-easy", marks=needs_dmc),  # its reset moves the target's geom
    pytest.param("dmc:swimmer-swimmer6", marks=needs_dmc),  # ... and a light with it
    EXAMPLE,  # its reset moves the target site
]


@pytest.mark.parametrize("task", REPLAYED)
def test_stored_steps_replay_in_a_fresh_task_after_it_moved_on(task: str) -> None:
    camera = task_view(task).camera
    with open_task(task, seed=1) as env, FrameRenderer(env.model, 48, 48, camera) as frames:
        env.reset()
        physics, observations = _rollout(env, 8, np.random.default_rng(1))
        stored = unpack_task_state(pack_task_state(env.task_state))  # as the store keeps it
        env.restore(stored, physics[0])
        first = frames.render(env.data)
        env.restore(stored, physics[-1])
        last = frames.render(env.data)
    with open_task(task, seed=7) as fresh, FrameRenderer(fresh.model, 48, 48, camera) as frames:
        fresh.reset()  # another episode, another target
        fresh.restore(stored, physics[0])
        np.testing.assert_array_equal(frames.render(fresh.data), first)
        fresh.restore(stored, physics[-1])
        np.testing.assert_array_equal(frames.render(fresh.data), last)
        if task in ("gym:HalfCheetah-v5", EXAMPLE):
            for t in (0, 5):
                observed = fresh.observation_at(stored, physics[t], physics[t - 1] if t else None)
                np.testing.assert_array_equal(observed, observations[t])


def test_a_replayed_first_step_renders_as_it_was_shown_live() -> None:
    with open_task(EXAMPLE, seed=2) as env, FrameRenderer(env.model, 48, 48, "above") as frames:
        env.reset()
        live, physics, task_state = frames.render(env.data), env.physics_state(), env.task_state
        assert task_state is not None
        for _ in range(5):
            env.step(np.ones(env.act_dim, np.float32))
        env.reset()
        env.restore(task_state, physics)
        np.testing.assert_array_equal(frames.render(env.data), live)


def test_terminations_are_not_bootstrapped_and_time_limits_truncate() -> None:
    with open_task("gym:Hopper-v5", seed=0, max_episode_steps=1000) as env:
        buffer = ReplayBuffer(BufferSpec(400, env.obs_dim, env.act_dim, env.physics_dim))
        collector, rng = Collector(env, buffer, episode=0), np.random.default_rng(0)
        while collector.episode == 0:
            finished = collector.step(rng.uniform(-1, 1, env.act_dim).astype(np.float32))
        assert finished is not None and finished.length < 1000  # random actions topple a hopper
        last = finished.length - 1
        assert buffer.terminated[last] and not buffer.truncated[last]
        assert not buffer.terminated[:last].any()
    with open_task("gym:Swimmer-v5", seed=0, max_episode_steps=5) as env:  # a swimmer never falls
        env.reset()
        steps = [env.step(np.zeros(env.act_dim, np.float32)) for _ in range(5)]
        assert [s.truncated for s in steps] == [False] * 4 + [True]
        assert not any(s.terminated for s in steps)


def test_actions_in_the_unit_box_map_onto_the_tasks_bounds() -> None:
    with open_task("gym:InvertedPendulum-v5", seed=0) as env:  # its force lies in [-3, 3]
        env.reset()
        env.step(np.array([1.0], np.float32))
        assert env.data.ctrl[0] == pytest.approx(3.0)
        env.step(np.array([-0.5], np.float32))
        assert env.data.ctrl[0] == pytest.approx(-1.5)


@pytest.mark.parametrize("task", ["gym:Hopper-v5", DMC_WALKER])
def test_trial_rewards_leave_the_task_as_it_was(task: str) -> None:
    def next_steps(probe: bool) -> list[tuple[float, np.ndarray]]:
        with open_task(task, seed=0) as env:
            env.reset()
            rng, out = np.random.default_rng(0), []
            for _ in range(4):
                if probe:
                    assert env.rewards_of_actions(rng.uniform(-1, 1, (3, env.act_dim))).shape == (3,)
                step = env.step(np.full(env.act_dim, 0.3, np.float32))
                out.append((step.reward, step.obs))
            return out

    for (r0, o0), (r1, o1) in zip(next_steps(False), next_steps(True), strict=True):
        assert r0 == r1
        np.testing.assert_array_equal(o0, o1)


@pytest.mark.parametrize(
    ("task", "hint"),
    [
        ("gym:HalfCheetah-v9", "gym:HalfCheetah-v5"),
        pytest.param("dmc:walker-wlak", "dmc:walker-walk", marks=needs_dmc),
        pytest.param("dmc:quadruped-escape", "terrain", marks=needs_dmc),
        ("module:no_such_module:Env", "cannot import no_such_module"),
        ("module:examples.two_link_arm", "must name a module and a factory"),
        ("module:examples.two_link_arm:Missing", "no class or function 'Missing'"),
        ("module:json:dumps", "failed to build its environment"),  # dumps() needs an argument
        ("module:gymnasium.envs.classic_control:CartPoleEnv", "is not a MuJoCo environment"),
        ("atari:Pong", "unknown task family 'atari'"),
        ("door-clsoe-v3", "door-close-v3"),
    ],
)
def test_bad_task_names_say_what_to_give(task: str, hint: str) -> None:
    with pytest.raises(UnknownTaskError, match=hint):
        check_task(task)
    with pytest.raises(UnknownTaskError, match=hint):
        open_task(task, seed=0)


def test_views_come_from_the_assets_the_family_or_the_users_class() -> None:
    assert task_view("gym:HalfCheetah-v5").camera == "track"
    assert task_view("gym:Reacher-v5").camera == "free"
    assert task_view("dmc:walker-walk").instruction == "Which walker walks forward better?"
    unlisted = task_view("gym:HumanoidStandup-v4")
    assert (unlisted.camera, unlisted.instruction) == (
        "default",
        "Which robot does the HumanoidStandup task better?",
    )
    own = task_view(EXAMPLE)
    assert (own.camera, own.instruction) == ("above", "Which arm reaches the red target better?")


def test_summaries_of_a_task_without_success_show_return() -> None:
    returns = {"eval/return": {100: 10.0, 200: 20.0, 300: 30.0}}
    result = CellResult(Cell("gym:Hopper-v5", "sac", "rune", 100, 0), True, returns)
    assert result.final is not None and result.final.ret == pytest.approx(20.0)
    assert "| gym:Hopper-v5 | 100 | PEBBLE + RUNE | – | – | 20 ± 0 | 1/1 |" in summary_table([result])
    assert "| gym:Hopper-v5 | PEBBLE + RUNE | no success flag |" in smallest_budgets([result])


def test_the_curves_of_a_task_without_success_are_its_return_alone(tmp_path: Path) -> None:
    returns = {"eval/return": {100: 10.0, 200: 20.0, 300: 30.0}}
    hopper = CellResult(Cell("gym:Hopper-v5", "sac", "rune", 100, 0), True, returns)
    success = {**returns, "eval/success_rate": {100: 1.0}}
    door = CellResult(Cell("door-close-v3", "sac", "rune", 100, 0), True, success)
    paths = plot_curves([hopper, door], tmp_path)
    assert [p.name for p in paths] == ["gym-Hopper-v5-f100.png", "door-close-v3-f100.png"]  # no colon
    widths = [int.from_bytes(p.read_bytes()[16:20], "big") for p in paths]  # the PNG header's width
    assert widths[0] * 2 == widths[1]  # one panel where MetaWorld's task has two


TINY = [
    "--teacher", "oracle", "--feedback", "20", "--steps", "400", "--seed-steps", "100",
    "--unsup-steps", "100", "--session-interval", "100", "--session-size", "10", "--segment-length", "10",
    "--max-episode-steps", "50", "--eval-every", "200", "--eval-episodes", "1", "--checkpoint-every", "400",
    "--sac.hidden", "32", "--sac.batch-size", "64", "--ensemble-size", "2", "--no-progress", "--threads", "1",
    "--epic-samples", "50",
]  # fmt: skip


@pytest.fixture
def rune(rune_cli: Callable[..., Any]) -> Callable[..., str]:
    """`rune ARGS` in this process: what it printed, once it has ended well."""

    def run(*args: str) -> str:
        ran = rune_cli(*args)
        assert ran.returncode == 0, ran.stderr
        return ran.stdout

    return run


def test_ones_own_robot_trains_headless_exports_and_renders(rune: Callable[..., str], tmp_path: Path) -> None:
    run = tmp_path / "arm"
    rune("train", "--task", EXAMPLE, *TINY, "--run-dir", str(run))
    metrics = (run / "metrics.csv").read_text()
    assert "eval/success_rate" in metrics and "reward/accuracy" in metrics  # the example reports success
    assert "wrote 20 labelled pairs" in rune("export", str(run), "--out", str(tmp_path / "arm.npz"))
    with np.load(tmp_path / "arm.npz") as labels:
        assert labels["obs0"].shape == (20, 10, 8) and json.loads(str(labels["meta"]))["task"] == EXAMPLE
        assert np.isfinite(labels["true_return0"]).all()
    assert "wrote query 1" in rune("render", str(run), "--out", str(tmp_path / "q.gif"), "--query", "1")
    assert (tmp_path / "q.gif").stat().st_size > 1000


@pytest.mark.parametrize("task", ["gym:Hopper-v5", DMC_WALKER])
def test_a_family_without_success_trains_exports_renders_and_shows_return(
    task: str, rune: Callable[..., str], tmp_path: Path
) -> None:
    run, small = tmp_path / "run", ["--width", "64", "--height", "64"]
    rune("train", "--task", task, *TINY, "--run-dir", str(run))
    names = {line.split(",")[1] for line in (run / "metrics.csv").read_text().splitlines()[1:]}
    assert {"eval/return", "train/return", "reward/accuracy"} <= names
    assert not names & {"eval/success_rate", "train/success"}  # no success flag: return stands for it
    rune("export", str(run), "--out", str(tmp_path / "labels.npz"))
    with np.load(tmp_path / "labels.npz") as labels:
        assert len(labels["label"]) == 20 and json.loads(str(labels["meta"]))["task"] == task
    assert "wrote query 1" in rune(
        "render", str(run), "--out", str(tmp_path / "q.gif"), "--query", "1", *small
    )
    played = rune("play", str(run), "--out", str(tmp_path / "p.gif"), "--episodes", "1", *small)
    assert "mean return" in played and "success" not in played.replace(str(tmp_path), "")


def test_the_apps_evaluation_clip_says_return_for_a_task_without_success() -> None:
    from app.clips import parse_eval_event

    assert parse_eval_event("5 1200 return 35.7") == (5, 1200, "returned 35.7")
    assert parse_eval_event("5 1200 solved") == (5, 1200, "solved the task")
    assert parse_eval_event("5 1200 not solved") == (5, 1200, "did not solve the task")


def test_the_new_run_form_offers_every_family_and_takes_their_tasks() -> None:
    from app.runs import FormError, family_title, form_families, new_run_config
    from rune.config import TrainConfig

    families = form_families()
    assert [f.title for f in families] == [
        "MetaWorld v3", "Gymnasium MuJoCo", "DeepMind Control Suite", "Your own MuJoCo environment",
    ]  # fmt: skip
    assert "gym:HalfCheetah-v5" in families[1].names and families[3].example.startswith("module:")
    assert family_title("gym:Hopper-v5") == "Gymnasium MuJoCo" and family_title("reach-v3") == "MetaWorld v3"
    config = new_run_config(TrainConfig(), " gym:Hopper-v5 ", "rune", 100, 0.05, 1e-5)
    assert config.task == "gym:Hopper-v5" and config.resolved_run_dir().name == "gym-Hopper-v5-rune-s0"
    with pytest.raises(FormError, match="Did you mean gym:Hopper-v5"):
        new_run_config(TrainConfig(), "gym:Hoper-v5", "rune", 100, 0.05, 1e-5)


@needs_dmc
def test_a_dmc_task_opened_without_a_gl_backend_set_uses_egl_quietly() -> None:
    environ = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    code = "import os; from rune.families import open_task; open_task('dmc:walker-walk', 0)\n"
    code += "print(os.environ['MUJOCO_GL'])"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=environ, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "egl" and "GLFW" not in result.stderr  # no display to warn about
