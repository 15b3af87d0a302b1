"""The end of a run: its artifacts (base, full fine-tune or adapters) and its run record (``run.json``)."""

from __future__ import annotations

import logging
import platform
from typing import Any

from policylib import __version__
from policylib.files.artifacts import ObsNorm, save_adapter, save_base
from policylib.stats import wilson_interval
from policylib.train.presets import get_preset
from policylib.train.rundir import ACTOR_ADAPTER_FILE, ADAPTER_FILE, BASE_FILE, POLICY_FILE
from policylib.train.session import TrainingSession

logger = logging.getLogger(__name__)


def write_artifacts(session: TrainingSession) -> dict[str, str]:
    """Write the run's policy files into its directory.

    ``base`` / ``scratch``: ``base.safetensors``; ``full``: ``policy.safetensors`` (the base
    format, naming its parent base); ``lora``: ``adapter.safetensors`` and its actor-only form
    ``adapter.actor.safetensors``.

    :return: file name -> digest.
    """
    cfg, model, base = session.cfg, session.model, session.base
    norm = ObsNorm.from_vecnormalize(session.venv)
    final = session.state.curve[-1] if session.state.curve else {}
    extra: dict[str, Any] = {
        "task": cfg.task,
        "timesteps": int(model.num_timesteps),
        "seed": cfg.seed,
        "eval_success": final.get("success_rate"),
        "eval_episodes": final.get("episodes"),
        "mode": cfg.mode,
    }
    out = session.run.path
    written: dict[str, str] = {}
    if cfg.mode in ("base", "scratch"):
        written[BASE_FILE] = save_base(out / BASE_FILE, model.policy, norm, extra)
    elif cfg.mode == "full":
        extra["parent_base_digest"] = base.digest
        written[POLICY_FILE] = save_base(out / POLICY_FILE, model.policy, norm, extra)
    else:
        written[ADAPTER_FILE] = save_adapter(out / ADAPTER_FILE, model.policy, norm, base.digest, extra)
        written[ACTOR_ADAPTER_FILE] = save_adapter(
            out / ACTOR_ADAPTER_FILE, model.policy, norm, base.digest, extra, actor_only=True
        )
    for name, digest in written.items():
        logger.info("wrote %s (%s)", out / name, digest)
    return written


def run_status(session: TrainingSession, interrupted_by: int | None) -> str:
    """``interrupted``, ``solved`` or ``budget_exhausted``."""
    if interrupted_by is not None:
        return "interrupted"
    return "solved" if session.state.timesteps_to_success is not None else "budget_exhausted"


def run_record(session: TrainingSession, status: str, artifacts: dict[str, str]) -> dict[str, Any]:
    """The run record (``run.json``): configuration, outcome, evaluation curve, timings, artifacts.

    ``r`` is the LoRA ``r`` (``None`` for other modes; older records call it ``rank``, and
    :func:`policylib.lora.config.record_r` reads either); ``lora_config`` holds the full LoRA settings.
    """
    cfg, model, state, hp = session.cfg, session.model, session.state, session.hp
    final = state.curve[-1] if state.curve else None
    lora = cfg.lora_config
    return {
        "policylib_version": __version__,
        "status": status,
        "task": cfg.task,
        "mode": cfg.mode,
        "r": None if lora is None else lora.r,
        "lora_config": None if lora is None else lora.to_meta(),
        "seed": cfg.seed,
        "preset": cfg.preset,
        "recipe": None if cfg.preset is None else get_preset(cfg.preset).model_dump(mode="json"),
        "config": cfg.to_json(),
        "hyperparameters": hp.model_dump(),
        "timesteps": int(model.num_timesteps),
        "budget": cfg.timesteps,
        "timesteps_to_success": state.timesteps_to_success,
        "success_threshold": cfg.success_threshold,
        "final_eval": None
        if final is None
        else dict(final, wilson95=list(wilson_interval(final["successes"], final["episodes"]))),
        "eval_curve": state.curve,
        "eval_seed": cfg.resolved_eval_seed,
        "wall_seconds": round(state.wall_seconds, 1),
        "train_seconds": round(state.train_seconds, 1),
        "eval_seconds": round(state.eval_seconds, 1),
        "env_steps_per_second": round(model.num_timesteps / state.train_seconds, 1)
        if state.train_seconds > 0
        else None,
        "rollout_size": hp.rollout_size,
        "sessions": state.sessions,
        "base_digest": None if session.base is None else session.base.digest,
        "artifacts": artifacts,
        "machine": {"python": platform.python_version(), "platform": platform.platform(), "torch_threads": cfg.threads},
    }
