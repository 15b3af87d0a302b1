"""systemd's readiness protocol (``sd_notify``), without libsystemd.

Under a unit with ``Type=notify``, systemd sets ``$NOTIFY_SOCKET``; :func:`notify` sends it a
state such as ``READY=1`` (one datagram on that Unix socket). Anywhere else it does nothing.
"""

from __future__ import annotations

import logging
import os
import socket

logger = logging.getLogger(__name__)

__all__ = ["notify"]


def notify(*states: str) -> bool:
    """Send ``states`` (``READY=1``, ``STOPPING=1``, ``STATUS=...``) to systemd's notify socket.

    :return: whether a socket was there to send to (a failed send is logged, never raised).
    """
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return False
    if address.startswith("@"):  # an abstract socket
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.connect(address)
            s.sendall("\n".join(states).encode())
    except OSError as e:
        logger.warning("cannot notify systemd on %s: %s", os.environ.get("NOTIFY_SOCKET"), e)
        return False
    return True
