"""What leaves a run, used outside the app: the reward file, the gymnasium wrapper, the policy file
and its clip, and the README's examples of each, all on one tiny real run of door-close-v3.

Nothing a user loads from these files goes through pickle: the tests that load them make
`torch.load` (the only pickle reader on the way) fail.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import pickle
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import metaworld  # noqa: F401 (registers the Meta-World gymnasium environments)
import numpy as np
import pytest
import torch

from app.cli import main
from rune import metrics
from rune.collect import evaluate
from rune.config import TeacherConfig, TrainConfig
from rune.dataset import export_dataset
from rune.envs import MetaWorldEnv
from rune.experiment import read_metrics
from rune.offline import export_reward, load_reward, read_reward, save_reward
from rune.policy import export_policy, load_policy, policy_from_run, policy_of_run, save_policy
from rune.render.clips import clip_format
from rune.render.play import EVAL_SEED_OFFSET, EpisodeResult, caption, play_frames
from rune.render.views import task_view
from rune.reward_model import RewardEnsemble
from rune.sac import SAC, SACConfig
from rune.store import Store
from rune.train import run_training
from rune.trained import TrainedRunError, read_trained_run
from rune.weights import METADATA_KEY, WeightsFileError
from rune.wrappers import LearnedReward, SizeMismatchError
from teachers import labeller_for

TASK = "door-close-v3"
TINY = TrainConfig(
    task=TASK, teacher=TeacherConfig("oracle"), feedback=10, steps=450, seed_steps=200, unsup_steps=200,
    session_size=10, segment_length=10, max_episode_steps=100, eval_every=10_000, eval_episodes=1,
    checkpoint_every=10_000, ensemble_size=2, epic_samples=0, progress=False, threads=1,
    sac=SACConfig(hidden=32, batch_size=64, obs_norm=True),
)  # fmt: skip
"""One session of ten labels at step 400, then 50 SAC steps on the learned reward; observations
standardised, so the policy file carries normalisation statistics."""


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory holding the tiny run at runs/door-close-v3-rune-s0, as the README names it."""
    root = tmp_path_factory.mktemp("taught")
    run_training(dataclasses.replace(TINY, run_dir=root / "runs" / f"{TASK}-rune-s0"), labeller_for)
    return root


@pytest.fixture
def run_dir(workdir: Path) -> Path:
    return workdir / "runs" / f"{TASK}-rune-s0"


@contextlib.contextmanager
def no_pickle() -> Iterator[None]:
    """Make every pickle reader on the way fail (torch's, and the standard library's), so what runs
    inside passes only if nothing it loads is a pickle."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("a pickle reader was called")

    with pytest.MonkeyPatch.context() as patch:
        for module, name in ((torch, "load"), (pickle, "load"), (pickle, "loads")):
            patch.setattr(module, name, refuse)
        yield


def _checkpoint(run_dir: Path) -> dict:
    state: dict = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=True)
    return state


def _cli(*args: str) -> int:
    """`rune ARGS` in this process; its exit status."""
    with pytest.raises(SystemExit) as exit_:
        main([*args])
    return int(exit_.value.code or 0)


def _steps(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    return rng.standard_normal((n, 39)).astype(np.float32), rng.uniform(-1, 1, (n, 4)).astype(np.float32)


# The reward file.


def test_a_runs_reward_file_predicts_as_its_checkpoint_and_says_where_it_came_from(
    run_dir: Path, tmp_path: Path
) -> None:
    checkpoint = _checkpoint(run_dir)
    info = export_reward(run_dir, tmp_path / "reward.safetensors")
    original = RewardEnsemble(39, 4, n_members=2)
    original.load_state_dict(checkpoint["ensemble"])
    with no_pickle():
        ensemble, read = read_reward(tmp_path / "reward.safetensors")
    obs, act = _steps(np.random.default_rng(0), 64)
    np.testing.assert_array_equal(ensemble.predict(obs, act), original.predict(obs, act))
    assert read == info
    assert (info.source, info.task, info.goals, info.labels, info.env_step) == ("run", TASK, "paper", 10, 450)
    assert (info.obs_dim, info.act_dim, info.n_members) == (39, 4, 2)
    assert info.train_accuracy is not None and 0 <= info.train_accuracy <= 1


def test_a_reward_file_is_plain_safetensors_with_a_json_record(run_dir: Path, tmp_path: Path) -> None:
    from safetensors import safe_open

    export_reward(run_dir, tmp_path / "reward.safetensors")
    with safe_open(str(tmp_path / "reward.safetensors"), "np") as file:
        record = json.loads(file.metadata()["rune"])
        shapes = {name: file.get_tensor(name).shape for name in file.keys()}  # noqa: SIM118
    assert record["format"] == "rune-reward" and record["format_version"] == 1
    assert record["obs_dim"] == 39 and record["n_layers"] == 3 and "tanh" in record["model"]
    assert shapes["weights.0"] == (2, 43, 256) and shapes["biases.3"] == (2, 1, 1)


def test_fit_reward_writes_a_reward_file_with_its_held_out_accuracy(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    export_dataset(run_dir, tmp_path / "labels.parquet")
    out = tmp_path / "fitted.safetensors"
    with no_pickle():
        assert _cli("fit-reward", str(tmp_path / "labels.parquet"), "--out", str(out), "--epochs", "5") == 0
        ensemble, info = read_reward(out)
    assert f"wrote {out}" in capsys.readouterr().out
    assert (info.source, info.task, info.segment_length, info.labels) == ("fit-reward", TASK, 10, 9)
    assert info.holdout_accuracy in (0.0, 1.0)  # one held-out pair
    assert ensemble.n_members == 3


def test_an_observation_only_reward_file_round_trips_and_says_it_reads_no_action(tmp_path: Path) -> None:
    ensemble = RewardEnsemble(39, 4, n_members=2, generator=torch.Generator().manual_seed(3), actions=False)
    save_reward(ensemble, tmp_path / "reward.safetensors")
    with no_pickle():
        loaded, info = read_reward(tmp_path / "reward.safetensors")
    obs, act = _steps(np.random.default_rng(2), 16)
    np.testing.assert_array_equal(loaded.predict(obs, act), ensemble.predict(obs, act))
    assert not info.actions and not loaded.actions and (info.obs_dim, info.act_dim) == (39, 4)


def test_an_older_pt_reward_file_still_loads(tmp_path: Path) -> None:
    ensemble = RewardEnsemble(39, 4, n_members=2, generator=torch.Generator().manual_seed(3))
    sizes = {"obs_dim": 39, "act_dim": 4, "n_members": 2}  # what save_reward wrote before safetensors
    torch.save({"sizes": sizes, "state": ensemble.state_dict()}, tmp_path / "reward.pt")
    loaded, info = read_reward(tmp_path / "reward.pt")
    obs, act = _steps(np.random.default_rng(1), 16)
    np.testing.assert_array_equal(loaded.predict(obs, act), ensemble.predict(obs, act))
    assert info.source == "pt" and info.task is None
    assert load_reward(tmp_path / "reward.pt").n_members == 2


def test_reward_files_refuse_what_they_cannot_be(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    export_policy(run_dir, tmp_path / "policy.safetensors")
    with pytest.raises(WeightsFileError, match="is a rune-policy file, not a rune-reward file"):
        read_reward(tmp_path / "policy.safetensors")
    from safetensors.torch import save_file

    save_file({"weights.0": torch.zeros(2, 43, 8)}, tmp_path / "bare.safetensors")  # no record
    with pytest.raises(WeightsFileError, match="no rune record"):
        read_reward(tmp_path / "bare.safetensors")
    (tmp_path / "noise.safetensors").write_bytes(b"\x02\x00\x00\x00\x00\x00\x00\x00{")
    with pytest.raises(WeightsFileError, match="is not a safetensors file"):
        read_reward(tmp_path / "noise.safetensors")
    assert _cli("export", str(run_dir), "--reward", str(tmp_path / "reward.pt")) == 1
    assert "name the reward file reward.safetensors" in capsys.readouterr().err
    assert not (tmp_path / "reward.pt").exists()
    assert _cli("export", str(run_dir)) == 2  # nothing asked for
    assert "give --out LABELS, --reward FILE or --policy FILE" in capsys.readouterr().err


def test_a_run_before_its_first_labels_has_no_reward_to_export(tmp_path: Path) -> None:
    early = dataclasses.replace(TINY, steps=250, run_dir=tmp_path / "early")  # ends before the session
    run_training(early, labeller_for)
    with pytest.raises(TrainedRunError, match="has not been trained yet"):
        export_reward(tmp_path / "early", tmp_path / "reward.safetensors")
    (tmp_path / "early" / "checkpoint.pt").unlink()
    with pytest.raises(TrainedRunError, match="has no checkpoint yet"):
        export_policy(tmp_path / "early", tmp_path / "policy.safetensors")
    assert not list(tmp_path.glob("*.safetensors"))


# The gymnasium wrapper.


def _door(seed: int = 0) -> gym.Env:
    return gym.make("Meta-World/goal_hidden", env_name=TASK, seed=seed)


@pytest.fixture
def reward_file(run_dir: Path, tmp_path: Path) -> Path:
    export_reward(run_dir, tmp_path / "reward.safetensors")
    return tmp_path / "reward.safetensors"


def test_learned_reward_replaces_each_reward_and_keeps_the_true_one(reward_file: Path) -> None:
    ensemble = load_reward(reward_file)
    with no_pickle():
        wrapped = LearnedReward(_door(), reward_file, bonus=0.5)
    plain = _door()
    obs, _ = wrapped.reset(seed=1)
    plain.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(20):
        action = rng.uniform(-1, 1, 4).astype(np.float32)
        next_obs, reward, _, _, info = wrapped.step(action)
        _, true_reward, _, _, _ = plain.step(action)
        mean, std = ensemble.predict(np.asarray(obs, np.float32)[None], action[None])
        assert reward == pytest.approx(float(mean[0] + 0.5 * std[0]), abs=1e-6)
        assert (info["reward_mean"], info["reward_std"]) == pytest.approx((mean[0], std[0]), abs=1e-6)
        assert info["true_reward"] == true_reward
        obs = next_obs


def test_learned_reward_refuses_an_environment_of_other_sizes(reward_file: Path) -> None:
    with pytest.raises(SizeMismatchError, match=r"size 39 and actions of size 4.*observations \(3,\)"):
        LearnedReward(gym.make("Pendulum-v1"), reward_file)
    with pytest.raises(gym.error.ResetNeeded):
        LearnedReward(_door(), reward_file).step(np.zeros(4, np.float32))


def _vector_rewards(envs: gym.vector.VectorEnv, reward_file: Path, steps: int) -> np.ndarray:
    """Rewards of `steps` seeded random steps, each checked against the ensemble on the previous
    observation and the action (0 on the steps where an episode that had ended is reset)."""
    ensemble, rng = load_reward(reward_file), np.random.default_rng(0)
    obs, _ = envs.reset(seed=0)
    ended = np.zeros(envs.num_envs, bool)
    rewards = []
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (envs.num_envs, 4)).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = envs.step(actions)
        mean, _ = ensemble.predict(np.asarray(obs, np.float32), actions)
        np.testing.assert_allclose(reward, np.where(ended, 0.0, mean), atol=1e-6)
        obs, ended = next_obs, terminated | truncated
        rewards.append(reward)
    envs.close()
    return np.asarray(rewards)


def test_learned_reward_runs_in_sync_and_async_vector_environments(reward_file: Path) -> None:
    def make(seed: int) -> gym.Env:
        # Five-step episodes: the vector environment resets each copy within the test.
        return LearnedReward(gym.wrappers.TimeLimit(_door(seed), 5), str(reward_file))

    fns = [lambda: make(0), lambda: make(1)]
    in_process = _vector_rewards(gym.vector.SyncVectorEnv(fns), reward_file, 12)
    in_workers = _vector_rewards(gym.vector.AsyncVectorEnv(fns), reward_file, 12)
    np.testing.assert_allclose(in_process, in_workers, atol=1e-6)
    assert (in_process == 0).sum() == 2 * 2  # steps 6 and 12 of each copy reset it


# The policy file and its clip.


def _agent(run_dir: Path) -> SAC:
    state = _checkpoint(run_dir)["agent"]
    agent = SAC(39, 4, TINY.sac, torch.device("cpu"), seed=0)
    agent.load_state_dict(state)
    return agent


def _observations(run_dir: Path) -> np.ndarray:
    """Observations the run saw: those of its labelled segments, (N, 39)."""
    with Store.open(run_dir, create=False) as store:
        queries = [lq.query for lq in store.labelled_queries(store.runs()[0].id)]
        return np.concatenate([store.get_segment(q.segment0_id).obs for q in queries])


def test_an_exported_policy_acts_as_the_runs_agent(run_dir: Path, tmp_path: Path) -> None:
    agent = _agent(run_dir)
    info = export_policy(run_dir, tmp_path / "policy.safetensors")
    assert info.obs_norm and (info.hidden, info.n_hidden_layers, info.env_step) == (32, 3, 450)
    with no_pickle():
        policy = load_policy(tmp_path / "policy.safetensors")
        sampled = load_policy(tmp_path / "policy.safetensors", False, np.random.default_rng(0))
        again = load_policy(tmp_path / "policy.safetensors", False, np.random.default_rng(0))
    obs = _observations(run_dir)
    expected = agent.act(torch.from_numpy(obs), deterministic=True).numpy()
    np.testing.assert_array_equal(policy(obs), expected)
    single = agent.act(torch.from_numpy(obs[0]), deterministic=True).numpy()  # a batch of one sums otherwise
    np.testing.assert_array_equal(policy(obs[0]), single)
    draws = sampled(obs)
    np.testing.assert_array_equal(draws, again(obs))
    assert np.abs(draws).max() <= 1 and not np.allclose(draws, expected)


def test_an_actor_with_batch_renorm_and_a_clipped_log_std_exports_both_and_acts_as_the_runs(
    run_dir: Path, tmp_path: Path
) -> None:
    sac = SACConfig(
        critic="crossq", actor_norm="batch-renorm", hidden=32, batch_size=64, critic_lr=1e-3, actor_lr=1e-3,
        adam_betas=(0.5, 0.999), policy_delay=3, log_std_bound="clip", log_std_min=-20.0, init="linear",
    )  # fmt: skip
    run = tmp_path / "run"
    run_training(dataclasses.replace(TINY, sac=sac, run_dir=run), labeller_for)
    agent = SAC(39, 4, sac, torch.device("cpu"), seed=0)
    agent.load_state_dict(_checkpoint(run)["agent"])
    info = export_policy(run, tmp_path / "policy.safetensors")
    sizes = (info.hidden, info.n_hidden_layers)
    assert (info.actor_norm, info.log_std_bound, *sizes) == ("batch-renorm", "clip", 32, 3)
    with no_pickle():
        policy = load_policy(tmp_path / "policy.safetensors")
    obs = _observations(run)
    np.testing.assert_array_equal(policy(obs), agent.act(torch.from_numpy(obs), deterministic=True).numpy())
    # A sampling user draws from the run's distribution: its log std clipped, not squashed.
    x = torch.from_numpy(obs)
    for mine, theirs in zip(policy.actor.distribution(x), agent.actor.distribution(x), strict=True):
        torch.testing.assert_close(mine, theirs, rtol=0, atol=0)
    record = _record(tmp_path / "policy.safetensors")
    assert record["format_version"] == 3 and "running_mean" in record["model"] and "clip(u" in record["model"]
    # Each file is written at the oldest version that describes it, so older rune reads what it can.
    tensors, _ = policy_from_run(read_trained_run(run))
    save_policy(tmp_path / "squashed.safetensors", tensors, dataclasses.replace(info, log_std_bound="tanh"))
    assert _record(tmp_path / "squashed.safetensors")["format_version"] == 2
    export_policy(run_dir, tmp_path / "plain.safetensors")
    assert _record(tmp_path / "plain.safetensors")["format_version"] == 1


def _record(path: Path) -> dict:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as file:
        record: dict = json.loads(file.metadata()[METADATA_KEY])
    return record


def test_policy_files_refuse_what_they_cannot_do(run_dir: Path, reward_file: Path, tmp_path: Path) -> None:
    with pytest.raises(WeightsFileError, match="is a rune-reward file, not a rune-policy file"):
        load_policy(reward_file)
    export_policy(run_dir, tmp_path / "policy.safetensors")
    with pytest.raises(ValueError, match="needs rng"):
        load_policy(tmp_path / "policy.safetensors", deterministic=False)
    with pytest.raises(ValueError, match=r"observations of shape \(39,\)"):
        load_policy(tmp_path / "policy.safetensors")(np.zeros(12))


def _play(run_dir: Path, episodes: int) -> tuple[list[np.ndarray], list[EpisodeResult]]:
    """Frames and results of `episodes` of the run's policy, on its evaluation environment's seed."""
    from rune.render.frames import FrameRenderer

    results: list[EpisodeResult] = []
    policy = policy_of_run(read_trained_run(run_dir))
    env = MetaWorldEnv(TASK, TINY.seed + EVAL_SEED_OFFSET, TINY.max_episode_steps)
    with env, FrameRenderer(env.model, 64, 64, task_view(TASK).camera) as renderer:
        frames = list(play_frames(policy, env, renderer, episodes, results))
    return frames, results


def test_play_shows_the_episodes_the_runs_evaluation_would(run_dir: Path) -> None:
    frames, results = _play(run_dir, 2)
    assert len(frames) == 2 * (TINY.max_episode_steps + 1)  # each episode's first state, then every step
    with MetaWorldEnv(TASK, TINY.seed + EVAL_SEED_OFFSET, TINY.max_episode_steps) as env:
        evaluation = evaluate(_agent(run_dir), env, 2)
    assert np.mean([r.true_return for r in results]) == pytest.approx(evaluation.mean_return)
    assert np.mean([r.success for r in results]) == evaluation.success_rate
    assert [r.steps for r in results] == [TINY.max_episode_steps] * 2
    blank = np.zeros((224, 224, 3), np.uint8)
    caption(blank, ["episode 10/10", "return -123.5", "success"])
    assert (blank[4:18] == 255).any() and (blank[24:38] == 255).any() and (blank[44:58] == 255).any()


def test_rune_play_writes_a_clip_and_its_episodes(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "play.mp4"
    args = ("--out", str(out), "--episodes", "2", "--width", "64", "--height", "64")
    assert _cli("play", str(run_dir), *args) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("episode 1: return ") and len(lines) == 3
    assert re.fullmatch(rf"wrote 2 episodes \([0-2] solved\) to {re.escape(str(out))}", lines[-1])
    assert clip_format(out.read_bytes()) == "mp4"
    export_policy(run_dir, tmp_path / "policy.safetensors")
    assert _cli("play", "--policy", str(tmp_path / "policy.safetensors"), *args, "--sampled") == 0
    assert _cli("play", str(run_dir), "--policy", str(tmp_path / "policy.safetensors")) == 2
    assert "not both" in capsys.readouterr().err


# The README's examples, as written, at this run's scale.

SECTION = "## Using what you taught"
SCALE = {
    "total_timesteps=100_000": "total_timesteps=300",
    "--episodes 3": "--episodes 1 --width 64 --height 64",
}
"""What the test changes in the README's examples so that they run in seconds: nothing else."""
OPTIONAL = ("stable_baselines3", "datasets")
"""Libraries of the optional extras (`bench`, `datasets`): a block that imports one that is not
installed is left out."""


def _readme_blocks() -> list[tuple[str, str]]:
    """The section's fenced code blocks, (language, code), in order, scaled down by `SCALE`."""
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    section = readme.split(f"\n{SECTION}\n", 1)[1].split("\n## ", 1)[0]
    for old in SCALE:
        assert old in section, f"the README no longer says {old!r}: update SCALE"
    for old, new in SCALE.items():
        section = section.replace(old, new)
    return re.findall(r"```(bash|python)\n(.*?)```", section, flags=re.DOTALL)


def _imports(code: str, module: str) -> bool:
    return re.search(rf"^(from|import) {module}\b", code, flags=re.MULTILINE) is not None


def test_the_readme_examples_run(workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.util
    import shlex

    monkeypatch.chdir(workdir)  # where the README's runs/door-close-v3-rune-s0 is
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    if importlib.util.find_spec("datasets") is not None:
        import datasets.config  # its cache, in this test's directory rather than the user's

        monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", workdir / "hf")
    blocks = _readme_blocks()
    assert [language for language, _ in blocks].count("bash") >= 3 and len(blocks) >= 6
    for language, code in blocks:
        if language == "bash":
            for line in code.splitlines():
                command = shlex.split(line, comments=True)
                assert command and command[0] == ".venv/bin/rune", line
                assert _cli(*command[1:]) == 0, line
        elif not any(_imports(code, name) and importlib.util.find_spec(name) is None for name in OPTIONAL):
            exec(compile(code, "README.md", "exec"), {"__name__": "readme"})
    for name in ("labels.parquet", "reward.safetensors", "fitted.safetensors", "policy.safetensors"):
        assert (workdir / name).is_file(), name
    assert clip_format((workdir / "play.mp4").read_bytes()) == "mp4"


def test_reward_along_episodes_plays_the_runs_evaluation_and_sums_each_reward(run_dir: Path) -> None:
    import subprocess
    import sys

    script = Path(__file__).parents[1] / "bench" / "reward_along_episodes.py"
    result = subprocess.run(
        [sys.executable, str(script), str(run_dir), str(run_dir), "--episodes", "1"],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    rows = [row.split(" | ") for row in result.stdout.splitlines() if row.startswith(f"| {run_dir.name} |")]
    assert len(rows) == 2 and rows[0] == rows[1]  # one policy twice, on the same placements
    true_return, reward, same_reward = float(rows[0][2]), float(rows[0][4]), float(rows[0][5].rstrip(" |"))
    (evaluated,) = read_metrics(run_dir / "metrics.csv")[metrics.EVAL_RETURN].values()
    assert true_return == pytest.approx(evaluated, abs=0.5)  # the run's own final evaluation episode
    assert reward == same_reward and np.isfinite(reward)


def _bench(name: str) -> Any:
    """A bench script, imported as a module."""
    import importlib.util
    import sys

    bench = Path(__file__).parents[1] / "bench"
    if str(bench) not in sys.path:
        sys.path.insert(0, str(bench))  # a bench script imports its neighbours as a script does
    spec = importlib.util.spec_from_file_location(name, bench / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # where its dataclasses look their annotations up
    spec.loader.exec_module(module)
    return module


def test_refit_scores_a_reward_by_how_it_ranks_episodes_as_the_true_return_does() -> None:
    refit = _bench("refit_run_labels")
    rng = np.random.default_rng(0)
    returns, solved = [10.0, 40.0, 20.0, 30.0], [False, True, False, True]
    episodes = [
        refit.Episode(np.full((5, 39), r, np.float32), rng.uniform(-1, 1, (5, 4)), r, s)
        for r, s in zip(returns, solved, strict=True)
    ]
    assert refit.score(lambda o, a: o[:, 0], episodes) == (pytest.approx(1.0), 1.0)
    assert refit.score(lambda o, a: -o[:, 0], episodes) == (pytest.approx(-1.0), 0.0)
    ranked = refit.score(lambda o, a: np.where(o[:, 0] == 20.0, 100.0, o[:, 0]), episodes)
    assert ranked == (pytest.approx(0.4), 0.5)  # the 20 summed highest: ranks 0 2 3 1 against 0 3 1 2


def test_refit_run_labels_scores_the_runs_own_reward_and_both_refits(run_dir: Path) -> None:
    import subprocess
    import sys

    script = Path(__file__).parents[1] / "bench" / "refit_run_labels.py"
    result = subprocess.run(
        [sys.executable, str(script), str(run_dir), "--episodes", "1", "--fits", "1", "--epochs", "2"],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    name = f"| {run_dir.parents[1].name}/{run_dir.name} |"
    rows = [row.split(" | ") for row in result.stdout.splitlines() if row.startswith(name)]
    assert [row[3] for row in rows] == ["the run's own (obs, act)", "refit (obs, act)", "refit (obs)"]
    assert all(row[1] == "10" for row in rows)  # the tiny run's labels
