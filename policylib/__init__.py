"""policylib: a library of LoRA-adapted PPO policies for robots, served over Zenoh.

The public API is imported lazily (module ``__getattr__``), so ``import policylib`` stays
cheap and the serving side never loads torch::

    import numpy as np
    import policylib

    rt = policylib.Runtime(policylib.open_library())  # the shipped library, base in memory once
    rt.select("drawer-open-v3")                        # hot-swap the task's LoRA adapter
    action = rt.act(np.zeros(policylib.spec.OBS_DIM, np.float32)).action

The names exported here are the objects a user builds (:mod:`policylib.serve` re-exports the
serving side's). Rooms: :mod:`policylib.lora` (the LoRA layer and SB3 policy),
:mod:`policylib.train` (training and evaluation), :mod:`policylib.files` (base and adapter
files), :mod:`policylib.trust` (keys and signatures), :mod:`policylib.serve` (runtime, server,
client, controller, wire protocol), :mod:`policylib.library` (the shipped library),
:mod:`policylib.sweep`, :mod:`policylib.cli`, :mod:`policylib.report`.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.2.0"

#: Public name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    "Runtime": "policylib.serve.runtime",
    "PolicyServer": "policylib.serve.server",
    "PolicyClient": "policylib.serve.client",
    "Controller": "policylib.serve.controller",
    "FailSafe": "policylib.serve.controller",
    "push_adapter": "policylib.serve.client",
    "open_library": "policylib.library",
    "Store": "adapters_store",
    "LoraConfig": "policylib.lora.config",
    "LoRAActorCriticPolicy": "policylib.lora.policy",
    "TrainConfig": "policylib.train.config",
    "train_policy": "policylib.train.loop",
    "evaluate": "policylib.train.evaluate",
    "make_env": "policylib.train.envs",
    "PolicylibError": "policylib.errors",
}
#: Submodules reachable as attributes (``policylib.spec``, ``policylib.errors``, ...).
_SUBMODULES = tuple("spec stats errors lora train files trust serve library sweep cli report".split())

__all__ = ["__version__", *_EXPORTS, *_SUBMODULES]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"policylib.{name}")
    else:
        raise AttributeError(f"module 'policylib' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
