"""A LoRA-capable SB3 ``ActorCriticPolicy``, and the activation classes of the policy network.

:class:`LoRAActorCriticPolicy` extends SB3's policy through its ``_build`` hook: SB3 builds
the MLPs and heads as usual, then the Linear layers named by the policy's
:class:`~policylib.lora.config.LoraConfig` are wrapped with
:class:`~policylib.lora.layer.LoRALinear`, everything except the LoRA tensors and ``log_std`` is
frozen, and the optimizer is rebuilt over the trainable parameters only (so Adam keeps
state for those alone).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
import torch.nn as nn
from stable_baselines3.common.policies import ActorCriticPolicy

from policylib.errors import ConfigError
from policylib.lora.config import LoraConfig
from policylib.lora.layer import inject_lora, lora_layers
from policylib.spec import ACTIVATIONS, is_critic

#: The ``torch.nn`` module class of each activation name in :data:`policylib.spec.ACTIVATIONS`.
ACTIVATION_CLASSES: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}


def activation_class(name: str) -> type[nn.Module]:
    """The ``torch.nn`` module class of an activation name (``"tanh"``, ``"relu"``).

    :raises ConfigError: if the name is not in :data:`policylib.spec.ACTIVATIONS`.
    """
    if name not in ACTIVATIONS:
        raise ConfigError(f"activation must be one of {list(ACTIVATIONS)}, got {name!r}")
    return ACTIVATION_CLASSES[name]


class LoRAActorCriticPolicy(ActorCriticPolicy):
    """SB3 actor-critic policy whose chosen Linear layers carry LoRA updates.

    Accepts every ``ActorCriticPolicy`` argument plus:

    :param lora_config: the LoRA settings (``r``, ``lora_alpha``, ``target_modules``).
    :param train_log_std: keep ``log_std`` trainable (the paper's configuration).
    """

    def __init__(self, *args: Any, lora_config: LoraConfig, train_log_std: bool = True, **kwargs: Any) -> None:
        # _build() runs inside super().__init__, so these must exist first.
        if not isinstance(lora_config, LoraConfig):
            raise ConfigError(f"lora_config must be a LoraConfig, got {type(lora_config).__name__}")
        self.lora_config = lora_config
        self.train_log_std = train_log_std
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Callable[[float], float]) -> None:
        # SB3 has no public hook between building the network and building its optimizer;
        # ``_build`` is where its own subclasses add layers, so the LoRA wrappers go in here.
        super()._build(lr_schedule)
        cfg = self.lora_config
        inject_lora(self, cfg.target_modules, cfg.r, cfg.lora_alpha)
        for name, p in self.named_parameters():
            p.requires_grad_(".lora_" in name or (name == "log_std" and self.train_log_std))
        self.optimizer = self.optimizer_class(
            [p for p in self.parameters() if p.requires_grad], lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def set_training_mode(self, mode: bool) -> None:
        """SB3's switch between rollouts (False) and updates (True).

        For rollouts the LoRA layers use a merged snapshot of ``W + delta`` (one matmul per
        layer, as fast as the plain policy); for updates the snapshot is dropped and the
        low-rank path runs with autograd. ``base_layer`` weights are never modified.
        """
        super().set_training_mode(mode)
        for layer in lora_layers(self).values():
            if mode:
                layer.release_inference()
            else:
                layer.freeze_inference()

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(lora_config=self.lora_config, train_log_std=self.train_log_std)
        return data

    # -- weights ---------------------------------------------------------------------
    def load_base_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        """Load a plain ``ActorCriticPolicy`` state dict into the frozen base weights.

        Keys of wrapped layers are mapped to ``<layer>.base_layer.*``. All keys are checked
        before anything is copied.

        :raises ConfigError: on missing/unexpected keys or shape mismatches.
        """
        own = self.state_dict()
        mapping = {key.replace(".base_layer.", "."): key for key in own if ".lora_" not in key}
        missing = sorted(set(mapping) - set(state))
        unexpected = sorted(set(state) - set(mapping))
        if missing or unexpected:
            raise ConfigError(f"base state dict does not fit: missing {missing}, unexpected {unexpected}")
        for src, dst in mapping.items():
            if tuple(state[src].shape) != tuple(own[dst].shape):
                raise ConfigError(
                    f"base tensor {src} has shape {tuple(state[src].shape)}, expected {tuple(own[dst].shape)}"
                )
        with torch.no_grad():
            for src, dst in mapping.items():
                own[dst].copy_(state[src])

    def lora_state_dict(self, *, actor_only: bool = False) -> dict[str, torch.Tensor]:
        """The adapter's tensors: ``<layer>.lora_A``, ``<layer>.lora_B`` and ``log_std``."""
        out: dict[str, torch.Tensor] = {}
        for name, layer in lora_layers(self).items():
            if actor_only and is_critic(name):
                continue
            out[f"{name}.lora_A"] = layer.lora_A.detach().clone()
            out[f"{name}.lora_B"] = layer.lora_B.detach().clone()
        out["log_std"] = self.log_std.detach().clone()
        return out

    def merged_state_dict(self) -> dict[str, torch.Tensor]:
        """A plain ``ActorCriticPolicy`` state dict with every LoRA update folded in."""
        layers = lora_layers(self)
        out: dict[str, torch.Tensor] = {}
        for key, value in self.state_dict().items():
            if ".lora_" in key:
                continue
            plain = key.replace(".base_layer.", ".")
            layer_name = key.split(".base_layer.")[0] if ".base_layer." in key else None
            value = value.detach().clone()
            if layer_name is not None and key.endswith(".weight") and not layers[layer_name].merged:
                value += layers[layer_name].delta_weight().detach()
            out[plain] = value
        return out


def count_trainable(policy: torch.nn.Module) -> int:
    """Number of parameters with ``requires_grad``."""
    return sum(p.numel() for p in policy.parameters() if p.requires_grad)
