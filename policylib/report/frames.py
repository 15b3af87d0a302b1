"""One frame per task of a policy library: the picture of each skill in the README.

:func:`library_frames` runs one deterministic evaluation episode per task of the library
(the first goal of the evaluation seed, the adapter as a robot serves it) and writes the
episode's last frame, the step it succeeded at, as ``<task>.png``, with the task, the step
and the success drawn on (:mod:`policylib.train.video`). ``policylib library frames --out
docs/img`` writes the README's images.
"""

from __future__ import annotations

import logging
from pathlib import Path

from policylib.errors import ConfigError, UnknownTaskError
from policylib.library import LIBRARY_DIR, open_library, read_listing

logger = logging.getLogger(__name__)

#: Width and height of the README's frames (small files).
FRAME_SIZE = 240


def library_frames(
    out: Path,
    library: Path = LIBRARY_DIR,
    tasks: list[str] | None = None,
    size: int = FRAME_SIZE,
    seed: int = 1000,
) -> dict[str, dict[str, object]]:
    """Write ``out/<task>.png`` for every task of a library (or ``tasks``).

    :param out: an existing directory.
    :param library: library directory (default: the shipped one).
    :param tasks: only these tasks of the library.
    :param size: frame width and height in pixels.
    :param seed: the evaluation seed of the episode.
    :raises ConfigError: ``out`` is not a directory.
    :raises UnknownTaskError: a task the library does not hold.
    :raises ConfigError: no offscreen OpenGL.
    :return: ``{task: {"path", "success", "steps"}}``.
    """
    from policylib.train.video import VideoSpec, check_video

    if not Path(out).is_dir():
        raise ConfigError(f"--out {out}: no such directory")
    listed = sorted(read_listing(library)["tasks"])
    unknown = sorted(set(tasks or ()) - set(listed))
    if unknown:
        raise UnknownTaskError(f"the library holds no task {', '.join(unknown)}; it holds {', '.join(listed)}")
    specs = {t: VideoSpec(Path(out) / f"{t}.png", episodes=1, every=10**9, size=size) for t in tasks or listed}
    for spec in specs.values():
        check_video(spec)  # before MuJoCo loads: it settles MUJOCO_GL
    from policylib.serve.runtime import Runtime
    from policylib.train.evaluate import evaluate

    runtime = Runtime(open_library(library=library))
    done: dict[str, dict[str, object]] = {}
    for task, spec in specs.items():
        res = evaluate(runtime.prepare(task, merge=True).actor, task, episodes=1, seed=seed, video=spec)
        done[task] = {"path": str(spec.path), "success": bool(res.successes[0]), "steps": res.episode_steps[0]}
        logger.info(
            "%s: %s at step %d", spec.path, "success" if res.successes[0] else "no success", res.episode_steps[0]
        )
    return done
