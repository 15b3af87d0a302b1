"""Hyperparameter loading: an RL-Zoo style YAML keyed by task, validated with pydantic.

The file is read with :func:`yaml.safe_load` (no object construction, no ``eval`` of
strings); each task's entry is merged over ``default`` and validated by
:class:`PPOHyperparams`, which rejects unknown keys. Values not given are SB3 defaults.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from policylib.errors import ConfigError
from policylib.spec import ACTIVATION, ACTIVATIONS

logger = logging.getLogger(__name__)

DEFAULT_HYPERPARAMS_FILE = Path(__file__).parent / "ppo.yml"


class NetArch(BaseModel):
    """Hidden layer sizes of the actor (``pi``) and critic (``vf``) MLPs."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    pi: list[int] = Field(default_factory=lambda: [64, 64])
    vf: list[int] = Field(default_factory=lambda: [64, 64])

    @field_validator("pi", "vf")
    @classmethod
    def _positive(cls, v: list[int]) -> list[int]:
        if not v or any(int(x) <= 0 for x in v):
            raise ValueError("layer sizes must be a non-empty list of positive integers")
        return v


class PPOHyperparams(BaseModel):
    """PPO settings. Defaults are stable-baselines3's; the YAML holds the paper's values."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    n_envs: int = Field(4, gt=0)
    n_steps: int = Field(2048, gt=0)
    batch_size: int = Field(64, gt=0)
    n_epochs: int = Field(10, gt=0)
    learning_rate: float = Field(3e-4, gt=0)
    gamma: float = Field(0.99, gt=0, le=1)
    gae_lambda: float = Field(0.95, gt=0, le=1)
    clip_range: float = Field(0.2, gt=0)
    ent_coef: float = Field(0.0, ge=0)
    vf_coef: float = Field(0.5, ge=0)
    max_grad_norm: float = Field(0.5, gt=0)
    net_arch: NetArch = Field(default_factory=NetArch)
    activation: str = ACTIVATION
    ortho_init: bool = True
    log_std_init: float = 0.0
    norm_obs: bool = True
    norm_reward: bool = True
    clip_obs: float = Field(10.0, gt=0)

    @field_validator("activation")
    @classmethod
    def _activation(cls, v: str) -> str:
        if v not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {list(ACTIVATIONS)}")
        return v

    @property
    def rollout_size(self) -> int:
        """Steps per rollout, over all envs (``n_steps * n_envs``)."""
        return self.n_steps * self.n_envs

    def ppo_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :class:`stable_baselines3.PPO` (everything but env/policy)."""
        return dict(
            n_steps=self.n_steps,
            batch_size=self.batch_size,
            n_epochs=self.n_epochs,
            learning_rate=self.learning_rate,
            gamma=self.gamma,
            gae_lambda=self.gae_lambda,
            clip_range=self.clip_range,
            ent_coef=self.ent_coef,
            vf_coef=self.vf_coef,
            max_grad_norm=self.max_grad_norm,
        )

    def policy_kwargs(self) -> dict[str, Any]:
        """``policy_kwargs`` for SB3's ``ActorCriticPolicy``."""
        from policylib.lora.policy import activation_class  # torch loads with the policy, not with the YAML

        return dict(
            net_arch=dict(pi=list(self.net_arch.pi), vf=list(self.net_arch.vf)),
            activation_fn=activation_class(self.activation),
            ortho_init=self.ortho_init,
            log_std_init=self.log_std_init,
        )


def deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_hyperparams(task: str, path: Path | None = None) -> PPOHyperparams:
    """Load the hyperparameters for ``task``: the ``default`` entry merged with the task's.

    :param task: Meta-World task name (need not have its own entry).
    :param path: YAML file; defaults to the packaged ``policylib/train/ppo.yml``.
    :raises ConfigError: unreadable YAML, no ``default`` entry, or invalid values.
    :return: the validated hyperparameters.
    """
    from policylib.trust.keys import read_bounded

    path = Path(path) if path is not None else DEFAULT_HYPERPARAMS_FILE
    text = read_bounded(path, 1 << 20, "hyperparameters file").decode("utf-8", "replace")  # a FIFO: refused
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"cannot read hyperparameters {path}: {e}") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("default"), dict):
        raise ConfigError(f"{path}: expected a mapping with a 'default' entry")
    entry = raw.get(task) or {}
    if not isinstance(entry, dict):
        raise ConfigError(f"{path}: entry {task!r} must be a mapping")
    merged = deep_merge(raw["default"], entry)
    try:
        return PPOHyperparams.model_validate(merged)
    except ValidationError as e:
        first = e.errors()[0]
        loc = ".".join(str(x) for x in first["loc"])
        raise ConfigError(f"{path}: {task}: {loc}: {first['msg']}") from None
