"""A clearly labelled library of *untrained* (random) policies of the paper's shape.

``policylib demo --placeholder``, the serving benchmark and the tests use it where a
trained library is not needed. Nothing in it is trained: success is ~0. This module
imports torch and SB3 inside :func:`build_placeholder_library` only.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from adapters_store import Store
from policylib.library import listing_path
from policylib.library.signing import sign_library
from policylib.spec import ACT_DIM, NET_ARCH, OBS_DIM, SUCCESS_THRESHOLD

logger = logging.getLogger(__name__)

#: Tasks of the placeholder library (real Meta-World v3 names, so the demo can run them).
PLACEHOLDER_TASKS = ("reach-v3", "push-v3", "pick-place-v3")
_NOTE = "random untrained weights (policylib demo --placeholder)"


def _policies(r: int, seed: int) -> tuple[Any, Any, Any]:
    """A random base (action head scaled up), a LoRA policy on it, and a source of random statistics."""
    import numpy as np
    import torch
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy

    from policylib.files.artifacts import ObsNorm
    from policylib.lora.config import LoraConfig
    from policylib.lora.policy import LoRAActorCriticPolicy

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    obs_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
    act_space = spaces.Box(-1.0, 1.0, shape=(ACT_DIM,), dtype=np.float32)
    kwargs = dict(net_arch=dict(pi=list(NET_ARCH), vf=list(NET_ARCH)), activation_fn=torch.nn.Tanh)

    def norm() -> ObsNorm:
        return ObsNorm(
            mean=rng.normal(0.0, 0.1, OBS_DIM).astype(np.float32),
            var=rng.uniform(0.5, 2.0, OBS_DIM).astype(np.float32),
            count=1000.0,
        )

    base = ActorCriticPolicy(obs_space, act_space, lambda _: 3e-4, **kwargs)
    with torch.no_grad():
        base.action_net.weight.normal_(0.0, 0.03)
    lora = LoRAActorCriticPolicy(obs_space, act_space, lambda _: 3e-4, lora_config=LoraConfig(r=r), **kwargs)
    lora.load_base_state_dict(base.state_dict())
    return base, lora, norm


def build_placeholder_library(
    root: Path,
    tasks: tuple[str, ...] | list[str] = PLACEHOLDER_TASKS,
    *,
    r: int = 8,
    seed: int = 0,
    actor_only: bool = True,
) -> dict[str, Any]:
    """Write a PLACEHOLDER policy library: a random base of the paper's shape and one random
    rank-``r`` LoRA adapter per task.

    Shape: obs :data:`~policylib.spec.OBS_DIM`, ``pi``/``vf`` :data:`~policylib.spec.NET_ARCH`
    tanh, act :data:`~policylib.spec.ACT_DIM` (an SB3 ``ActorCriticPolicy``); adapters are
    :class:`~policylib.lora.policy.LoRAActorCriticPolicy` files whose ``lora_B`` (and
    normalization statistics) are filled with small random values, so every task computes
    different actions. The action head is re-initialized with a larger scale so actions are
    not all ~0.

    Layout: ``root/store`` (an :class:`adapters_store.Store`), ``root/files`` (the source
    files) and ``root/library.json`` in the listing format of :mod:`policylib.library`
    plus ``"placeholder": true``, so :func:`policylib.library.seed.seed_store` accepts it
    like the shipped library. Like the shipped library, every adapter is signed with the
    DEMO key (:mod:`policylib.library.signing`), which ``policylib demo`` trusts.

    :param root: directory to write into (created if missing).
    :param tasks: task names, one adapter each.
    :param r: LoRA rank of every adapter.
    :param seed: seed of the random weights and statistics.
    :param actor_only: write actor-only adapters (the form robots serve).
    :return: the ``library.json`` content.
    """
    import torch

    from policylib.files.artifacts import save_adapter, save_base
    from policylib.lora.layer import lora_layers

    root = Path(root)
    files = root / "files"
    files.mkdir(parents=True, exist_ok=True)
    store = Store(root / "store")
    base, lora, norm = _policies(r, seed)
    label = {"placeholder": True, "note": _NOTE, "seed": seed}
    base_digest = save_base(files / "base.safetensors", base, norm(), {"task": "placeholder-base", **label})
    store.add_base(files / "base.safetensors")
    entries: dict[str, Any] = {}
    for task in tasks:
        with torch.no_grad():
            for layer in lora_layers(lora).values():
                layer.lora_B.normal_(0.0, 0.05)
        path = files / f"{task}.safetensors"
        meta = {"task": task, "eval_success": None, **label}
        save_adapter(path, lora, norm(), base_digest, meta, actor_only=actor_only)
        res = store.add_adapter(path, task)
        entries[task] = {
            "adapter": str(res.digest),
            "r": r,
            "size_bytes": res.size,
            "eval_success": None,
            "reached_bar": False,
            "placeholder": True,
        }
    lib = {
        "placeholder": True,
        "note": _NOTE,
        "success_bar": SUCCESS_THRESHOLD,
        "base": {"digest": base_digest, "task": "placeholder-base", "eval_success": None, "placeholder": True},
        "tasks": entries,
    }
    listing_path(root).write_text(json.dumps(lib, indent=1) + "\n")
    sign_library(root)
    logger.info("wrote placeholder library (%d tasks) to %s", len(entries), root)
    return lib
