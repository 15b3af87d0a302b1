"""How fast a policylib session notices a lost link and finds its peer again.

Two groups of zenoh settings decide it (docs/architecture.md, "Losing and finding a peer"):

- **The lease** (``transport/link/tx/lease``, with ``keep_alive`` messages per lease): a
  session declares its lease when a link opens, and the other end closes the link after a
  lease without hearing from it. It is how a router notices a partitioned robot (and drops
  its liveliness token, so ``policylib robots`` stops listing it), and how a session notices
  a router that vanished without closing its TCP connection. Zenoh's default is 10 s.
- **The connect retry** (``connect/retry``): after a link closes, a session re-dials each
  ``connect`` endpoint, first after ``period_init_ms``, the wait multiplied by
  ``period_increase_factor`` after each failure up to ``period_max_ms``. Zenoh's default
  (1 s, doubling, at most 4 s) leaves a client up to 4 s behind a router that came back.

:data:`LINK_SETTINGS` is what policylib sets on every session it builds
(:func:`~policylib.serve.zconfig.build_config`), unless the zenoh config file given sets the
key itself.
"""

from __future__ import annotations

import json
from typing import Any

#: Milliseconds of silence after which the far end closes a link to a policylib session (3 s:
#: past any stall a lossy Wi-Fi link makes, 200 ms at a time, and past a 2 s freeze).
LEASE_MS = 3000
#: Keep-alive messages per lease (one every 750 ms): three can be lost before the lease ends.
KEEP_ALIVE = 4
#: The connect retry: 100 ms after a link is lost, then x2 up to 500 ms between attempts, so a
#: router that comes back is found within 0.5 s plus one handshake.
CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}

LINK_SETTINGS: dict[str, Any] = {
    "transport/link/tx/lease": LEASE_MS,
    "transport/link/tx/keep_alive": KEEP_ALIVE,
    "connect/retry": CONNECT_RETRY,
}


def apply_link_settings(conf: Any, keep_set: bool = True) -> Any:
    """Insert :data:`LINK_SETTINGS` into a ``zenoh.Config``.

    :param conf: the config (changed in place).
    :param keep_set: leave a key alone when the config already sets it to something other
        than zenoh's default (a config file's choice wins).
    :return: ``conf``.
    """
    for key, value in LINK_SETTINGS.items():
        if not (keep_set and _set_by_file(conf, key)):
            conf.insert_json5(key, json.dumps(value))
    return conf


_ZENOH_DEFAULTS = {"transport/link/tx/lease": 10000, "transport/link/tx/keep_alive": 4, "connect/retry": None}


def _set_by_file(conf: Any, key: str) -> bool:
    value = config_value(conf, key)
    return value is not None and value != _ZENOH_DEFAULTS[key]


def config_value(config: Any, key: str) -> Any:
    """The value of ``key`` (``transport/link/tx/lease``, ...) in a ``zenoh.Config``, or ``None``."""
    try:
        return json.loads(config.get_json(key))
    except Exception:
        return None
