"""Eval videos and library frames: real Meta-World episodes rendered offscreen by MuJoCo (EGL
by default), annotated, written and read back; a back-end that cannot render is one error line."""

from __future__ import annotations

import os
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
from conftest import run_cli
from PIL import Image

from policylib.errors import ConfigError
from policylib.library import open_library
from policylib.report.frames import library_frames
from policylib.serve.runtime import Runtime
from policylib.train.envs import make_env
from policylib.train.evaluate import evaluate
from policylib.train.video import EpisodeVideo, VideoSpec, annotate, check_video, offscreen_gl

TASK = "drawer-open-v3"


@pytest.fixture(scope="module")
def actor():
    """The shipped drawer-open-v3 adapter as a robot serves it (NumPy, no torch)."""
    return Runtime(open_library()).prepare(TASK, merge=True).actor


@pytest.fixture(autouse=True)
def _egl(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL") or "egl")


def _record(path: Path, actor, steps: int, every: int = 2, size: int = 64) -> EpisodeVideo:
    """Step the real evaluation env ``steps`` times under the adapter, recording one episode."""
    spec = VideoSpec(path, episodes=1, every=every, size=size)
    check_video(spec)
    env = EpisodeVideo(make_env(TASK, 1000, evaluation=True, render=spec.render_kwargs()), TASK, spec)
    obs, _ = env.reset()
    for _ in range(steps):
        obs, *_ = env.step(actor(obs))
    env.close()
    return env


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_a_short_render_is_a_readable_video(tmp_path, actor, suffix):
    """Six real steps, every second one rendered: the reset frame and steps 2, 4, 6, 64 px square."""
    path = tmp_path / f"episode{suffix}"
    env = _record(path, actor, steps=6)
    assert env.writer.count == 4 and not env.hit  # drawer-open succeeds later than step 6
    reader = imageio.get_reader(path)
    try:
        frames = [np.asarray(f)[..., :3] for f in reader]
    finally:
        reader.close()
    assert len(frames) == 4 and frames[0].shape == (64, 64, 3), [f.shape for f in frames]
    assert frames[0].std() > 10  # a rendered scene, not a blank frame
    band = frames[-1][: 64 // 22 + 4].astype(int)  # the top band: dark background, light text
    assert band.mean() < frames[-1][20:40].mean() and band.max() > 150
    if suffix == ".mp4":
        assert imageio.get_reader(path).get_meta_data()["fps"] == pytest.approx(40.0)  # 80 Hz / every 2


def test_annotate_draws_the_status_colour():
    frame = np.full((120, 120, 3), 128, np.uint8)
    for ok, channel in ((True, 1), (False, 0)):
        out = annotate(frame, "task  episode 1  step 3", "success: yes", ok)
        bottom = out[-10:].reshape(-1, 3).astype(int)
        others = [c for c in range(3) if c != channel]
        assert ((bottom[:, channel] > 180) & (bottom[:, others].max(axis=1) < 130)).any()
    assert annotate(frame, "a", "b", None).shape == frame.shape


def test_library_frames_writes_one_small_png_per_task(tmp_path):
    done = library_frames(tmp_path, tasks=[TASK], size=64)
    assert list(done) == [TASK] and done[TASK]["success"] and 0 < int(done[TASK]["steps"]) < 500
    png = tmp_path / f"{TASK}.png"
    assert Image.open(png).size == (64, 64) and png.stat().st_size < 20_000


def test_library_frames_refusals(tmp_path):
    with pytest.raises(ConfigError, match="no such directory"):
        library_frames(tmp_path / "missing")
    with pytest.raises(Exception, match="the library holds no task reach-v3"):
        library_frames(tmp_path, tasks=["reach-v3"])


def test_video_requests_are_checked_before_anything_runs(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match=r"must end with \.mp4, \.gif, \.png"):
        check_video(VideoSpec(tmp_path / "x.avi"))
    with pytest.raises(ConfigError, match="no such directory"):
        check_video(VideoSpec(tmp_path / "missing" / "x.mp4"))
    with pytest.raises(ConfigError, match="even number of pixels"):
        check_video(VideoSpec(tmp_path / "x.gif", size=33))
    with pytest.raises(ConfigError, match=">= 1"):
        check_video(VideoSpec(tmp_path / "x.gif", every=0))
    from policylib.train.gymenv import EnvSpec

    with pytest.raises(ConfigError, match="Meta-World tasks only"):
        evaluate(lambda o: o, TASK, episodes=1, video=VideoSpec(tmp_path / "x.gif"), gym_env=EnvSpec("Pendulum-v1"))
    monkeypatch.delenv("MUJOCO_GL")
    assert offscreen_gl() == "egl" and os.environ["MUJOCO_GL"] == "egl"  # the default, set for MuJoCo
    monkeypatch.setenv("MUJOCO_GL", "bogus")
    with pytest.raises(ConfigError, match="MUJOCO_GL='bogus' is not one of egl, osmesa, glfw"):
        offscreen_gl()


def test_eval_video_without_a_usable_gl_is_one_error_line(tmp_path):
    """An unknown MUJOCO_GL: `eval --video` says so in one line (exit 2) before loading anything."""
    p = run_cli(
        "eval", "--policy", str(tmp_path / "any.safetensors"), "--task", TASK, "--video", str(tmp_path / "v.mp4"),
        check=False, env={"MUJOCO_GL": "bogus"},
    )  # fmt: skip
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert lines[0].startswith("error: no offscreen OpenGL: MUJOCO_GL='bogus'") and "libosmesa6" in lines[0]


def test_a_back_end_that_cannot_render_is_one_error_line(tmp_path):
    """glfw without a display is a real back-end that cannot render offscreen: one line, exit 2."""
    env = {"MUJOCO_GL": "glfw", "DISPLAY": "", "WAYLAND_DISPLAY": ""}
    p = run_cli("library", "frames", "--out", str(tmp_path), "--task", TASK, "--size", "64", check=False, env=env)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and lines and lines[-1].startswith("error: no offscreen OpenGL with MUJOCO_GL=glfw"), (
        p.stderr
    )
    assert [line for line in lines if line.startswith("error:")] == [lines[-1]] and not list(tmp_path.iterdir())


def test_eval_video_command(tmp_path):
    """`policylib eval --video` on the shipped adapter: the first of two episodes as a GIF, which ends
    at the success frame (green)."""
    import json

    from policylib.library import LIBRARY_DIR, read_listing
    from policylib.library.seed import read_object

    listing = read_listing(LIBRARY_DIR)
    (tmp_path / "base.safetensors").write_bytes(read_object(listing["base"]["digest"]))
    (tmp_path / "adapter.safetensors").write_bytes(read_object(listing["tasks"][TASK]["adapter"]))
    video = tmp_path / "episode.gif"
    p = run_cli(
        "eval", "--policy", str(tmp_path / "adapter.safetensors"), "--base", str(tmp_path / "base.safetensors"),
        "--task", TASK, "--episodes", "2", "--json", "--video", str(video), "--video-episodes", "1", "--video-every", "16",
        "--video-size", "64", env={"MUJOCO_GL": os.environ.get("MUJOCO_GL") or "egl"},
    )  # fmt: skip
    out = json.loads(p.stdout)
    assert out["success_vector"] == [1, 1] and f"video: {video} (1 episode)" in p.stderr, p.stderr
    frames = imageio.mimread(video)
    assert 3 <= len(frames) <= 2 + 500 // 16 and frames[0].shape[:2] == (64, 64)  # one episode's frames
    bottom = np.asarray(frames[-1])[-6:, :, :3].reshape(-1, 3).astype(int)
    assert ((bottom[:, 1] > 150) & (bottom[:, 0] < 150)).any()  # "success: yes" in green
