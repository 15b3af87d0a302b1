"""Interop with plain stable-baselines3 users.

- :func:`import_sb3` turns a **trusted** SB3 PPO zip (and optionally its ``VecNormalize``
  file) into a policylib base file. SB3's loaders unpickle parts of these files, so this
  is the one path that may run pickle, and only on files the operator vouches for.
- :func:`export_sb3` writes a base (+ adapter, merged) as a plain SB3 PPO zip that
  ``PPO.load`` runs, plus ``<stem>.vecnormalize.pkl`` for the normalization statistics.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3 import PPO

from adapters_store.bounds import MAX_OBS_CLIP
from policylib.errors import AdapterError
from policylib.family import METAWORLD_V3, default_family
from policylib.files.artifacts import (
    AdapterArtifact,
    BaseArtifact,
    ObsNorm,
    build_policy,
    save_base,
    sb3_policy_kwargs,
    spaces_from_meta,
)

logger = logging.getLogger(__name__)


def _spaces_env_class(obs_space: spaces.Box, act_space: spaces.Box) -> type[gym.Env]:
    """A gymnasium env class that only carries spaces (SB3 needs an env to build a PPO object)."""

    class _SpacesEnv(gym.Env):
        observation_space = obs_space
        action_space = act_space

        def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
            return np.zeros(obs_space.shape, np.float32), {}

        def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
            return np.zeros(obs_space.shape, np.float32), 0.0, True, False, {}

    return _SpacesEnv


def import_sb3(
    model_zip: Path, out: Path, vecnormalize: Path | None = None, extra: dict[str, Any] | None = None
) -> str:
    """Convert a trusted SB3 PPO zip into a base file.

    :param model_zip: the SB3 zip (unpickled: trusted files only).
    :param out: the base file to write.
    :param vecnormalize: the run's ``VecNormalize`` pickle (trusted), for the observation statistics.
    :param extra: more metadata (``task``, ...).
    :return: the base's digest.
    :raises AdapterError: unreadable file, non-Box spaces or a policy that is not an MLP
        ``ActorCriticPolicy``.
    """
    from stable_baselines3.common.policies import ActorCriticPolicy

    model_zip = Path(model_zip)
    if not model_zip.is_file():
        raise AdapterError(f"SB3 model not found: {model_zip}")
    try:
        model = PPO.load(model_zip, device="cpu")
    except Exception as e:  # SB3 raises many kinds on a bad zip
        raise AdapterError(f"{model_zip} is not a loadable SB3 PPO zip: {e}") from None
    policy = model.policy
    if type(policy) is not ActorCriticPolicy or len(policy.observation_space.shape) != 1:
        raise AdapterError(f"{model_zip}: only MlpPolicy on flat Box observations can be imported")
    if not isinstance(policy.action_space, spaces.Box) or len(policy.action_space.shape) != 1:
        raise AdapterError(f"{model_zip}: only flat Box action spaces can be imported, got {policy.action_space}")
    if policy.use_sde or policy.squash_output:
        raise AdapterError(f"{model_zip}: gSDE policies (use_sde=True) cannot be imported: train with use_sde=False")
    if vecnormalize is not None:
        norm = _load_vecnormalize(Path(vecnormalize), policy.observation_space)
    else:
        dim = policy.observation_space.shape[0]
        # identity (1/sqrt(1+1e-8) rounds to 1 in float32), clipped at the store's largest clip
        norm = ObsNorm(
            mean=np.zeros(dim, np.float32), var=np.ones(dim, np.float32), count=0.0, clip=MAX_OBS_CLIP, epsilon=1e-8
        )
        logger.warning("no --vecnormalize given: the base will use identity normalization")
    meta = {"imported_from": model_zip.name, "timesteps": int(model.num_timesteps)}
    family = default_family(policy.observation_space.shape[0], policy.action_space.shape[0])
    if family is not METAWORLD_V3:
        meta["family"] = family.to_meta()  # another policy than Meta-World's: any task name, unless --family
    meta.update(extra or {})
    return save_base(Path(out), policy, norm, meta)


def _load_vecnormalize(path: Path, obs_space: spaces.Box) -> ObsNorm:
    import pickle

    if not path.is_file():
        raise AdapterError(f"VecNormalize file not found: {path}")
    try:
        with open(path, "rb") as f:
            vn = pickle.load(f)  # noqa: S301 — trusted SB3 file, by contract of import-base
    except Exception as e:
        raise AdapterError(f"{path} is not a VecNormalize pickle: {e}") from None
    if not hasattr(vn, "obs_rms") or np.shape(vn.obs_rms.mean) != obs_space.shape:
        raise AdapterError(f"{path}: VecNormalize statistics do not match the model's observation space")
    return ObsNorm.from_vecnormalize(vn)


def export_sb3(
    base: BaseArtifact, out: Path, adapter: AdapterArtifact | None = None, *, ppo_kwargs: Mapping[str, Any]
) -> tuple[Path, Path]:
    """Write ``base`` (with ``adapter`` merged) as an SB3 PPO zip and a VecNormalize pickle.

    :param base: the base (not actor-only: SB3's PPO needs the critic).
    :param out: the zip to write; ``<stem>.vecnormalize.pkl`` goes beside it.
    :param adapter: an adapter of ``base`` to merge in, or ``None``.
    :param ppo_kwargs: the PPO hyperparameters recorded in the zip
        (:meth:`policylib.train.hyperparams.PPOHyperparams.ppo_kwargs` of the task).
    :raises AdapterError: if ``base`` is actor-only.
    :return: (zip path, vecnormalize path).
    """
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    if base.actor_only:
        raise AdapterError("an actor-only base cannot be exported as a full SB3 PPO model")
    obs_space, act_space = spaces_from_meta(base.meta)
    venv = DummyVecEnv([_spaces_env_class(obs_space, act_space)])
    model = PPO(
        "MlpPolicy", venv, policy_kwargs=sb3_policy_kwargs(base.meta), device="cpu", verbose=0, **dict(ppo_kwargs)
    )
    model.policy.load_state_dict(build_policy(base, adapter).state_dict())
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    zip_path = out if out.suffix == ".zip" else out.with_suffix(".zip")
    norm = adapter.obs_norm if adapter is not None else base.obs_norm
    vn = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=norm.clip, epsilon=norm.epsilon, training=False)
    norm.to_vecnormalize(vn)
    vn_path = zip_path.with_name(zip_path.stem + ".vecnormalize.pkl")
    vn.save(vn_path)
    return zip_path, vn_path
