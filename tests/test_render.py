"""Off-screen rendering through real MetaWorld and EGL at 64x64: replay, orientation, clips, cache, CLI."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest

from rune.envs import MetaWorldEnv, task_names
from rune.render import (
    ClipCache,
    FrameRenderer,
    PairLayout,
    RenderError,
    SegmentRenderer,
    active_backend,
    clip_format,
    compose_pair,
    encode_pair,
    render_main,
    render_pair_clip,
    render_segment_clip,
    select_backend,
    task_view,
)
from rune.render import clips as clips_module
from rune.render.backend import import_mujoco
from rune.render.captions import text_mask
from rune.render.views import TASKS_JSON
from rune.store import NewQuery, Store
from rune.types import Segment

TASK = "door-close-v3"
CAMERA = "corner3"
SIZE = 64
REPO = Path(__file__).resolve().parents[1]


def rollout(env: MetaWorldEnv, steps: int, seed: int, live: bool = False) -> tuple[Segment, list[np.ndarray]]:
    """Random actions from a fresh episode: the physics before each action, and each live frame if asked."""
    rng = np.random.default_rng(seed)
    frames: list[np.ndarray] = []
    obs, physics, actions, rewards = [env.reset()], [], [], []
    with contextlib.ExitStack() as stack:
        renderer = stack.enter_context(FrameRenderer(env.model, SIZE, SIZE, CAMERA)) if live else None
        for _ in range(steps):
            physics.append(env.physics_state())
            if renderer is not None:
                frames.append(renderer.render(env.data))
            actions.append(rng.uniform(-1, 1, env.act_dim).astype(np.float32))
            step = env.step(actions[-1])
            obs.append(step.obs)
            rewards.append(step.reward)
    assert env.task_state is not None
    segment = Segment(
        obs=np.stack(obs[:-1]),
        act=np.stack(actions),
        true_reward=np.array(rewards, np.float32),
        physics=np.stack(physics),
        task_state=env.task_state,
        episode=seed,
        start=0,
    )
    return segment, frames


@pytest.fixture(scope="module")
def env() -> Iterator[MetaWorldEnv]:
    with MetaWorldEnv(TASK, seed=0) as opened:
        yield opened


@pytest.fixture(scope="module")
def renderer() -> Iterator[SegmentRenderer]:
    """A fresh environment, seeded differently from the one that made the segments, never reset."""
    with SegmentRenderer(TASK, SIZE, SIZE, camera=CAMERA, seed=123) as opened:
        yield opened


@pytest.fixture(scope="module")
def segments(env: MetaWorldEnv) -> tuple[Segment, Segment]:
    return rollout(env, 12, seed=1)[0], rollout(env, 10, seed=2)[0]


def decode_mp4(data: bytes, tmp_path: Path) -> np.ndarray:
    path = tmp_path / "decoded.mp4"
    path.write_bytes(data)
    reader = imageio_ffmpeg.read_frames(str(path))
    width, height = next(reader)["size"]
    return np.stack([np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader])


def run_python(code: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    environ = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**environ, **(env or {})},
        timeout=120,
    )


def test_restored_frames_match_the_frames_rendered_live(env: MetaWorldEnv, renderer: SegmentRenderer) -> None:
    segment, live = rollout(env, 20, seed=7, live=True)
    replayed = renderer.render_segment(segment)
    assert replayed.shape == (20, SIZE, SIZE, 3) and replayed.dtype == np.uint8
    difference = np.abs(replayed.astype(np.int16) - np.stack(live)).mean(axis=(1, 2, 3))
    assert difference.max() < 1.0, difference
    assert np.abs(replayed[0].astype(np.int16) - replayed[-1]).mean() > 1.0  # the robot moved


@pytest.mark.parametrize("camera", ["corner2", "corner4"])
def test_frames_are_upright_and_not_mirrored(env: MetaWorldEnv, camera: str) -> None:
    env.reset()
    with FrameRenderer(env.model, SIZE, SIZE, camera) as frames:
        image = frames.render(env.data).astype(int)
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    wood = (r > g + 15) & (g > b + 10) & (r > 70)
    assert wood[SIZE // 2 :].mean() > 0.2 > 0.02 > wood[: SIZE // 2].mean()  # the table is below
    robot_columns = np.nonzero((r > 120) & (g < 60) & (b < 60))[1]
    assert robot_columns.mean() < 0.35 * SIZE  # the red arm stands on the left, as in MetaWorld's view


def test_segment_clip_shows_every_strided_step_of_one_segment(
    renderer: SegmentRenderer, segments: tuple[Segment, Segment], tmp_path: Path
) -> None:
    segment = segments[0]  # 12 steps: every 5th is steps 0, 5 and 10
    decoded = decode_mp4(render_segment_clip(renderer, segment, stride=5, fps=10), tmp_path)
    assert decoded.shape == (3, SIZE, SIZE, 3)
    expected = renderer.render_segment(segment)[::5]
    error = np.abs(decoded.astype(np.int16) - expected).mean(axis=(1, 2, 3))
    assert error.max() < 6, error
    with pytest.raises(ValueError, match="stride"):
        render_segment_clip(renderer, segment, stride=0)


def test_pair_clip_decodes_to_synchronised_captioned_halves(
    renderer: SegmentRenderer, segments: tuple[Segment, Segment], tmp_path: Path
) -> None:
    clip = render_pair_clip(renderer, *segments, fps=20)
    assert clip_format(clip) == "mp4" and clip.index(b"moov") < clip.index(b"mdat")  # faststart
    decoded = decode_mp4(clip, tmp_path)
    layout = PairLayout(SIZE, SIZE)
    assert decoded.shape == (12, SIZE, 2 * SIZE + 4, 3) and layout.size == (2 * SIZE + 4, SIZE)
    expected = compose_pair(*(renderer.render_segment(s) for s in segments))
    error = np.abs(decoded.astype(np.int16) - expected).mean(axis=(1, 2, 3))
    assert error.max() < 6, error
    # The right half holds its last frame once the shorter segment ends.
    np.testing.assert_array_equal(expected[10:, :, -SIZE:], expected[9:10, :, -SIZE:].repeat(2, axis=0))
    ink = text_mask("Left", 1)
    corner = 3  # at 64 px: a 2 px margin, then 1 px of darkened padding
    assert (expected[0, corner : corner + ink.shape[0], corner : corner + ink.shape[1]][ink] == 255).all()


def test_gif_format_and_automatic_gif_fallback(
    renderer: SegmentRenderer,
    segments: tuple[Segment, Segment],
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    frames0, frames1 = (renderer.render_segment(s)[:5] for s in segments)
    gif = encode_pair(frames0, frames1, fps=10, fmt="gif")
    assert clip_format(gif) == "gif"
    assert iio.imread(gif, index=None, extension=".gif").shape[:3] == (5, SIZE, 2 * SIZE + 4)
    monkeypatch.setattr(clips_module, "H264_CODEC", "no-such-encoder")
    fallback = encode_pair(frames0, frames1, fps=10, fmt="mp4")
    assert clip_format(fallback) == "gif" and "writing a GIF instead" in caplog.text


def test_odd_sizes_round_up_to_even() -> None:
    layout = PairLayout(width=63, height=33, separator=3)
    assert layout.size == (130, 34)
    frames = np.zeros((2, 33, 63, 3), np.uint8)
    assert compose_pair(frames, frames, layout).shape == (2, 34, 130, 3)


def test_cache_renders_once_then_hits(tmp_path: Path) -> None:
    renders: list[int] = []
    clip = encode_pair(*(np.full((3, 16, 16, 3), v, np.uint8) for v in (40, 200)))

    def render() -> bytes:
        renders.append(1)
        return clip

    cache = ClipCache(tmp_path / "clips")
    assert 7 not in cache and cache.get(7) is None
    assert cache.get_or_render(7, render) == clip
    assert ClipCache(tmp_path / "clips").get_or_render(7, render) == clip  # another process's cache
    assert len(renders) == 1 and 7 in cache
    assert sorted(p.name for p in (tmp_path / "clips").iterdir()) == ["query-7.mp4"]  # no temporary left


def test_every_task_has_a_camera_and_a_question() -> None:
    entries = json.loads(TASKS_JSON.read_text())
    assert set(task_names()) <= set(entries)
    cameras = {"topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV"}
    for task in task_names():
        view = task_view(task)
        assert view.camera in cameras and view.instruction.startswith("Which robot"), task
    assert task_view("door-close-v3").instruction == "Which robot closes the door better?"
    assert task_view("made-up-v3").instruction == "Which robot does the made up task better?"


def test_a_second_backend_after_import_is_refused() -> None:
    import_mujoco()
    assert active_backend() == "egl"
    with pytest.raises(RenderError, match="already imported with the egl GL backend"):
        select_backend("osmesa")
    with pytest.raises(RenderError, match="unknown GL backend"):
        select_backend("vulkan")


def test_osmesa_backend_renders() -> None:
    result = run_python(
        """
        from rune.render import FrameRenderer, active_backend
        from rune.render.backend import import_mujoco
        mujoco = import_mujoco("osmesa")
        model = mujoco.MjModel.from_xml_string(
            '<mujoco><worldbody><light pos="0 0 2"/><camera name="eye" pos="0 0 1"/>'
            '<geom size=".2" rgba="1 0 0 1"/></worldbody></mujoco>'
        )
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        with FrameRenderer(model, 32, 32, "eye") as frames:
            frame = frames.render(data)
        print(active_backend(), frame.shape, frame[16, 16, 0] > 100, frame[0, 0, 0] < 100)
        """
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "osmesa (32, 32, 3) True True"


def test_interpreter_exits_cleanly_after_rendering() -> None:
    result = run_python(
        """
        from rune.render import FrameRenderer, SegmentRenderer, select_backend
        select_backend()
        from rune.envs import MetaWorldEnv
        env = MetaWorldEnv("reach-v3", 0)
        env.reset()
        # Never closed by the script (its second thread may still be opening at exit): the exit
        # handler must close both renderers before EGL terminates its display.
        forgotten = SegmentRenderer("reach-v3", 32, 32, threads=2)
        forgotten.render_state(env.task_state, env.physics_state())
        FrameRenderer(env.model, 32, 32, "corner2").render(env.data)
        print("rendered")
        """
    )
    assert result.returncode == 0 and result.stdout.strip() == "rendered", result.stderr
    assert "Traceback" not in result.stderr and "Exception ignored" not in result.stderr, result.stderr


def test_renderer_serves_any_thread_and_raises_in_the_caller(
    renderer: SegmentRenderer, segments: tuple[Segment, Segment]
) -> None:
    segment = segments[0]
    with ThreadPoolExecutor(2) as pool:
        frames = list(pool.map(lambda p: renderer.render_state(segment.task_state, p), segment.physics[:4]))
    np.testing.assert_array_equal(np.stack(frames), renderer.render_segment(segment)[:4])
    other_task = dataclasses.replace(segment.task_state, task="reach-v3")
    with pytest.raises(ValueError, match="cannot be restored"):
        renderer.render_state(other_task, segment.physics[0])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory, segments: tuple[Segment, Segment]) -> Path:
    directory = tmp_path_factory.mktemp("run")
    with Store.open(directory) as store:
        store.create_run("run", {"task": TASK})
        ids = [store.add_segment("run", segment) for segment in segments]
        store.add_queries("run", 0, [NewQuery(ids[0], ids[1], 1.0)])
    return directory


def test_render_main_writes_a_query_clip_and_a_segment_clip(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "pair.mp4"
    assert render_main(run_dir, out, query=1, width=SIZE, height=SIZE, camera=CAMERA) == 0
    assert decode_mp4(out.read_bytes(), tmp_path).shape == (12, SIZE, 2 * SIZE + 4, 3)
    gif = tmp_path / "one.gif"
    assert render_main(run_dir, gif, segment=2, width=32, height=32) == 0
    assert iio.imread(gif, index=None).shape[:3] == (10, 32, 32)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ({"run_dir": "missing", "query": 1}, "no run directory"),
        ({"query": 99}, "no query 99"),
        ({"segment": 99}, "no segment 99"),
        ({"query": 1, "out": "no/such/dir/clip.mp4"}, "not a writable directory"),
        ({"query": 1, "out": "clip.avi"}, "name it .mp4 or .gif"),
        ({"query": 1, "segment": 1}, "exactly one of"),
    ],
)
def test_render_main_reports_bad_input_in_one_line(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], args: dict, message: str
) -> None:
    ids = {key: args[key] for key in ("query", "segment") if key in args}
    run = tmp_path / args["run_dir"] if "run_dir" in args else run_dir
    assert render_main(run, tmp_path / args.get("out", "clip.mp4"), **ids) != 0
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and error.startswith("rune render: error:") and message in error, error


def test_missing_egl_says_what_to_install(run_dir: Path, tmp_path: Path) -> None:
    script = f"""
        import sys
        from pathlib import Path
        from rune.render import render_main
        run_dir, out = Path({str(run_dir)!r}), Path({str(tmp_path / "x.mp4")!r})
        sys.exit(render_main(run_dir, out, query=1, width=16, height=16))
        """
    result = run_python(script, {"MUJOCO_GL": "egl", "__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent.json"})
    assert result.returncode == 1
    assert result.stderr.count("\n") == 1, result.stderr
    assert (
        "apt-get install -y libegl1 libgl1-mesa-dri" in result.stderr and "MUJOCO_GL=osmesa" in result.stderr
    )
