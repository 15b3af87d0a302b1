"""The LoRA settings of a policy, in PEFT's vocabulary: :class:`LoraConfig`.

Every LoRA setting lives here: the rank ``r``, ``lora_alpha`` (so ``scaling = lora_alpha / r``)
and the ``target_modules`` (dotted names of the SB3 policy's Linear layers). The policy
(:class:`~policylib.lora.policy.LoRAActorCriticPolicy`), the training configuration and
the adapter file's metadata (``lora_config``, see :mod:`adapters_store.formats`) all hold
one, so they cannot disagree::

    cfg = LoraConfig(r=8)            # lora_alpha = r (scaling 1), the paper's six hidden layers
    cfg.to_meta()                    # {"r": 8, "lora_alpha": 8.0, "target_modules": [...]}
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from adapters_store import formats
from adapters_store.errors import StoreError
from policylib.errors import AdapterError, ConfigError
from policylib.spec import HEAD_TARGETS, PAPER_LORA_TARGETS, is_critic

#: Module names a LoRA target may have: the hidden Linear layers of the actor and critic, and the heads.
KNOWN_TARGET_MODULES: tuple[str, ...] = PAPER_LORA_TARGETS + HEAD_TARGETS


def validate_r(r: object) -> int:
    """Check a LoRA rank ``r``: a positive integer (not a bool, not a string).

    :param r: the value to check.
    :raises ConfigError: if ``r`` is not an int or is <= 0.
    :return: ``r``.
    """
    if isinstance(r, bool) or not isinstance(r, int) or r <= 0:
        raise ConfigError(f"LoRA r must be a positive integer, got {r!r}")
    return r


def validate_lora_alpha(lora_alpha: object, r: int) -> float:
    """Check ``lora_alpha`` (a finite number > 0); ``None`` means ``r`` (scaling 1).

    :param lora_alpha: the value to check, or ``None``.
    :param r: the (valid) rank, the default of ``lora_alpha``.
    :raises ConfigError: if ``lora_alpha`` is not a finite positive number.
    :return: ``lora_alpha`` as a float.
    """
    value = r if lora_alpha is None else lora_alpha
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"lora_alpha must be a positive number, got {lora_alpha!r}")
    return float(value)


def validate_target_modules(target_modules: object) -> tuple[str, ...]:
    """Check LoRA target module names against the SB3 MLP layout (before building anything).

    :param target_modules: a non-empty sequence of distinct names from :data:`KNOWN_TARGET_MODULES`.
    :raises ConfigError: empty, not a sequence of strings, duplicates or unknown names.
    :return: the names as a tuple.
    """
    if isinstance(target_modules, str) or not isinstance(target_modules, Sequence):
        raise ConfigError(f"LoRA target_modules must be a list of module names, got {target_modules!r}")
    names = tuple(target_modules)
    if not names:
        raise ConfigError("LoRA needs at least one target module")
    if not all(isinstance(n, str) for n in names):
        raise ConfigError(f"LoRA target_modules must be module names (strings), got {list(names)!r}")
    unknown = [n for n in names if n not in KNOWN_TARGET_MODULES]
    if unknown:
        raise ConfigError(
            f"invalid LoRA target_modules {unknown}: unknown module name(s); valid: {', '.join(KNOWN_TARGET_MODULES)}"
        )
    if len(set(names)) != len(names):
        raise ConfigError(f"duplicate LoRA target_modules in {list(names)}")
    return names


def _config_error(e: ValidationError) -> ConfigError:
    """The :class:`ConfigError` behind a pydantic error (its own message), or a summary of it."""
    first = e.errors()[0]
    cause = (first.get("ctx") or {}).get("error")
    if isinstance(cause, ConfigError):
        return cause
    loc = ".".join(str(x) for x in first["loc"]) or "LoRA config"
    return ConfigError(f"invalid LoRA config: {loc}: {first['msg']}")


class LoraConfig(BaseModel):
    """LoRA settings of a policy (frozen, validated on construction).

    :param r: rank of every adapted layer (> 0).
    :param lora_alpha: scale numerator, ``scaling = lora_alpha / r``; defaults to ``r``
        (scaling 1, the paper's ``h = W x + B A x``).
    :param target_modules: dotted names of the Linear layers to adapt; defaults to
        :data:`policylib.spec.PAPER_LORA_TARGETS` (the six hidden layers, heads frozen).
    :raises ConfigError: on an invalid value or an unknown key.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    r: int = Field(gt=0)
    lora_alpha: float = Field(gt=0)
    target_modules: tuple[str, ...] = PAPER_LORA_TARGETS

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as e:
            raise _config_error(e) from None

    @classmethod
    def model_validate(cls, obj: Any, *args: Any, **kwargs: Any) -> LoraConfig:
        """Validate a mapping into a config (as the constructor does).

        :raises ConfigError: on an invalid value or an unknown key.
        """
        try:
            return super().model_validate(obj, *args, **kwargs)
        except ValidationError as e:
            raise _config_error(e) from None

    @model_validator(mode="before")
    @classmethod
    def _validate(cls, data: Any) -> Any:
        if not isinstance(data, Mapping):
            raise ConfigError(f"a LoRA config must be a mapping, got {type(data).__name__}")
        out = dict(data)
        out["r"] = validate_r(out.get("r"))
        out["lora_alpha"] = validate_lora_alpha(out.get("lora_alpha"), out["r"])
        out["target_modules"] = validate_target_modules(out.get("target_modules", PAPER_LORA_TARGETS))
        return out

    @property
    def scaling(self) -> float:
        """``lora_alpha / r``, the factor of every update ``B A``."""
        return self.lora_alpha / self.r

    def actor_only(self) -> LoraConfig:
        """The same settings without the critic's target modules (what an actor-only adapter holds).

        :raises ConfigError: if every target belongs to the critic.
        """
        actor = [t for t in self.target_modules if not is_critic(t)]
        if not actor:
            raise ConfigError(
                f"an actor-only adapter needs an actor target; {list(self.target_modules)} are critic modules"
            )
        return LoraConfig(r=self.r, lora_alpha=self.lora_alpha, target_modules=actor)

    def to_meta(self) -> dict[str, Any]:
        """The ``lora_config`` object of an adapter file's metadata: ``{"r", "lora_alpha", "target_modules"}``."""
        return {"r": self.r, "lora_alpha": self.lora_alpha, "target_modules": list(self.target_modules)}

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> LoraConfig:
        """The LoRA settings recorded in an adapter's metadata (either format version).

        :param meta: the adapter's decoded ``policylib.meta`` object.
        :raises AdapterError: if the metadata holds no valid LoRA settings.
        :return: the settings.
        """
        try:
            settings = formats.lora_config(meta)
            return cls(**settings)
        except (StoreError, ConfigError) as e:
            raise AdapterError(f"adapter metadata: {e}") from None


def record_r(record: Mapping[str, Any]) -> int | None:
    """The LoRA ``r`` of a run record (``run.json``) of any age.

    A record says ``r``; older ones say it only in ``lora_config`` (top level or in
    ``config``) or as the flat ``rank`` (top level or in ``config``), and are read as well.

    :param record: the decoded run record.
    :return: ``r``, or ``None`` for a run without LoRA.
    """
    config = record.get("config") or {}
    for holder in (record, config):
        lc = holder.get("lora_config")
        if isinstance(lc, Mapping) and lc.get("r") is not None:
            return int(lc["r"])
    r = record.get("r", record.get("rank", config.get("rank")))
    return None if r is None else int(r)
