"""One training session of a run: set up (envs, model, starting point), evaluate, checkpoint.

:meth:`TrainingSession.start` builds 4 Meta-World envs under ``VecNormalize`` and a PPO
model with the paper's hyperparameters; a fine-tune loads the base weights (LoRA: into
the frozen layers; full: into every layer) and starts the normalization statistics from
the base's; ``resume`` restores policy, optimizer, normalization and counters from the
run directory's last checkpoint instead.

With ``log_formats``, SB3's logger writes those formats into the run directory's ``logs/``
(:func:`sb3_logger`); each evaluation adds ``eval/success`` and its 95% Wilson interval
(``eval/success_lo``, ``eval/success_hi``) to it (:meth:`TrainingSession.log_eval`).
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecNormalize

from policylib.errors import CheckpointError, ConfigError
from policylib.files.artifacts import BaseArtifact, ObsNorm, load_base
from policylib.lora.policy import count_trainable
from policylib.stats import wilson_interval
from policylib.train.checkpoint import (
    load_checkpoint,
    load_light,
    restore_vecnormalize,
    save_checkpoint,
    save_light,
    training_counters,
)
from policylib.train.config import RunState, TrainConfig
from policylib.train.envs import make_vec_normalize
from policylib.train.evaluate import evaluate, make_actor
from policylib.train.hyperparams import NetArch, PPOHyperparams, load_hyperparams
from policylib.train.model import build_ppo, load_base_weights
from policylib.train.presets import Preset, get_preset
from policylib.train.rundir import CHECKPOINT_DIR, LIGHT_DIR, SB3_LOG_DIR, RunDir

logger = logging.getLogger(__name__)


def _check_resumable(run: RunDir, resume: bool, overwrite: bool = False) -> None:
    if resume and overwrite:
        raise ConfigError("--resume continues the run in --out and --overwrite replaces it: give one of them")
    if overwrite:
        run.clear()
        return
    if (run.is_resumable() or run.record.exists()) and not resume:
        status = (run.read_record() or {}).get("status", "a checkpoint")
        raise CheckpointError(
            f"{run.path} already holds a run ({status}): --resume continues it, --overwrite replaces it, "
            "or choose another --out"
        )
    if resume and not run.is_resumable():
        raise CheckpointError(f"nothing to resume in {run.path} (no {CHECKPOINT_DIR}/latest.json or {LIGHT_DIR}/)")


def _load_fine_tune_base(cfg: TrainConfig) -> BaseArtifact | None:
    if cfg.base_path is None:
        return None
    base = load_base(cfg.base_path)
    if base.actor_only:
        raise ConfigError(f"{cfg.base_path} is an actor-only base; fine-tuning needs the critic too")
    return base


def _load_trainable(model: PPO, trainable: Mapping[str, torch.Tensor], run: RunDir) -> None:
    """Copy a light checkpoint's trainable tensors into the policy (the frozen ones come from the base)."""
    own = dict(model.policy.named_parameters())
    if set(trainable) != {n for n, p in own.items() if p.requires_grad}:
        raise CheckpointError(f"light checkpoint in {run.path} does not match this run's trainable tensors")
    with torch.no_grad():
        for n, t in trainable.items():
            own[n].copy_(t)


def _start_from_base(session: TrainingSession, preset: Preset | None) -> None:
    """The first session of a fine-tune: observation statistics (and, with a preset, ``log_std``) from the base.

    The base's inputs look familiar at step 0, and with the paper's warm start the task's own
    statistics take over within a few rollouts (the base's count of millions would barely
    move in 2M steps; preset ``obs_norm_count: base`` keeps it).
    """
    norm, hp = session.base.obs_norm, session.hp  # type: ignore[union-attr]
    keep = preset is not None and preset.obs_norm_count == "base"
    norm.to_vecnormalize(session.venv, count=norm.count if keep else min(norm.count, hp.rollout_size))
    if preset is not None and preset.reset_log_std:
        with torch.no_grad():
            session.model.policy.log_std.fill_(hp.log_std_init)


class _CurrentStdout:
    """``sys.stdout`` as it is at each write: SB3's table then goes through the rich progress
    bar's redirection while the bar runs, and prints above it instead of breaking it."""

    def write(self, text: str) -> int:
        return sys.stdout.write(text)

    def flush(self) -> None:
        sys.stdout.flush()


def sb3_logger(cfg: TrainConfig, run: RunDir, session: int, *, resume: bool = False) -> Any:
    """SB3's logger for ``cfg.log_formats``, writing into ``<run>/logs/`` (``None`` without formats).

    A resumed run's files get the session number as a suffix (``progress.2.csv``), so no
    session overwrites another's. With ``cfg.tensorboard_log`` the TensorBoard events go
    there instead, into ``<task>-<mode>_<n>`` as SB3 names its runs (a resume continues the last one).

    :param cfg: the run.
    :param run: its directory.
    :param session: the number of this session of the run (1 for the first).
    :param resume: the session continues the run.
    :return: a ``stable_baselines3.common.logger.Logger``, or ``None``.
    """
    from stable_baselines3.common.logger import HumanOutputFormat, Logger, TensorBoardOutputFormat, make_output_format
    from stable_baselines3.common.utils import get_latest_run_id

    if not cfg.log_formats:
        return None
    folder = run.path / SB3_LOG_DIR
    suffix = f".{session}" if session > 1 else ""
    outputs = [
        HumanOutputFormat(_CurrentStdout()) if f == "stdout" else make_output_format(f, str(folder), suffix)
        for f in cfg.log_formats
        if f != "tensorboard" or cfg.tensorboard_log is None
    ]
    if cfg.tensorboard_log is not None:
        name = f"{cfg.task}-{cfg.mode}"
        n = get_latest_run_id(str(cfg.tensorboard_log), name) + (0 if resume else 1)
        outputs.append(TensorBoardOutputFormat(str(cfg.tensorboard_log / f"{name}_{max(n, 1)}")))
    return Logger(str(folder), outputs)


@dataclass
class TrainingSession:
    """The envs, model and bookkeeping of one session of a run (see the module docstring)."""

    cfg: TrainConfig
    run: RunDir
    hp: PPOHyperparams
    venv: VecNormalize
    model: PPO
    base: BaseArtifact | None
    state: RunState

    @classmethod
    def start(cls, cfg: TrainConfig, *, resume: bool = False, overwrite: bool = False) -> TrainingSession:
        """Set up a session of the (validated) run ``cfg``.

        :param cfg: the run.
        :param resume: continue from the run directory's last checkpoint.
        :param overwrite: replace a run the directory holds (its record and checkpoints are removed).
        :raises CheckpointError: a run (record or checkpoint) exists and neither ``resume`` nor
            ``overwrite`` is given, or there is nothing to resume.
        :raises ConfigError: the base does not suit a fine-tune.
        :return: the session, ready to learn.
        """
        run = RunDir(cfg.out)
        _check_resumable(run, resume, overwrite)
        torch.set_num_threads(cfg.threads)
        preset = get_preset(cfg.preset) if cfg.preset is not None else None
        hp = load_hyperparams(cfg.task, cfg.hyperparams_file)
        if preset is not None:
            hp = preset.apply_hyperparams(hp)
        base = _load_fine_tune_base(cfg)
        if base is not None and cfg.env is not None:  # any env: the network is the base's
            hp = hp.model_copy(
                update={"net_arch": NetArch(**base.meta["net_arch"]), "activation": base.meta["activation"]}
            )
        venv = make_vec_normalize(cfg.task, hp, cfg.seed, lean=cfg.rollout == "numpy", env=cfg.env)
        model = build_ppo(
            hp,
            venv,
            lora_config=cfg.lora_config,
            seed=cfg.seed,
            tensorboard_log=cfg.tensorboard_log,
            rollout_backend=cfg.rollout,
        )
        if base is not None:
            load_base_weights(model, base, hp)
        session = cls(cfg=cfg, run=run, hp=hp, venv=venv, model=model, base=base, state=RunState())
        if resume:
            session.restore()
        elif base is not None:
            _start_from_base(session, preset)
        session.state.sessions += 1
        logger_ = sb3_logger(cfg, run, session.state.sessions, resume=resume)
        if logger_ is not None:
            model.set_logger(logger_)
        session.banner()
        return session

    def banner(self) -> None:
        """Log what this session trains: task, mode, ``r``, trainable parameters, budget and output."""
        cfg, model = self.cfg, self.model
        trainable = count_trainable(model.policy)
        rank = f" r={cfg.lora_config.r}" if cfg.mode == "lora" and cfg.lora_config is not None else ""
        rollout = self.hp.rollout_size
        budget = -(-cfg.timesteps // rollout) * rollout
        logger.info(
            "%s %s%s: %s trainable parameters, budget %d steps (%d rollouts of %d; --timesteps rounds up to a "
            "whole rollout), evaluation every %d steps, from step %d, into %s",
            "resuming" if model.num_timesteps else "training",
            cfg.task,
            f" {cfg.mode}{rank}",
            f"{trainable:,}",
            budget,
            budget // rollout,
            rollout,
            cfg.eval_every,
            model.num_timesteps,
            self.run.path,
        )

    @property
    def solved(self) -> bool:
        """Whether the run has reached its success threshold and stops there."""
        return self.state.timesteps_to_success is not None and self.cfg.early_stop

    def restore(self) -> None:
        """Continue from the last checkpoint: the full one if present, else the light one.

        :raises CheckpointError: the checkpoint is unreadable or belongs to another run.
        """
        full = self.run.has_full_checkpoint()
        ck = load_checkpoint(self.run.checkpoints) if full else load_light(self.run.path)
        config = ck.state.get("config", {})
        if config.get("task") != self.cfg.task or config.get("mode") != self.cfg.mode:
            raise CheckpointError(f"checkpoint in {self.run.path} is for {config}, not this run")
        if full:
            try:
                self.model.policy.load_state_dict(ck.policy)
                self.model.policy.optimizer.load_state_dict(ck.optimizer)
            except (RuntimeError, ValueError, KeyError) as e:
                raise CheckpointError(f"checkpoint in {self.run.path} does not fit this run: {e}") from None
        else:
            _load_trainable(self.model, ck.trainable, self.run)
            logger.warning(
                "resumed %s from its light checkpoint (no optimizer state): Adam moments restart", self.run.path
            )
        restore_vecnormalize(self.venv, ck.vecnorm_arrays, ck.state["vecnormalize"])
        training_counters(self.model, restore=ck.state)
        self.state = RunState.from_json(ck.state["run"])
        logger.info("resumed %s at %d timesteps", self.run.path, self.model.num_timesteps)

    def checkpoint(self) -> None:
        """Save a full checkpoint (and, for a LoRA run, the light one that git can carry)."""
        snapshot = {"config": self.cfg.to_json(), "run": self.state.to_json()}
        save_checkpoint(self.run.checkpoints, self.model, self.venv, snapshot)
        if self.cfg.mode == "lora":
            save_light(self.run.path, self.model, self.venv, snapshot)

    def eval_scalars(self) -> dict[str, float]:
        """The last evaluation as logger scalars: ``eval/success``, its 95% Wilson interval
        (``eval/success_lo``, ``eval/success_hi``) and ``eval/episodes`` (empty before one)."""
        if not self.state.curve:
            return {}
        point = self.state.curve[-1]
        lo, hi = wilson_interval(point["successes"], point["episodes"])
        return {
            "eval/success": point["success_rate"],
            "eval/success_lo": lo,
            "eval/success_hi": hi,
            "eval/episodes": point["episodes"],
        }

    def log_eval(self, sb3_log: Any = None) -> None:
        """Record the last evaluation in SB3's logger and write it out at the current step.

        :param sb3_log: the logger (default: the model's, once ``learn`` has set it up; without
            one nothing is recorded).
        """
        sb3_log = sb3_log if sb3_log is not None else getattr(self.model, "_logger", None)
        if sb3_log is None:
            return
        for key, value in self.eval_scalars().items():
            sb3_log.record(key, value)
        sb3_log.dump(step=int(self.model.num_timesteps))

    def eval_due(self, num_timesteps: int) -> bool:
        """Whether an evaluation is due: none yet, or ``eval_every`` steps since the last one."""
        last = self.state.last_eval_at
        return last is None or num_timesteps >= last + self.cfg.eval_every

    def evaluate(self, screen: bool | None = None) -> bool:
        """Evaluate the current policy and record the point on the curve.

        :param screen: end early once the threshold is out of reach; defaults to ``cfg.eval_screen``.
        :return: True if the success threshold is reached.
        """
        cfg, model, state = self.cfg, self.model, self.state
        screen = cfg.eval_screen if screen is None else screen
        t0 = time.perf_counter()
        model.policy.set_training_mode(False)
        result = evaluate(
            make_actor(model.policy, ObsNorm.from_vecnormalize(self.venv)),
            cfg.task,
            episodes=cfg.eval_episodes,
            seed=cfg.resolved_eval_seed,
            abort_below=cfg.success_threshold if screen else None,
            gym_env=cfg.env,
        )
        dt = time.perf_counter() - t0
        state.eval_seconds += dt
        point: dict[str, Any] = {
            "timesteps": int(model.num_timesteps),
            "success_rate": result.success_rate,
            "successes": int(sum(result.successes)),
            "episodes": result.episodes,
            "eval_seconds": round(dt, 2),
            "mean_return": round(result.mean_return, 3),
        }
        if result.aborted:
            point["aborted"] = True  # the bar was out of reach after these episodes
        state.curve.append(point)
        state.last_eval_at = int(model.num_timesteps)
        reached = not result.aborted and result.success_rate >= cfg.success_threshold
        if reached and state.timesteps_to_success is None:
            state.timesteps_to_success = int(model.num_timesteps)
        logger.info(
            "%s %s t=%d eval success %.2f (%d/%d%s) in %.1fs",
            cfg.task,
            cfg.mode,
            model.num_timesteps,
            result.success_rate,
            point["successes"],
            result.episodes,
            ", bar out of reach" if result.aborted else "",
            dt,
        )
        return reached
