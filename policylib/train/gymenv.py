"""Any Gymnasium environment as a training and evaluation target (``finetune --env``, ``eval --env``).

An :class:`EnvSpec` names the environment (a registered Gymnasium id such as ``Pendulum-v1``,
or ``module:Class``), its keyword arguments (``--env-kwargs g=12``) and how an episode counts
as a success (:class:`SuccessRule`): ``info["success"]`` or ``info["is_success"]`` reaching 1
at any step (the keys are configurable), or an episode return at or above a threshold.

Meta-World tasks need none of this: without an :class:`EnvSpec` the trainer and the
evaluation build Meta-World's MT1 envs (:mod:`policylib.train.envs`).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import yaml

from policylib.errors import ConfigError

__all__ = ["DEFAULT_SUCCESS_KEYS", "EnvSpec", "SuccessRule", "parse_env_kwargs"]

#: The info keys read for success by default (Meta-World's, then the Gymnasium-Robotics one).
DEFAULT_SUCCESS_KEYS: tuple[str, ...] = ("success", "is_success")
#: Step cap of one evaluation episode of an env without a time limit of its own.
MAX_EPISODE_STEPS = 100_000


@dataclass(frozen=True)
class SuccessRule:
    """When an episode succeeds: an info key reaching 1 at any step, or a return at or above ``min_return``.

    :param info_keys: the info keys to read (the first present counts); ignored with ``min_return``.
    :param min_return: an episode-return threshold (``None``: success comes from ``info``).
    """

    info_keys: tuple[str, ...] = DEFAULT_SUCCESS_KEYS
    min_return: float | None = None

    def __post_init__(self) -> None:
        if self.min_return is not None and not math.isfinite(self.min_return):
            raise ConfigError(f"the success return threshold must be a finite number, got {self.min_return}")
        if self.min_return is None and not self.info_keys:
            raise ConfigError("a success rule needs info keys or a return threshold")

    @property
    def by_return(self) -> bool:
        """Whether success comes from the episode return (the episode then always runs to its end)."""
        return self.min_return is not None

    def step_success(self, info: Mapping[str, Any]) -> bool:
        """Whether one step's ``info`` says the task is done (always ``False`` for a return rule)."""
        if self.min_return is not None:
            return False
        for k in self.info_keys:
            if k in info:
                return float(info[k]) >= 1.0
        return False

    def episode_success(self, hit: bool, episode_return: float) -> bool:
        """Whether an episode succeeded: ``hit`` (an info key reached 1) or its return is high enough."""
        return episode_return >= self.min_return if self.min_return is not None else hit

    def describe(self) -> str:
        """One phrase for records and listings."""
        if self.min_return is not None:
            return f"episode return >= {self.min_return:g}"
        return " or ".join(f'info["{k}"] >= 1' for k in self.info_keys) + " at any step"

    def to_json(self) -> dict[str, Any]:
        return {"info_keys": list(self.info_keys), "min_return": self.min_return}


def _value(text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def parse_env_kwargs(items: Iterable[str]) -> dict[str, Any]:
    """``["g=12", "render_mode=rgb_array"]`` as keyword arguments (values read as YAML scalars: 12 is a number).

    :raises ConfigError: an item without ``=``.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip().isidentifier():
            raise ConfigError(f"--env-kwargs takes NAME=VALUE, got {item!r}")
        out[key.strip()] = _value(text.strip())
    return out


@dataclass(frozen=True)
class EnvSpec:
    """A Gymnasium environment to train and evaluate on.

    :param id: a registered id (``Pendulum-v1``, ``my_pkg/MyEnv-v0``) or ``module:Class``.
    :param kwargs: keyword arguments of the environment.
    :param success: how an episode counts as a success.
    """

    id: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    success: SuccessRule = field(default_factory=SuccessRule)

    def _factory(self) -> Any:
        if ":" in self.id and "/" not in self.id.split(":")[0]:
            module, _, name = self.id.partition(":")
            try:
                return getattr(importlib.import_module(module), name)
            except (ImportError, AttributeError) as e:
                raise ConfigError(f"--env {self.id}: cannot import {name} from {module}: {e}") from None
        return None

    def make(self, seed: int | None = None) -> gym.Env:
        """Build one environment (its first reset seeded with ``seed``).

        :raises ConfigError: an unknown id, an unimportable class, bad kwargs, or spaces other than flat Boxes.
        """
        cls = self._factory()
        try:
            env = cls(**self.kwargs) if cls is not None else gym.make(self.id, disable_env_checker=True, **self.kwargs)
        except gym.error.Error as e:
            raise ConfigError(f"--env {self.id}: {e}") from None
        except TypeError as e:
            raise ConfigError(f"--env {self.id} {self.kwargs}: {e}") from None
        for what, space in (("observation", env.observation_space), ("action", env.action_space)):
            if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
                env.close()
                raise ConfigError(f"--env {self.id}: the {what} space must be a flat Box, got {space}")
        if seed is not None:
            env.reset(seed=seed)
            env.action_space.seed(seed)
        return env

    def max_steps(self, env: gym.Env) -> int:
        """The step cap of an evaluation episode: the env's time limit, else :data:`MAX_EPISODE_STEPS`."""
        spec = getattr(env, "spec", None)
        return int(getattr(spec, "max_episode_steps", None) or MAX_EPISODE_STEPS)

    def describe(self) -> str:
        kw = ", ".join(f"{k}={v}" for k, v in sorted(self.kwargs.items()))
        return f"{self.id}({kw})" if kw else self.id

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "kwargs": dict(self.kwargs), "success": self.success.to_json()}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> EnvSpec:
        s = d.get("success") or {}
        rule = SuccessRule(tuple(s.get("info_keys") or DEFAULT_SUCCESS_KEYS), s.get("min_return"))
        return cls(str(d["id"]), dict(d.get("kwargs") or {}), rule)
