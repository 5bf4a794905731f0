import numpy as np
import torch

from rune.buffer import BufferSpec, ReplayBuffer
from rune.types import TaskState


def _task_state() -> TaskState:
    return TaskState("door-close-v3", 0, np.zeros((2, 3)), np.zeros((2, 4)), np.zeros((1, 3)), np.zeros(3))


def _filled(capacity: int, n: int, episode_length: int = 7) -> ReplayBuffer:
    buffer = ReplayBuffer(BufferSpec(capacity, obs_dim=3, act_dim=2, physics_dim=4))
    rng = np.random.default_rng(0)
    for t in range(n):
        episode, step = divmod(t, episode_length)
        if step == 0:
            buffer.add_task_state(episode, _task_state())
        obs = rng.normal(size=3).astype(np.float32)
        buffer.add(obs, rng.normal(size=2), obs + 1, float(t), False, step == episode_length - 1,
                   rng.normal(size=4), episode, step)  # fmt: skip
    return buffer


def _reward_fn(obs: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return obs.sum(1) * act[:, 0], np.abs(obs[:, 0] - act[:, 1])


def test_relabel_matches_a_naive_loop_after_the_ring_wraps() -> None:
    buffer = _filled(capacity=50, n=137)
    assert buffer.size == 50 and buffer.cursor == 137 % 50
    buffer.relabel(_reward_fn, version=1, chunk=8)
    for i in range(buffer.size):
        ext, intr = _reward_fn(buffer.obs[i : i + 1], buffer.act[i : i + 1])
        assert np.isclose(buffer.ext_reward[i], ext[0]) and np.isclose(buffer.int_reward[i], intr[0])


def test_label_new_labels_exactly_the_transitions_added_since_across_the_wrap() -> None:
    buffer = _filled(capacity=50, n=40)
    assert (buffer.reward_version[: buffer.size] == ReplayBuffer.UNLABELLED).all()
    buffer.relabel(_reward_fn, version=1)
    assert (buffer.reward_version[: buffer.size] == 1).all()
    rng = np.random.default_rng(1)
    for t in range(23):  # wraps the ring: slots 40..49 then 0..12
        obs = rng.normal(size=3)
        buffer.add(obs, rng.normal(size=2), obs, 0.0, False, False, np.zeros(4), 99, t)
    new = buffer.newest_slots(23)
    np.testing.assert_array_equal(new, (40 + np.arange(23)) % 50)
    assert (buffer.reward_version[new] == ReplayBuffer.UNLABELLED).all()
    assert buffer.label_new(_reward_fn, version=2) == 23
    ext, intr = _reward_fn(buffer.obs[new], buffer.act[new])
    np.testing.assert_allclose(buffer.ext_reward[new], ext)
    np.testing.assert_allclose(buffer.int_reward[new], intr)
    assert (buffer.reward_version[new] == 2).all()
    old = np.setdiff1d(np.arange(50), new)
    assert (buffer.reward_version[old] == 1).all()
    assert buffer.label_new(_reward_fn, version=3) == 0


def test_segment_starts_stay_within_one_episode_across_the_wrap() -> None:
    buffer = _filled(capacity=50, n=137)
    starts = buffer.segment_starts(length=5, last_episodes=100)
    assert len(starts) > 0
    for start in starts:
        segment = buffer.segment(int(start), 5)
        idx = (start + np.arange(5)) % 50
        assert len(set(buffer.episode[idx])) == 1
        np.testing.assert_array_equal(np.diff(buffer.step[idx]), 1)
        np.testing.assert_array_equal(segment.obs, buffer.obs[idx])
    # the oldest surviving transitions start mid-episode; no segment may straddle the seam
    assert buffer.cursor not in {(int(s) + k) % 50 for s in starts for k in range(1, 5)}


def test_recent_episode_window_limits_candidates() -> None:
    buffer = _filled(capacity=200, n=140)
    starts = buffer.segment_starts(length=3, last_episodes=2)
    assert set(buffer.episode[starts]) == {18, 19}


def test_sample_returns_tensors_of_the_batch_size() -> None:
    buffer = _filled(capacity=50, n=30)
    batch = buffer.sample(16, np.random.default_rng(0), torch.device("cpu"))
    assert batch.obs.shape == (16, 3) and batch.act.shape == (16, 2) and batch.not_done.shape == (16,)
    assert batch.obs.dtype == torch.float32


def test_sample_can_carry_the_task_reward_instead_of_the_learned_one() -> None:
    buffer = _filled(capacity=50, n=30)  # slot t holds true reward t
    buffer.relabel(_reward_fn, version=1)
    batch = buffer.sample(16, np.random.default_rng(0), torch.device("cpu"), task_reward=True)
    slots = batch.ext_reward.numpy().astype(int)
    np.testing.assert_array_equal(batch.obs.numpy(), buffer.obs[slots])
    learned = buffer.sample(16, np.random.default_rng(0), torch.device("cpu"))
    np.testing.assert_array_equal(learned.ext_reward.numpy(), buffer.ext_reward[slots])


def test_save_and_load_round_trip(tmp_path) -> None:
    buffer = _filled(capacity=50, n=137)
    buffer.save(tmp_path / "buffer.npz")
    loaded = ReplayBuffer(buffer.spec)
    loaded.load(tmp_path / "buffer.npz")
    assert (loaded.cursor, loaded.size, loaded.total_added) == (
        buffer.cursor,
        buffer.size,
        buffer.total_added,
    )
    for name in ReplayBuffer.FIELDS:
        np.testing.assert_array_equal(getattr(loaded, name), getattr(buffer, name))
    assert sorted(loaded.task_states) == sorted(buffer.task_states)


def test_a_million_metaworld_transitions_fit_in_one_gigabyte() -> None:
    buffer = ReplayBuffer(BufferSpec(1_000_000, obs_dim=39, act_dim=4, physics_dim=21))
    assert sum(getattr(buffer, name).nbytes for name in ReplayBuffer.FIELDS) < 1e9
