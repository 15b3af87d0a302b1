"""Training checkpoints without pickle: safetensors for tensors, JSON for the rest.

A checkpoint directory holds ``checkpoint-<timesteps>/`` folders and a ``latest.json``
pointer that is replaced atomically after a folder is complete, so a run killed while
saving resumes from the previous complete checkpoint. Each folder holds:

- ``policy.safetensors``: the policy ``state_dict`` (incl. LoRA tensors);
- ``optimizer.safetensors`` + ``optimizer.json``: Adam moments and param groups;
- ``vecnormalize.safetensors`` + the ``vecnormalize`` entry of ``state.json``;
- ``state.json``: timesteps, update count, eval curve and the run's bookkeeping.

Checkpoints carry optimizer state and stay out of git; run records and artifacts do not.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.numpy import load_file as np_load_file
from safetensors.numpy import save_file as np_save_file
from safetensors.torch import load_file, save_file
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecNormalize

from adapters_store.fsio import atomic_write_text, fsync_dir
from policylib.errors import CheckpointError
from policylib.train.rundir import CHECKPOINT_POINTER, LIGHT_DIR, LIGHT_STATE

logger = logging.getLogger(__name__)


#: The training counters a checkpoint keeps: name in the checkpoint -> attribute of the SB3 model.
_COUNTERS = {"num_timesteps": "num_timesteps", "n_updates": "_n_updates", "episode_num": "_episode_num"}


def training_counters(model: PPO, restore: Mapping[str, Any] | None = None) -> dict[str, int]:
    """The progress counters of an SB3 model (after setting them from ``restore``, if given).

    ``num_timesteps`` is public; SB3 has no public way to read or set ``_n_updates`` and
    ``_episode_num``, which a resumed run needs to continue its logs where they were. This
    is the one place that touches them.

    :param model: the PPO model.
    :param restore: ``{"num_timesteps", "n_updates", "episode_num"}`` from a checkpoint.
    :return: the counters, as stored in a checkpoint's ``state.json``.
    """
    if restore is not None:
        for key, attr in _COUNTERS.items():
            setattr(model, attr, int(restore[key]))
    return {key: int(getattr(model, attr)) for key, attr in _COUNTERS.items()}


def _optimizer_to_flat(opt_state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, entry in opt_state["state"].items():
        for k, v in entry.items():
            if isinstance(v, torch.Tensor):
                tensors[f"state.{idx}.{k}"] = v.detach().contiguous()
            else:
                scalars.setdefault(str(idx), {})[k] = v
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in opt_state["param_groups"]]
    return tensors, {"param_groups": groups, "scalars": scalars}


def _optimizer_from_flat(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        _, idx, k = key.split(".", 2)
        state.setdefault(int(idx), {})[k] = v
    for idx, entry in meta.get("scalars", {}).items():
        state.setdefault(int(idx), {}).update(entry)
    groups = [{**g, "betas": tuple(g["betas"])} if "betas" in g else dict(g) for g in meta["param_groups"]]
    return {"state": state, "param_groups": groups}


def vecnormalize_state(venv: VecNormalize) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Arrays and scalars of a ``VecNormalize`` (running stats, returns, settings)."""
    arrays = {
        "obs_rms.mean": np.asarray(venv.obs_rms.mean, dtype=np.float64),
        "obs_rms.var": np.asarray(venv.obs_rms.var, dtype=np.float64),
        "ret_rms.mean": np.asarray(venv.ret_rms.mean, dtype=np.float64).reshape(-1),
        "ret_rms.var": np.asarray(venv.ret_rms.var, dtype=np.float64).reshape(-1),
        "returns": np.asarray(venv.returns, dtype=np.float64).reshape(-1),
    }
    scalars = {
        "obs_count": float(venv.obs_rms.count),
        "ret_count": float(venv.ret_rms.count),
        **{k: float(getattr(venv, k)) for k in ("clip_obs", "clip_reward", "gamma", "epsilon")},
        **{k: bool(getattr(venv, k)) for k in ("norm_obs", "norm_reward")},
    }
    return arrays, scalars


def restore_vecnormalize(venv: VecNormalize, arrays: Mapping[str, np.ndarray], scalars: Mapping[str, Any]) -> None:
    """Inverse of :func:`vecnormalize_state` (shapes must match the env).

    :raises CheckpointError: if the shapes differ (another ``n_envs``).
    """
    if arrays["obs_rms.mean"].shape != venv.obs_rms.mean.shape or arrays["returns"].shape != venv.returns.shape:
        raise CheckpointError(
            f"checkpoint normalization shapes {arrays['obs_rms.mean'].shape}/{arrays['returns'].shape} "
            f"do not match the env {venv.obs_rms.mean.shape}/{venv.returns.shape} (different n_envs?)"
        )
    venv.obs_rms.mean = arrays["obs_rms.mean"].copy()
    venv.obs_rms.var = arrays["obs_rms.var"].copy()
    venv.obs_rms.count = scalars["obs_count"]
    venv.ret_rms.mean = float(arrays["ret_rms.mean"][0])
    venv.ret_rms.var = float(arrays["ret_rms.var"][0])
    venv.ret_rms.count = scalars["ret_count"]
    venv.returns = arrays["returns"].copy()


def _write_state(d: Path, name: str, model: PPO, venv: VecNormalize, state: Mapping[str, Any]) -> None:
    """A checkpoint's ``vecnormalize.safetensors`` and its state file ``name``: ``state``, the training
    counters and the normalization's scalars."""
    arrays, scalars = vecnormalize_state(venv)
    np_save_file(arrays, d / "vecnormalize.safetensors")
    (d / name).write_text(json.dumps(dict(state, **training_counters(model), vecnormalize=scalars), indent=1))


@dataclass
class Checkpoint:
    """A loaded checkpoint."""

    path: Path
    policy: dict[str, torch.Tensor]
    optimizer: dict
    vecnorm_arrays: dict[str, np.ndarray]
    state: dict[str, Any]


def save_checkpoint(root: Path, model: PPO, venv: VecNormalize, state: Mapping[str, Any], keep: int = 1) -> Path:
    """Save ``model``, its ``VecNormalize`` and ``state`` under ``root``.

    The new folder is complete and fsynced before ``latest.json`` points at it; older
    folders beyond ``keep`` are then removed.

    :param root: the checkpoint directory (``checkpoints/`` of a run directory).
    :param model: the PPO model (policy and optimizer are saved).
    :param venv: its normalization wrapper.
    :param state: the run's bookkeeping (JSON).
    :param keep: complete checkpoints to keep.
    :return: the new checkpoint folder.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    name = f"checkpoint-{int(model.num_timesteps):010d}"
    final = root / name
    tmp = root / f".{name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    save_file({k: v.detach().contiguous() for k, v in model.policy.state_dict().items()}, tmp / "policy.safetensors")
    opt_tensors, opt_meta = _optimizer_to_flat(model.policy.optimizer.state_dict())
    save_file(opt_tensors, tmp / "optimizer.safetensors")
    (tmp / "optimizer.json").write_text(json.dumps(opt_meta))
    _write_state(tmp, "state.json", model, venv, state)
    for f in tmp.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
    fsync_dir(tmp)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    fsync_dir(root)
    pointer = {"latest": name, "num_timesteps": int(model.num_timesteps)}
    atomic_write_text(root / CHECKPOINT_POINTER, json.dumps(pointer))
    olds = sorted(p for p in root.glob("checkpoint-*") if p.name != name)
    for old in olds[: max(0, len(olds) - (keep - 1))]:
        shutil.rmtree(old, ignore_errors=True)
    for stale in root.glob(".checkpoint-*.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    logger.info("checkpoint saved: %s", final)
    return final


def load_checkpoint(root: Path) -> Checkpoint:
    """Load the checkpoint ``latest.json`` points at.

    :param root: the checkpoint directory.
    :raises CheckpointError: if there is none or a file is missing or unreadable.
    :return: the checkpoint.
    """
    root = Path(root)
    try:
        pointer = json.loads((root / CHECKPOINT_POINTER).read_text())
        path = root / pointer["latest"]
        policy = load_file(path / "policy.safetensors")
        opt = _optimizer_from_flat(
            load_file(path / "optimizer.safetensors"), json.loads((path / "optimizer.json").read_text())
        )
        arrays = np_load_file(path / "vecnormalize.safetensors")
        state = json.loads((path / "state.json").read_text())
    except FileNotFoundError as e:
        raise CheckpointError(f"no usable checkpoint in {root}: {e.filename} missing") from None
    except (OSError, ValueError, KeyError, SafetensorError) as e:
        raise CheckpointError(f"checkpoint in {root} is unreadable: {e}") from None
    return Checkpoint(path=path, policy=policy, optimizer=opt, vecnorm_arrays=arrays, state=state)


# ---------------------------------------------------------------------------------------
# Light checkpoints: small enough for git, so a LoRA run survives a fresh machine.
def save_light(run_dir: Path, model: PPO, venv: VecNormalize, state: Mapping[str, Any]) -> Path:
    """Save the trainable tensors (LoRA + ``log_std``), normalization and counters, no optimizer.

    At ``r = 8`` the trainable tensors are 32,628 float32 values (about 130 KB). Resuming
    from it restarts Adam's moments; everything else continues where it was.

    :param run_dir: the run directory (the checkpoint goes to its ``resume/``).
    :param model: the PPO model.
    :param venv: its normalization wrapper.
    :param state: the run's bookkeeping (JSON).
    :return: the light checkpoint folder.
    """
    d = Path(run_dir) / LIGHT_DIR
    tmp = Path(run_dir) / f".{LIGHT_DIR}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    trainable = {n: p.detach().contiguous() for n, p in model.policy.named_parameters() if p.requires_grad}
    save_file(trainable, tmp / "trainable.safetensors")
    _write_state(tmp, LIGHT_STATE, model, venv, state)
    old = Path(run_dir) / f".{LIGHT_DIR}.old-{os.getpid()}"
    if d.exists():
        os.replace(d, old)
    os.replace(tmp, d)
    shutil.rmtree(old, ignore_errors=True)
    return d


@dataclass
class LightCheckpoint:
    """A loaded light checkpoint (no optimizer state)."""

    trainable: dict[str, torch.Tensor]
    vecnorm_arrays: dict[str, np.ndarray]
    state: dict[str, Any]


def load_light(run_dir: Path) -> LightCheckpoint:
    """Load a light checkpoint. :raises CheckpointError: missing or unreadable files."""
    d = Path(run_dir) / LIGHT_DIR
    try:
        return LightCheckpoint(
            trainable=load_file(d / "trainable.safetensors"),
            vecnorm_arrays=np_load_file(d / "vecnormalize.safetensors"),
            state=json.loads((d / LIGHT_STATE).read_text()),
        )
    except FileNotFoundError as e:
        raise CheckpointError(f"light checkpoint in {d} is incomplete: {e.filename} missing") from None
    except (OSError, ValueError, SafetensorError) as e:
        raise CheckpointError(f"light checkpoint in {d} is unreadable: {e}") from None


def remove_light(run_dir: Path) -> None:
    """Delete the light checkpoint of a run directory (a finished run keeps only artifacts and record)."""
    shutil.rmtree(Path(run_dir) / LIGHT_DIR, ignore_errors=True)
