"""Eval videos and frames: Meta-World episodes rendered offscreen by MuJoCo, annotated.

MuJoCo renders offscreen through the OpenGL back-end that ``MUJOCO_GL`` names:

- ``egl`` (the default when ``MUJOCO_GL`` is unset): EGL with Mesa's software or GPU
  drivers, no display needed (Debian: ``libegl1`` and ``libgl1-mesa-dri``);
- ``osmesa``: Mesa's off-screen software renderer (Debian: ``apt-get install libosmesa6``);
- ``glfw``: a window system (needs a display).

:func:`offscreen_gl` settles the back-end before MuJoCo loads (it must run before the first
``import mujoco``: MuJoCo reads the variable then), and a back-end that cannot render is
one :class:`~policylib.errors.ConfigError`. :class:`EpisodeVideo` wraps an evaluation env:
it renders the first episodes every few steps (and the step an episode succeeds or ends),
draws the task, the episode, the step and the success on each frame, and writes them as an
MP4 (imageio-ffmpeg), a GIF or, for a ``.png`` path, the last frame alone.
"""

from __future__ import annotations

import gc
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from policylib.errors import ConfigError

__all__ = [
    "CAMERA",
    "DEFAULT_GL",
    "GL_BACKENDS",
    "METAWORLD_FPS",
    "VIDEO_SUFFIXES",
    "EpisodeVideo",
    "VideoSpec",
    "annotate",
    "check_video",
    "offscreen_gl",
]

#: The MuJoCo OpenGL back-ends a render may use (``MUJOCO_GL``).
GL_BACKENDS = ("egl", "osmesa", "glfw")
#: The back-end used when ``MUJOCO_GL`` is unset: EGL needs no display and no extra package.
DEFAULT_GL = "egl"
#: The Meta-World camera of the frames: the whole table from a front corner.
CAMERA = "corner2"
#: Meta-World's control rate (steps per simulated second).
METAWORLD_FPS = 80
#: What a video path may end with: a video (MP4, GIF) or one frame (PNG).
VIDEO_SUFFIXES = (".mp4", ".gif", ".png")

_HINT = "MUJOCO_GL=egl needs libEGL and Mesa (Debian: libegl1 libgl1-mesa-dri), MUJOCO_GL=osmesa needs libOSMesa (apt-get install libosmesa6)"


def offscreen_gl() -> str:
    """The OpenGL back-end MuJoCo will render with: ``$MUJOCO_GL``, else :data:`DEFAULT_GL` (then set).

    :raises ConfigError: ``MUJOCO_GL`` names no back-end that can render.
    :return: ``egl``, ``osmesa`` or ``glfw``.
    """
    raw = os.environ.get("MUJOCO_GL", "")
    gl = raw.strip().lower()
    if not gl:
        os.environ["MUJOCO_GL"] = DEFAULT_GL
        return DEFAULT_GL
    if gl not in GL_BACKENDS:
        raise ConfigError(f"no offscreen OpenGL: MUJOCO_GL={raw!r} is not one of {', '.join(GL_BACKENDS)}; {_HINT}")
    return gl


@dataclass(frozen=True)
class VideoSpec:
    """What to record of an evaluation.

    :param path: ``.mp4``, ``.gif`` (every rendered frame) or ``.png`` (the last one).
    :param episodes: record the first this many episodes.
    :param every: render every this many steps (and an episode's last step).
    :param size: frame width and height in pixels (even).
    :param camera: the Meta-World camera.
    """

    path: Path
    episodes: int = 3
    every: int = 4
    size: int = 320
    camera: str = CAMERA

    @property
    def fps(self) -> float:
        """Frames per second that play the episode at its simulated speed."""
        return METAWORLD_FPS / self.every

    def render_kwargs(self) -> dict[str, Any]:
        """The ``gym.make`` arguments of a Meta-World env that renders these frames."""
        return {"render_mode": "rgb_array", "width": self.size, "height": self.size, "camera_name": self.camera}


def check_video(spec: VideoSpec) -> str:
    """Check a video request before anything runs; settle the OpenGL back-end (:func:`offscreen_gl`).

    :raises ConfigError: an unknown suffix, a missing directory, a bad size, episode count or stride.
    :raises ImportError: an MP4 without imageio-ffmpeg (the ``train`` extra).
    :raises ConfigError: no usable ``MUJOCO_GL``.
    :return: the OpenGL back-end.
    """
    suffix = spec.path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ConfigError(f"--video {spec.path}: the file must end with {', '.join(VIDEO_SUFFIXES)}")
    if not spec.path.parent.is_dir():
        raise ConfigError(f"--video {spec.path}: no such directory {spec.path.parent}")
    if not 32 <= spec.size <= 2048 or spec.size % 2:
        raise ConfigError(f"--video-size must be an even number of pixels in 32..2048, got {spec.size}")
    if spec.episodes < 1 or spec.every < 1:
        raise ConfigError(f"--video-episodes and --video-every must be >= 1, got {spec.episodes} and {spec.every}")
    if suffix == ".mp4":
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary the MP4 writer runs)
    return offscreen_gl()


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # a Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def annotate(frame: np.ndarray, top: str, bottom: str, ok: bool | None) -> np.ndarray:
    """Draw two lines of text on dark bands at the top and bottom of an RGB frame.

    :param frame: ``(H, W, 3)`` uint8.
    :param top: the first line (task, episode, step).
    :param bottom: the second line (the success so far).
    :param ok: its colour: green (``True``), red (``False``) or white (``None``).
    :return: a new ``(H, W, 3)`` uint8 frame.
    """
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(frame)).convert("RGBA")
    h = img.height
    fs = max(9, h // 22)
    band = fs + fs // 2
    layer = Image.new("RGBA", img.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(layer)
    draw.rectangle((0, 0, img.width, band), fill=(0, 0, 0, 150))
    draw.rectangle((0, h - band, img.width, h), fill=(0, 0, 0, 150))
    font = _font(fs)
    colour = {True: (90, 230, 90, 255), False: (240, 90, 80, 255), None: (255, 255, 255, 255)}[ok]
    draw.text((fs // 3, fs // 4), top, fill=(255, 255, 255, 255), font=font)
    draw.text((fs // 3, h - band + fs // 4), bottom, fill=colour, font=font)
    return np.asarray(Image.alpha_composite(img, layer).convert("RGB"))


class _Writer:
    """Frames to an MP4 or GIF (imageio), or the last frame to a PNG (Pillow)."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps, self.count = path, fps, 0
        self._last: np.ndarray | None = None
        self._gif: list[np.ndarray] = []
        self._mp4: Any = None

    def add(self, frame: np.ndarray) -> None:
        self.count += 1
        suffix = self.path.suffix.lower()
        if suffix == ".png":
            self._last = frame
        elif suffix == ".gif":
            self._gif.append(frame)
        else:
            if self._mp4 is None:
                import imageio.v2 as imageio

                self._mp4 = imageio.get_writer(self.path, fps=self.fps, macro_block_size=2)
            self._mp4.append_data(frame)

    def close(self) -> None:
        if self._mp4 is not None:
            self._mp4.close()
        elif self._gif:
            import imageio.v3 as iio

            iio.imwrite(self.path, np.stack(self._gif), extension=".gif", duration=1000 / self.fps, loop=0)
        elif self._last is not None:
            from PIL import Image

            Image.fromarray(self._last).quantize(128).save(self.path, optimize=True)  # a palette: small files


class EpisodeVideo(gym.Wrapper):
    """Renders the first episodes of a Meta-World env (built with :meth:`VideoSpec.render_kwargs`).

    Each recorded episode contributes its first frame, every ``spec.every``-th step, and the
    step it first succeeds, terminates or is truncated at (an evaluation stops an episode at
    its first success, so that frame is its last). :meth:`close` writes the file.

    :param env: the env to record.
    :param task: the task drawn on the frames.
    :param spec: what to record.
    :raises ConfigError: (at the first frame) the OpenGL back-end cannot render.
    """

    def __init__(self, env: gym.Env, task: str, spec: VideoSpec) -> None:
        super().__init__(env)
        self.task, self.video = task, spec
        self.writer = _Writer(spec.path, spec.fps)
        self.episode, self.step_count, self.hit = 0, 0, False

    @property
    def recording(self) -> bool:
        """Whether the current episode is recorded."""
        return 0 < self.episode <= self.video.episodes

    def _frame(self, ended: bool) -> None:
        try:
            frame = self.env.render()
        except Exception as e:  # noqa: BLE001  (any back-end failure is the same user error)
            if self.writer.count:
                raise
            reason = " ".join(str(e).split()) or type(e).__name__
            raise ConfigError(
                f"no offscreen OpenGL with MUJOCO_GL={os.environ.get('MUJOCO_GL', '')}: {reason}; {_HINT}"
            ) from e
        frame = np.flipud(frame)  # Meta-World's cameras render upside down
        status = "success: yes" if self.hit else ("success: no" if ended else "success: not yet")
        top = f"{self.task}  episode {self.episode}  step {self.step_count}"
        self.writer.add(annotate(frame, top, status, True if self.hit else (False if ended else None)))

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.episode, self.step_count, self.hit = self.episode + 1, 0, False
        if self.recording:
            self._frame(ended=False)
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.step_count += 1
        first_hit = not self.hit and bool(info.get("success", 0) >= 1)
        self.hit = self.hit or first_hit
        ended = terminated or truncated
        if self.recording and (self.step_count % self.video.every == 0 or first_hit or ended):
            self._frame(ended=ended)
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        try:
            self.writer.close()
        finally:
            self.env.close()
            _free_gl(self.env)


def _free_gl(env: gym.Env) -> None:
    """Drop the closed renderer's viewers now, while OpenGL is loaded: finalized at interpreter
    exit instead, they print errors from a half-unloaded OpenGL."""
    renderer = getattr(env.unwrapped, "mujoco_renderer", None)
    viewers = getattr(renderer, "_viewers", None)
    if isinstance(viewers, dict):
        viewers.clear()
        renderer.viewer = None
    gc.collect()
