"""Named training recipes (``policylib finetune --preset NAME``): candidate changes to the paper's configuration.

A preset is one named change to how a fine-tune trains, kept in ``presets.yml`` beside the
paper's hyperparameters (``ppo.yml``). The paper's configuration stays the default and the
reproduction condition; a preset's runs are recorded with ``preset`` in their record, so the
report counts them as their own configuration (``lora-8+lora-hi-lr``). A preset may set:

- ``hyperparams``: PPO hyperparameters merged over the task's (``learning_rate``, ``ent_coef``, ...);
- ``lora_alpha_per_r``: ``lora_alpha = lora_alpha_per_r * r`` (the scaling ``lora_alpha / r``);
- ``extra_targets``: LoRA target modules added to the run's (``value_net``: the critic head);
- ``reset_log_std``: start ``log_std`` at the hyperparameters' ``log_std_init`` instead of the base's;
- ``obs_norm_count``: ``rollout`` (the paper's warm start: the base's statistics with the count of one
  rollout, so the task's own take over) or ``base`` (the base's full count: they barely move);
- ``eval_every``: the evaluation interval, unless the command line sets one.

Every preset is validated on load; an unknown name, key or value is a :class:`~policylib.errors.ConfigError`.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from policylib.errors import ConfigError
from policylib.lora.config import LoraConfig, validate_target_modules
from policylib.train.hyperparams import PPOHyperparams, deep_merge

__all__ = ["PRESETS_FILE", "Preset", "get_preset", "load_presets"]

#: The packaged presets.
PRESETS_FILE = Path(__file__).parent / "presets.yml"


class Preset(BaseModel):
    """One named recipe (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    about: str = Field(min_length=1)
    hyperparams: dict[str, Any] = Field(default_factory=dict)
    lora_alpha_per_r: float | None = Field(None, gt=0)
    extra_targets: tuple[str, ...] = ()
    reset_log_std: bool = False
    obs_norm_count: Literal["rollout", "base"] = "rollout"
    eval_every: int | None = Field(None, gt=0)

    @property
    def changes_lora(self) -> bool:
        """Whether the preset changes the LoRA settings (so applies to ``lora`` runs only)."""
        return self.lora_alpha_per_r is not None or bool(self.extra_targets)

    def apply_hyperparams(self, hp: PPOHyperparams) -> PPOHyperparams:
        """``hp`` with the preset's hyperparameters merged over it.

        :raises ConfigError: a key or value PPO does not take.
        """
        if not self.hyperparams:
            return hp
        try:
            return PPOHyperparams.model_validate(deep_merge(hp.model_dump(), self.hyperparams))
        except ValidationError as e:
            first = e.errors()[0]
            raise ConfigError(f"preset hyperparams: {'.'.join(map(str, first['loc']))}: {first['msg']}") from None

    def apply_lora(self, cfg: LoraConfig) -> LoraConfig:
        """``cfg`` with the preset's scaling and extra target modules.

        :raises ConfigError: an unknown target module.
        """
        if not self.changes_lora:
            return cfg
        targets = list(cfg.target_modules) + [t for t in self.extra_targets if t not in cfg.target_modules]
        alpha = cfg.lora_alpha if self.lora_alpha_per_r is None else self.lora_alpha_per_r * cfg.r
        return LoraConfig(r=cfg.r, lora_alpha=alpha, target_modules=validate_target_modules(targets))


def load_presets(path: Path | None = None) -> dict[str, Preset]:
    """Read and validate a presets file (default: the packaged ``presets.yml``).

    :raises ConfigError: unreadable YAML, or an invalid preset.
    :return: name -> preset.
    """
    path = Path(path) if path is not None else PRESETS_FILE
    return dict(_load(path.resolve()))


@functools.lru_cache(maxsize=8)
def _load(path: Path) -> tuple[tuple[str, Preset], ...]:
    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"cannot read presets {path}: {e}") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping of preset names to presets")
    out = []
    for name, body in raw.items():
        try:
            preset = Preset.model_validate(body)
        except ValidationError as e:
            first = e.errors()[0]
            raise ConfigError(f"{path}: preset {name}: {'.'.join(map(str, first['loc']))}: {first['msg']}") from None
        for t in preset.extra_targets:
            validate_target_modules([t])
        out.append((str(name), preset))
    return tuple(out)


def get_preset(name: str, path: Path | None = None) -> Preset:
    """The preset called ``name``.

    :raises ConfigError: no such preset (the message lists the known ones).
    """
    presets = load_presets(path)
    if name not in presets:
        raise ConfigError(f"unknown preset {name!r}; known presets: {', '.join(presets) or 'none'}")
    return presets[name]
