"""The service edge: the runtime, the Zenoh server and client, the fail-safe controller.

What a user builds is re-exported here and imported on first use (module ``__getattr__``), so
``import policylib.serve.protocol`` (the supervisor's import) loads neither Zenoh nor NumPy::

    from policylib.serve import Controller, FailSafe, PolicyClient, client_config

    with PolicyClient("robot0", client_config(["tcp/127.0.0.1:7447"])) as client:
        client.select("drawer-open-v3")

Submodules: :mod:`~policylib.serve.protocol` (the wire contract), :mod:`~policylib.serve.zconfig`
(Zenoh configs), :mod:`~policylib.serve.controller`, :mod:`~policylib.serve.hostqos`.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Public name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    "Runtime": "policylib.serve.runtime",
    "Fleet": "policylib.serve.fleet",
    "PolicyServer": "policylib.serve.server",
    "PolicyClient": "policylib.serve.client",
    "push_adapter": "policylib.serve.client",
    "publish_adapter": "policylib.serve.registry",
    "serving_robots": "policylib.serve.client",
    "subscribe_events": "policylib.serve.client",
    "Controller": "policylib.serve.controller",
    "ControlLoop": "policylib.serve.controller",
    "FailSafe": "policylib.serve.controller",
    "Episode": "policylib.serve.controller",
    "client_config": "policylib.serve.zconfig",
    "server_config": "policylib.serve.zconfig",
    "DEFAULT_ENDPOINT": "policylib.serve.zconfig",
    "DEFAULT_ROBOT": "policylib.serve.protocol",
    "CONTROLLER_SPIN_US": "policylib.serve.hostqos",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'policylib.serve' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*__all__, *globals()})
