"""Training commands: ``policylib tasks``, ``train-base``, ``finetune`` and ``eval``.

Registered by :mod:`policylib.cli.app`. A training stopped by SIGINT/SIGTERM saves its
checkpoint and exits with 128 + the signal number; ``--resume`` continues it.
``--log-format stdout,csv,tensorboard`` configures SB3's logger into the run directory's
``logs/`` (the evaluation success and its interval included); ``-v`` adds SB3's
rollout/train table (``stdout``). ``eval`` shows a progress bar on a terminal.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from adapters_store import formats
from adapters_store.names import validate_task_name
from policylib.cli.common import check_task, client_config, read_parsed, warn
from policylib.cli.serve import replaced
from policylib.cli.trust import signature_path, write_signature
from policylib.cliopts import (
    CONNECT_OPTION,
    JSON_OPTION,
    ROBOT_OPTION,
    VERBOSE_OPTION,
    ZENOH_CONFIG_OPTION,
    ZENOH_MODE_HELP,
    check_zenoh_options,
    setup_logging,
)
from policylib.exitcodes import EXIT_FAILURE, fail, run
from policylib.family import family_of
from policylib.spec import EVAL_EPISODES, HEAD_TARGETS, METAWORLD_V3_TASKS, SUCCESS_THRESHOLD

TASK_HELP = "Meta-World task name, e.g. pick-place-v3 (see `policylib tasks`)."
_RECORD_KEYS = ("status", "task", "mode", "timesteps", "timesteps_to_success", "env_steps_per_second", "wall_seconds")

# Options shared by train-base and finetune.
_SEED: Any = typer.Option(0, help="Seed of the training envs and PPO.")
_RESUME: Any = typer.Option(False, help="Continue the run in --out from its last checkpoint.")
_PUBLISH_FORCE: Any = typer.Option(
    False,
    "--force",
    help="--publish even if the adapter is below --success-threshold or its metadata names another task "
    "(a warning is logged).",
)
_OVERWRITE: Any = typer.Option(
    False, help="Replace the run --out holds (its run.json and checkpoints); without it such a directory is refused."
)
_ROLLOUT: Any = typer.Option(
    "numpy", help="How rollouts run the policy: numpy (the fast NumPy actor) or sb3 (SB3's own collect_rollouts)."
)
_EVAL_EVERY: Any = typer.Option(100_000, help="Steps between evaluations/checkpoints (at rollout boundaries).")
_PRESET: Any = typer.Option(
    None, help="A named recipe of policylib/train/presets.yml (e.g. lora-hi-lr); default: the paper's configuration."
)
_EVAL_EVERY_FT: Any = typer.Option(
    None, help="Steps between evaluations/checkpoints (at rollout boundaries); default 100,000 or the preset's."
)
_EVAL_EPISODES: Any = typer.Option(EVAL_EPISODES, help="Episodes per evaluation.")
_EVAL_SCREEN: Any = typer.Option(
    True,
    help="End an evaluation early once the success threshold is out of reach "
    "(after >= 10 episodes); the final evaluation always runs in full.",
)
_EARLY_STOP: Any = typer.Option(True, help="Stop when evaluation success >= --success-threshold.")
_THRESHOLD: Any = typer.Option(SUCCESS_THRESHOLD, help="Early-stopping success rate.")
_HYPERPARAMS: Any = typer.Option(None, help="Hyperparameter YAML (default: the paper's).")
_PROGRESS: Any = typer.Option(False, help="Show a progress bar.")
_ENV: Any = typer.Option(
    None,
    "--env",
    help="Train/evaluate on this Gymnasium environment instead of Meta-World's --task: a registered id "
    "(Pendulum-v1) or module:Class; --task then names the adapter (a task of the base's family).",
)
_ENV_KWARGS: Any = typer.Option(None, "--env-kwargs", help="Keyword argument of --env, NAME=VALUE (repeat): g=12.")
_SUCCESS_KEY: Any = typer.Option(
    None,
    "--success-key",
    help='With --env: the info key whose value 1 means success (repeat; default: "success", then "is_success").',
)
_SUCCESS_RETURN: Any = typer.Option(
    None, "--success-return", help="With --env: an episode succeeds when its return is at least this."
)
_LOG_FORMAT: Any = typer.Option(
    None,
    "--log-format",
    help="SB3 logger formats, comma-separated, of stdout (the rollout/train table), csv, tensorboard, json, log: "
    "written into OUT/logs/ (progress.csv, TensorBoard events), with eval/success and its 95% interval. "
    "-v adds stdout.",
)


def log_formats(value: str | None, verbose: bool) -> tuple[str, ...]:
    """The SB3 logger formats of ``--log-format`` (comma-separated), plus ``stdout`` with ``-v``."""
    formats = [f.strip() for f in (value or "").split(",") if f.strip()]
    if verbose and "stdout" not in formats:
        formats.insert(0, "stdout")
    return tuple(dict.fromkeys(formats))


def env_spec(
    env: str | None, env_kwargs: list[str] | None, success_key: list[str] | None, success_return: float | None
) -> Any:
    """The :class:`~policylib.train.gymenv.EnvSpec` of ``--env`` and its options (``None`` without ``--env``)."""
    if env is None:
        if env_kwargs or success_key or success_return is not None:
            fail("--env-kwargs, --success-key and --success-return need --env")
        return None
    from policylib.train.gymenv import DEFAULT_SUCCESS_KEYS, EnvSpec, SuccessRule, parse_env_kwargs

    rule = run(SuccessRule, tuple(success_key or DEFAULT_SUCCESS_KEYS), success_return)
    spec = EnvSpec(env, run(parse_env_kwargs, env_kwargs or []), rule)
    run(lambda: spec.make().close())  # an unknown id or bad kwargs fail before anything is trained
    return spec


def check_env_task(task: str, base: Path | None, gym_env: Any) -> None:
    """Check ``task``: a Meta-World task, or with ``--env`` (``gym_env``) a task of the family of
    ``base`` (any valid name without a base)."""

    if gym_env is None:
        run(check_task, task)
        return
    run(validate_task_name, task)
    if base is not None:
        run(check_task, task, family=family_of(run(read_parsed, base).meta))


def tasks_cmd() -> None:
    """List the Meta-World v3 task names."""
    for t in METAWORLD_V3_TASKS:
        typer.echo(t)


def _train(cfg: Any, resume: bool, overwrite: bool = False) -> dict[str, Any]:
    """Run the training, print its summary; exit 128 + N after signal N (saying how to go on).

    :return: the run record.
    """
    from policylib.train.loop import train_policy

    result = run(train_policy, cfg, resume=resume, overwrite=overwrite)
    rec = result.record
    fe = rec["final_eval"] or {}
    summary = {k: rec[k] for k in (*_RECORD_KEYS, "artifacts")} | {"final_success": fe.get("success_rate")}
    typer.echo(json.dumps(summary, indent=1))
    if result.interrupted_by is not None:
        typer.echo(
            f"interrupted at {rec.get('timesteps')} steps; the checkpoint is saved: run the same command with "
            f"--resume to continue (--out {cfg.out})",
            err=True,
        )
        raise typer.Exit(128 + int(result.interrupted_by))
    return rec


def train_base_cmd(
    task: str = typer.Option("pick-place-v3", help=TASK_HELP),
    timesteps: int = typer.Option(3_000_000, help="Step budget."),
    out: Path = typer.Option(..., help="Run directory (checkpoints, base.safetensors, run.json)."),
    seed: int = _SEED,
    resume: bool = _RESUME,
    overwrite: bool = _OVERWRITE,
    eval_every: int = _EVAL_EVERY,
    eval_episodes: int = _EVAL_EPISODES,
    eval_screen: bool = _EVAL_SCREEN,
    early_stop: bool = _EARLY_STOP,
    success_threshold: float = _THRESHOLD,
    hyperparams: Path | None = _HYPERPARAMS,
    threads: int = typer.Option(1, help="torch threads (1 lets two trainings share 2 cores)."),
    tensorboard: Path | None = typer.Option(None, help="TensorBoard log dir (needs `pip install tensorboard`)."),
    progress: bool = _PROGRESS,
    log_format: str | None = _LOG_FORMAT,
    verbose: bool = VERBOSE_OPTION,
) -> None:
    """Train a base PPO policy (default: pick-place-v3 with the paper's hyperparameters)."""
    setup_logging(verbose)
    run(check_task, task)
    from policylib.train.loop import TrainConfig

    cfg = TrainConfig(
        task=task,
        mode="base",
        out=out,
        timesteps=timesteps,
        seed=seed,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        eval_screen=eval_screen,
        early_stop=early_stop,
        success_threshold=success_threshold,
        hyperparams_file=hyperparams,
        threads=threads,
        tensorboard_log=tensorboard,
        progress_bar=progress,
        log_formats=log_formats(log_format, verbose),
    )
    _train(cfg, resume, overwrite)


def _check_finetune(
    mode: str, rank: int | None, publish: bool, zenoh_mode: str | None, zenoh_config: Path | None, sign_key: Path | None
) -> None:
    check_zenoh_options(zenoh_mode, zenoh_config)
    if mode not in ("lora", "full", "scratch"):
        fail(f"--mode must be lora, full or scratch, got {mode!r}")
    if mode == "lora" and rank is None:
        fail("--mode lora needs --rank")
    if publish and mode != "lora":
        fail("--publish pushes a LoRA adapter: it needs --mode lora")
    _check_sign_key(sign_key, mode)


def _check_sign_key(sign_key: Path | None, mode: str) -> None:
    """Refuse ``--sign-key`` outside LoRA mode, and an unusable key before the training starts."""
    if sign_key is None:
        return
    from policylib.trust import load_private_key

    if mode != "lora":
        fail("--sign-key signs a LoRA adapter: it needs --mode lora")
    run(load_private_key, sign_key)


def _sign(adapter: Any, sign_key: Path, task: str) -> bytes:
    """Sign the parsed ``adapter`` file for ``task``, write the signature beside it; return the signature document."""
    from policylib.files.checks import sign_adapter_file

    path = Path(adapter.source)
    document = run(sign_adapter_file, adapter, sign_key, task=task)[0]
    run(write_signature, signature_path(path), document)
    typer.echo(f"signed {path} -> {signature_path(path)}")
    return document


def _lora_config(r: int | None, lora_alpha: float | None, target: list[str] | None, base: Path | None = None) -> Any:
    """The :class:`~policylib.lora.config.LoraConfig` of ``--rank``/``--lora-alpha``/``--target``
    (``None`` without ``--rank``; a rank given to another mode is refused by the training config).
    Without ``--target`` the targets are the hidden layers of ``base`` (the paper's six for its network)."""
    if r is None:
        return None
    from policylib.lora.config import LoraConfig

    settings: dict[str, Any] = {"r": r, "lora_alpha": lora_alpha}
    if target:
        settings["target_modules"] = target
    cfg = LoraConfig(**settings)  # bad settings are refused before the base is read
    if not target and base is not None:
        cfg = LoraConfig(**settings, target_modules=_hidden_layers(base))
    return cfg


def _hidden_layers(base: Path) -> list[str]:
    """The hidden Linear layers of a base file's actor and critic (every Linear layer but the heads)."""

    return [n for n in formats.linear_layer_shapes(read_parsed(base).meta) if n not in HEAD_TARGETS]


_SIGN_KEY = typer.Option(
    None,
    "--sign-key",
    help="Sign the actor-only adapter with this private key (NAME.key): writes adapter.actor.sig beside it, "
    "and --publish sends the signature along.",
)


def finetune_cmd(
    base: Path | None = typer.Option(None, help="Base policy file (base.safetensors); needed for lora/full."),
    task: str = typer.Option(..., help=TASK_HELP),
    mode: str = typer.Option("lora", help="lora | full | scratch (PPO from scratch, the transfer baseline)."),
    rank: int | None = typer.Option(None, help="LoRA rank r (mode lora; the paper uses 1-12)."),
    lora_alpha: float | None = typer.Option(None, help="LoRA alpha (scaling = lora_alpha / r); default = r."),
    target: list[str] | None = typer.Option(None, help="LoRA target layer (repeat); default: the six hidden layers."),
    max_timesteps: int = typer.Option(2_000_000, help="Step budget."),
    preset: str | None = _PRESET,
    eval_every: int | None = _EVAL_EVERY_FT,
    eval_episodes: int = _EVAL_EPISODES,
    eval_screen: bool = _EVAL_SCREEN,
    success_threshold: float = _THRESHOLD,
    early_stop: bool = _EARLY_STOP,
    seed: int = _SEED,
    out: Path = typer.Option(..., help="Run directory."),
    resume: bool = _RESUME,
    overwrite: bool = _OVERWRITE,
    hyperparams: Path | None = _HYPERPARAMS,
    threads: int = typer.Option(1, help="torch threads."),
    rollout: str = _ROLLOUT,
    tensorboard: Path | None = typer.Option(None, help="TensorBoard log dir."),
    progress: bool = _PROGRESS,
    log_format: str | None = _LOG_FORMAT,
    publish: bool = typer.Option(False, help="After training, push the actor-only adapter to a robot (adapters/add)."),
    robot: str = ROBOT_OPTION,
    connect: list[str] | None = CONNECT_OPTION,
    zenoh_mode: str | None = typer.Option(None, "--zenoh-mode", help=ZENOH_MODE_HELP),
    zenoh_config: Path | None = ZENOH_CONFIG_OPTION,
    publish_timeout: float = typer.Option(60.0, help="Seconds to wait for the robot's acknowledgement (--publish)."),
    sign_key: Path | None = _SIGN_KEY,
    force: bool = _PUBLISH_FORCE,
    env: str | None = _ENV,
    env_kwargs: list[str] | None = _ENV_KWARGS,
    success_key: list[str] | None = _SUCCESS_KEY,
    success_return: float | None = _SUCCESS_RETURN,
    verbose: bool = VERBOSE_OPTION,
) -> None:
    """Fine-tune a base policy on a task with LoRA or fully, stopping early at >= 98% success.

    ``--env`` trains on any Gymnasium environment (``--env-kwargs``, ``--success-key``, ``--success-return``);
    give ``--hyperparams`` for its PPO settings (the network is the base's). ``--publish`` pushes the
    adapter to ``--robot`` if it reached the bar (``--force``: anyway), signed with ``--sign-key``.
    """
    setup_logging(verbose)
    _check_finetune(mode, rank, publish, zenoh_mode, zenoh_config, sign_key)
    gym_env = env_spec(env, env_kwargs, success_key, success_return)
    check_env_task(task, base if mode != "scratch" else None, gym_env)
    from policylib.train.config import TrainConfig, check_backend, with_preset

    run(check_backend, rollout)
    cfg = TrainConfig(
        task=task,
        mode=mode,
        out=out,
        timesteps=max_timesteps,
        base_path=base if mode != "scratch" else None,
        lora_config=run(_lora_config, rank, lora_alpha, target, base if mode == "lora" else None),
        seed=seed,
        eval_every=100_000 if eval_every is None else eval_every,
        eval_episodes=eval_episodes,
        eval_screen=eval_screen,
        success_threshold=success_threshold,
        early_stop=early_stop,
        hyperparams_file=hyperparams,
        threads=threads,
        rollout=rollout,
        tensorboard_log=tensorboard,
        progress_bar=progress,
        log_formats=log_formats(log_format, verbose),
        preset=preset,
        env=gym_env,
    )
    rec = _train(run(with_preset, cfg, eval_every is not None), resume, overwrite)
    adapter = run(read_parsed, out / "adapter.actor.safetensors") if sign_key is not None or publish else None
    document = _sign(adapter, sign_key, task) if sign_key is not None else None
    if publish:
        _check_bar(rec, success_threshold, force, Path(adapter.source), task)
        conf = client_config(connect, zenoh_mode, zenoh_config)
        _publish(adapter, task, robot, conf, publish_timeout, document, force)


def _check_bar(rec: dict[str, Any], threshold: float, force: bool, adapter: Path, task: str) -> None:
    """Refuse to publish an adapter whose final evaluation is below the success bar (``--force`` warns instead)."""
    success = (rec.get("final_eval") or {}).get("success_rate")
    if success is not None and success >= threshold:
        return
    what = "has no final evaluation" if success is None else f"reached {success:.0%}, below the {threshold:.0%} bar"
    if not force:
        fail(
            f"not published: the adapter {what}; --force publishes it anyway, or push it later with "
            f"`policylib push {adapter} --task {task}`",
            code=EXIT_FAILURE,
        )
    warn(f"publishing an adapter that {what} (--force)")


def _publish(
    adapter: Any, task: str, robot: str, conf: Any, timeout: float, document: bytes | None, force: bool
) -> None:
    """Push the fine-tune's actor-only adapter (the parsed file) to ``robot`` (``finetune --publish``)."""
    from policylib.files.checks import check_adapter_task
    from policylib.serve.client import push_adapter

    warn(run(check_adapter_task, adapter, task, force=force))
    reply = run(push_adapter, adapter, task, robot=robot, config=conf, timeout=timeout, signature=document, reply=True)
    typer.echo(f"published {task} -> {reply.adapter} on robot {robot}:{replaced(reply)}")


_VIDEO: Any = typer.Option(
    None,
    help="Record the first episodes into this file: .mp4, .gif, or .png (the last frame); rendered offscreen "
    "with MUJOCO_GL (default egl; osmesa: apt-get install libosmesa6).",
)
_VIDEO_EPISODES: Any = typer.Option(3, help="Episodes recorded into --video (the first ones).")
_VIDEO_EVERY: Any = typer.Option(4, help="Render every N-th step into --video (4: real time at 20 fps).")
_VIDEO_SIZE: Any = typer.Option(320, help="Width and height of --video's frames in pixels.")


def _video_spec(video: Path | None, episodes: int, every: int, size: int) -> Any:
    """The checked :class:`~policylib.train.video.VideoSpec` of ``eval --video`` (before MuJoCo loads), or ``None``."""
    if video is None:
        return None
    from policylib.train.video import VideoSpec, check_video

    spec = VideoSpec(video, episodes=episodes, every=every, size=size)
    run(check_video, spec)
    return spec


def _check_eval_policy(policy: Path, task: str, force: bool) -> None:
    """Refuse an adapter of another task (a base or a full fine-tune may be evaluated on any task)."""
    from policylib.files.checks import check_adapter_task

    warn(check_adapter_task(read_parsed(policy), task, force=force))


def eval_cmd(
    policy: Path = typer.Option(..., help="A base/full policy file, or an adapter (then also --base)."),
    task: str = typer.Option(..., help=TASK_HELP),
    base: Path | None = typer.Option(None, help="Base file, when --policy is an adapter."),
    episodes: int = typer.Option(EVAL_EPISODES, help="Episodes (50 visits each of the task's goals once)."),
    seed: int = typer.Option(1000, help="Evaluation env seed."),
    json_out: bool = JSON_OPTION,
    force: bool = typer.Option(
        False, "--force", help="Evaluate an adapter whose metadata names another task (a warning is logged)."
    ),
    env: str | None = _ENV,
    env_kwargs: list[str] | None = _ENV_KWARGS,
    success_key: list[str] | None = _SUCCESS_KEY,
    success_return: float | None = _SUCCESS_RETURN,
    video: Path | None = _VIDEO,
    video_episodes: int = _VIDEO_EPISODES,
    video_every: int = _VIDEO_EVERY,
    video_size: int = _VIDEO_SIZE,
) -> None:
    """Evaluate a policy deterministically; print success rate with a 95% Wilson interval.

    An adapter whose metadata names another task than ``--task`` is refused (``--force``
    evaluates it anyway).

    ``--video`` records the first episodes, with the task, the step and the success drawn on.
    """
    spec = _video_spec(video, video_episodes, video_every, video_size)
    gym_env = env_spec(env, env_kwargs, success_key, success_return)
    check_env_task(task, base or policy, gym_env)
    if episodes <= 0:
        fail("--episodes must be > 0")
    run(_check_eval_policy, policy, task, force)
    from policylib.cli.episodes import run_episodes
    from policylib.files.artifacts import load_policy
    from policylib.train.evaluate import make_actor

    loaded = run(load_policy, policy, base)
    actor = make_actor(loaded.policy, loaded.obs_norm)
    res = run_episodes(actor, task, episodes, loaded.description, seed=seed, gym_env=gym_env, video=spec)
    if spec is not None:
        n = min(spec.episodes, res.episodes)
        typer.echo(f"video: {spec.path} ({'the first ' if n > 1 else ''}{n} episode{'s' if n > 1 else ''})", err=True)
    lo, hi = res.wilson_interval()
    if json_out:
        out = {
            "task": task,
            "policy": loaded.description,
            "episodes": res.episodes,
            "successes": int(sum(res.successes)),
            "success_rate": res.success_rate,
            "wilson95": [lo, hi],
            "success_vector": [int(s) for s in res.successes],
            "mean_return": res.mean_return,
        }
        typer.echo(json.dumps(out))
        return
    typer.echo(
        f"{task}: success {res.success_rate:.2%} ({sum(res.successes)}/{res.episodes}), "
        f"95% Wilson [{lo:.2%}, {hi:.2%}], mean return {res.mean_return:.1f}  ({loaded.description})"
    )
