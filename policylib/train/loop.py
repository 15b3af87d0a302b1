"""Base training and fine-tuning, with early stopping, checkpoints, resume and run records.

Read top to bottom, :func:`train` is the whole pipeline:

1. set up a :class:`~policylib.train.session.TrainingSession`: 4 Meta-World envs under
   ``VecNormalize`` (obs and reward), a PPO model with the paper's hyperparameters, started
   from the base (fine-tunes) or from the last checkpoint (``--resume``);
2. ``model.learn`` with a callback that, after every ``eval_every`` steps (at the next
   rollout boundary), runs a 50-episode deterministic evaluation, saves a checkpoint and
   stops early at ``success >= 0.98``; SIGINT/SIGTERM stop after saving;
3. a final full evaluation at the budget, a last checkpoint, then the artifacts (base/full
   file, or adapter + actor-only adapter) and ``run.json``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from typing import Any

from adapters_store.fsio import atomic_write_text
from policylib.train.callbacks import EvalCheckpointCallback, SignalLatch
from policylib.train.checkpoint import remove_light
from policylib.train.config import TrainConfig
from policylib.train.record import run_record, run_status, write_artifacts
from policylib.train.rundir import RunDir
from policylib.train.session import TrainingSession

logger = logging.getLogger(__name__)

__all__ = ["RunResult", "TrainConfig", "train_policy"]


@dataclass
class RunResult:
    """What :func:`train` returns: the run record, and the signal that interrupted the run (if any)."""

    record: dict[str, Any]
    interrupted_by: int | None = None


def train_policy(cfg: TrainConfig, *, resume: bool = False, overwrite: bool = False) -> RunResult:
    """Run (or resume) one training run; see the module docstring for the steps.

    The run directory is locked for the duration (:meth:`RunDir.lock`): a second training
    on the same directory fails at once instead of corrupting the first one's checkpoints.

    :param cfg: the run.
    :param resume: continue the run in ``cfg.out`` from its last checkpoint.
    :param overwrite: replace a run that ``cfg.out`` holds (without it, one is refused).
    :raises PolicylibError: (a subclass) on an invalid configuration, base or checkpoint.
    :return: the run record and how it ended.
    """
    cfg.validate()
    run = RunDir(cfg.out)
    with run.lock():
        session = TrainingSession.start(cfg, resume=resume, overwrite=overwrite)
        interrupted_by = _learn(session, resume=resume)
        return _finish(session, interrupted_by)


def _learn(session: TrainingSession, *, resume: bool) -> int | None:
    """Learn until solved, out of budget or interrupted; end with a full evaluation and a checkpoint.

    :return: the signal that interrupted the session, or ``None``.
    """
    cfg, model, state = session.cfg, session.model, session.state
    t_start = time.perf_counter()
    steps_start = model.num_timesteps
    remaining = cfg.timesteps - model.num_timesteps
    solved = session.solved
    with SignalLatch() as stop:
        if remaining > 0 and not solved:
            callback = EvalCheckpointCallback(
                session.eval_due,
                session.evaluate,
                session.checkpoint,
                stop,
                early_stop=cfg.early_stop,
                scalars=session.eval_scalars,
            )
            eval_before = state.eval_seconds
            t0 = time.perf_counter()
            model.learn(
                total_timesteps=remaining,
                callback=callback,
                reset_num_timesteps=not resume,
                progress_bar=cfg.progress_bar,
                tb_log_name=f"{cfg.task}-{cfg.mode}",
            )
            state.train_seconds += (time.perf_counter() - t0) - (state.eval_seconds - eval_before)
            solved = callback.solved
        if stop.signum is None and not solved:
            _final_evaluation(session)
        state.wall_seconds += time.perf_counter() - t_start
        session.checkpoint()
    logger.info("session: %d steps in %.0fs", model.num_timesteps - steps_start, time.perf_counter() - t_start)
    return stop.signum


def _final_evaluation(session: TrainingSession) -> None:
    """A full (unscreened) evaluation at the budget, if the last one is stale or was cut short."""
    state, now = session.state, session.model.num_timesteps
    if state.last_eval_at == now:
        if not (state.curve and state.curve[-1].get("aborted")):
            return
        state.curve.pop()  # an evaluation screened out early: replaced by the full one at the same step
    session.evaluate(screen=False)
    session.log_eval()


def _finish(session: TrainingSession, interrupted_by: int | None) -> RunResult:
    """Write the artifacts (unless interrupted) and the run record."""
    status = run_status(session, interrupted_by)
    artifacts: dict[str, str] = {}
    if interrupted_by is None:
        artifacts = write_artifacts(session)
        remove_light(session.run.path)  # finished: the artifacts and run.json are what stays
    record = run_record(session, status, artifacts)
    session.run.path.mkdir(parents=True, exist_ok=True)
    atomic_write_text(session.run.record, json.dumps(record, indent=1) + "\n")
    logger.info("run record: %s (%s)", session.run.record, status)
    return RunResult(record=record, interrupted_by=interrupted_by)
