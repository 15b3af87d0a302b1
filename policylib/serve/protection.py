"""Protected mode: ``policylib serve`` refuses to be reachable from the network unprotected.

A server whose Zenoh session would accept or open a link beyond this machine without
TLS lets anyone who reaches it push and select adapters. :func:`check_protected` finds
such links in the session's config (:func:`unprotected_endpoints`) and refuses to start
with a :class:`~policylib.errors.ConfigError` that names ``policylib secure init`` (mutual
TLS with access control) and ``--insecure`` (start anyway, with a warning at every start).

An endpoint is protected when it stays on this machine (a loopback address in
``127.0.0.0/8``, ``::1``, ``localhost``, or a non-IP link such as a Unix socket), or when:

- it is a listening ``tls/`` or ``quic/`` endpoint and ``transport/link/tls/enable_mtls`` is
  on (a peer must show a certificate of the deployment's CA);
- it is a ``tls/`` or ``quic/`` endpoint the session connects to (the server's own certificate
  is presented to the router, which authenticates it).

A peer or router without listen endpoints listens on Zenoh's defaults (every interface),
which are not protected; a client listens on nothing by default, but the listen endpoints it
is given (``--listen`` or a config file) accept sessions like a peer's and are checked the
same way in every mode.
"""

from __future__ import annotations

import ipaddress
import logging
from typing import Any

from policylib.errors import ConfigError
from policylib.serve import zconfig

logger = logging.getLogger(__name__)

__all__ = ["check_protected", "is_loopback_host", "unprotected_endpoints"]

#: Protocols whose links are TLS.
TLS_PROTOCOLS = frozenset({"tls", "quic"})
#: Protocols whose links are IP (TCP, UDP, WebSocket, TLS, QUIC): protected only on loopback or with TLS.
IP_PROTOCOLS = frozenset({"tcp", "udp", "ws", "tls", "quic"})


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` (an IP address or a name) names this machine's loopback interface.

    :param host: ``127.0.0.1``, ``::1``, ``localhost``, ``[::1]``, ...
    :return: ``True`` for an address in ``127.0.0.0/8``, ``::1``, or ``localhost``.
    """
    host = host.strip("[]").lower()
    if host == "localhost" or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # any other name may resolve to a routable address


def _host(endpoint: str) -> tuple[str, str]:
    """``(protocol, host)`` of a Zenoh endpoint ``proto/address[?metadata][#config]``."""
    proto, _, address = endpoint.partition("/")
    address = address.split("?", 1)[0].split("#", 1)[0]
    if address.startswith("["):
        return proto.lower(), address[1:].split("]", 1)[0]
    return proto.lower(), address.rsplit(":", 1)[0] if ":" in address else address


def unprotected_endpoints(config: Any) -> list[str]:
    """The endpoints of a Zenoh config that reach beyond this machine without TLS.

    :param config: a ``zenoh.Config`` (anything with ``get_json(key)``).
    :return: the unprotected listen and connect endpoints (empty: the session is protected).
    """
    mtls = zconfig.mtls_enabled(config)
    listen = zconfig.listen_endpoints(config)  # a client's too: given listen endpoints, it listens
    connect = zconfig.connect_endpoints(config)
    found = []
    for endpoint, listening in [(e, True) for e in listen] + [(e, False) for e in connect]:
        proto, host = _host(endpoint)
        if proto not in IP_PROTOCOLS or is_loopback_host(host):
            continue
        if proto in TLS_PROTOCOLS and (mtls or not listening):
            continue
        found.append(endpoint)
    return found


def check_protected(config: Any, insecure: bool = False) -> list[str]:
    """Refuse a session reachable beyond this machine without TLS, unless ``insecure``.

    :param config: the server's ``zenoh.Config``.
    :param insecure: start anyway (``policylib serve --insecure``); a warning is logged.
    :raises ConfigError: unprotected endpoints and not ``insecure``.
    :return: the unprotected endpoints (non-empty only with ``insecure``).
    """
    found = unprotected_endpoints(config)
    if not found:
        return found
    where = ", ".join(found)
    if not insecure:
        raise ConfigError(
            f"refusing to serve on {where} without mutual TLS: anyone who reaches it could push and select "
            "adapters. Create certificates and configs with `policylib secure init DIR --robot ROBOT` and serve "
            "with --zenoh-config DIR/server.json5, listen on loopback only, or pass --insecure to serve unprotected"
        )
    logger.warning(
        "serving WITHOUT protection on %s (--insecure): any peer that reaches it can push and select adapters; "
        "see `policylib secure init`",
        where,
    )
    return found
