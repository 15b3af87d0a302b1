"""Low-rank adaptation of ``nn.Linear`` layers, in PEFT's vocabulary.

A :class:`LoRALinear` wraps a frozen ``base_layer`` and adds ``lora_B @ lora_A`` scaled by
``scaling = lora_alpha / r``::

    h = base_layer(x) + scaling * (x @ lora_A.T) @ lora_B.T

``lora_B`` starts at zero, so a fresh adapter is an exact no-op. With the default
``lora_alpha = r`` the scaling is 1, which is the paper's ``h = base(x) + up(down(x))``.
:meth:`LoRALinear.merge` folds the update into the base weight (for serving or export).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
import torch.nn as nn
import torch.nn.functional as F

from policylib.errors import ConfigError
from policylib.lora.config import validate_lora_alpha, validate_r


class LoRALinear(nn.Module):
    """A frozen ``nn.Linear`` plus a trainable rank-``r`` update.

    :param base_layer: the layer to adapt; its parameters are frozen (``requires_grad=False``).
    :param r: rank of the update (> 0).
    :param lora_alpha: scale numerator; ``scaling = lora_alpha / r``. Defaults to ``r``.
    :raises ConfigError: if ``base_layer`` is not an ``nn.Linear``, or ``r`` or ``lora_alpha`` is invalid.
    """

    def __init__(self, base_layer: nn.Linear, r: int, lora_alpha: float | None = None) -> None:
        super().__init__()
        if not isinstance(base_layer, nn.Linear):
            raise ConfigError(f"LoRA needs an nn.Linear, got {type(base_layer).__name__}")
        alpha = validate_lora_alpha(lora_alpha, validate_r(r))
        self.base_layer = base_layer
        for p in self.base_layer.parameters():
            p.requires_grad_(False)
        self.r = r
        self.lora_alpha = alpha
        self.scaling = alpha / r
        w = base_layer.weight
        self.lora_A = nn.Parameter(torch.empty(r, base_layer.in_features, dtype=w.dtype, device=w.device))
        self.lora_B = nn.Parameter(torch.zeros(base_layer.out_features, r, dtype=w.dtype, device=w.device))
        # PEFT's default: Kaiming-uniform A, zero B.
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
        self.merged = False
        # Inference-only merged weight (see freeze_inference); never used with grad enabled.
        self._inference_weight: torch.Tensor | None = None

    @property
    def in_features(self) -> int:
        return self.base_layer.in_features

    @property
    def out_features(self) -> int:
        return self.base_layer.out_features

    def delta_weight(self) -> torch.Tensor:
        """The update ``scaling * lora_B @ lora_A`` with the base weight's shape."""
        return (self.lora_B @ self.lora_A) * self.scaling

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.merged:
            return self.base_layer(x)
        w = self._inference_weight
        if w is not None and not torch.is_grad_enabled():
            return F.linear(x, w, self.base_layer.bias)
        out = self.base_layer(x)
        flat = out.reshape(-1, out.shape[-1])
        # one fused op: out + scaling * (x A^T) B^T
        delta_in = x.reshape(-1, x.shape[-1]) @ self.lora_A.T
        return torch.addmm(flat, delta_in, self.lora_B.T, alpha=self.scaling).reshape(out.shape)

    @torch.no_grad()
    def freeze_inference(self) -> None:
        """Cache ``W + delta`` for no-grad forwards (rollouts), leaving ``base_layer`` untouched.

        The cache is a snapshot: call again after the LoRA tensors change, or
        :meth:`release_inference` before training. Forwards with grad enabled ignore it.
        """
        self._inference_weight = (self.base_layer.weight + self.delta_weight()).detach()

    def release_inference(self) -> None:
        """Drop the inference cache (see :meth:`freeze_inference`)."""
        self._inference_weight = None

    @torch.no_grad()
    def merge(self) -> None:
        """Add the update into ``base_layer.weight``; forward then costs one matmul."""
        if self.merged:
            raise RuntimeError("LoRALinear.merge: already merged")
        self.base_layer.weight += self.delta_weight()
        self.merged = True

    def extra_repr(self) -> str:
        return f"r={self.r}, lora_alpha={self.lora_alpha}, scaling={self.scaling}, merged={self.merged}"


def inject_lora(
    model: nn.Module, targets: Iterable[str], r: int, lora_alpha: float | None = None
) -> dict[str, LoRALinear]:
    """Replace each named ``nn.Linear`` in ``model`` by a :class:`LoRALinear` wrapping it.

    Everything is validated before anything is replaced: every target must exist, be an
    ``nn.Linear`` and not be wrapped already.

    :param targets: dotted module names, e.g. ``"mlp_extractor.policy_net.0"``.
    :param r: rank of every update (> 0).
    :param lora_alpha: scale numerator (``scaling = lora_alpha / r``); defaults to ``r``.
    :raises ConfigError: on an unknown, duplicate or non-Linear target, or a bad ``r``/``lora_alpha``.
    :return: the new layers by name.
    """
    targets = list(targets)
    validate_r(r)
    if not targets:
        raise ConfigError("LoRA needs at least one target layer")
    if len(set(targets)) != len(targets):
        raise ConfigError(f"duplicate LoRA targets in {targets}")
    modules = dict(model.named_modules())
    for name in targets:
        if name not in modules:
            linears = [n for n, m in modules.items() if isinstance(m, nn.Linear)]
            raise ConfigError(f"LoRA target {name!r} not found; Linear layers: {', '.join(linears)}")
        if not isinstance(modules[name], nn.Linear):
            raise ConfigError(f"LoRA target {name!r} is a {type(modules[name]).__name__}, not nn.Linear")
    # Build every wrapper first (this validates alpha), then swap them in.
    new = {name: LoRALinear(modules[name], r, lora_alpha) for name in targets}
    for name, layer in new.items():
        parent_name, _, child = name.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        setattr(parent, child, layer)
    return new


def lora_layers(model: nn.Module) -> dict[str, LoRALinear]:
    """All :class:`LoRALinear` modules in ``model`` by dotted name."""
    return {n: m for n, m in model.named_modules() if isinstance(m, LoRALinear)}
