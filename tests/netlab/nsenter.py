"""Enter a network namespace from one thread of this process.

Linux keeps the network namespace per thread, and a socket stays in the namespace it was
created in. A thread that calls :func:`enter_netns` therefore opens its sockets (and starts
its child threads) inside that namespace while the rest of the process stays where it was.
The fault proxy uses this to listen in one namespace and connect in another.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import threading
from collections.abc import Iterator

CLONE_NEWNET = 0x40000000
NETNS_DIR = "/run/netns"

_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def _setns(fd: int) -> None:
    if _libc.setns(fd, CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"setns: {os.strerror(err)}")


def enter_netns(name: str) -> None:
    """Move the calling thread into the network namespace ``name`` (for good).

    :param name: a namespace made by ``ip netns add`` (a file under ``/run/netns``).
    :raises FileNotFoundError: when there is no such namespace.
    """
    fd = os.open(os.path.join(NETNS_DIR, name), os.O_RDONLY)
    try:
        _setns(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def in_netns(name: str | None) -> Iterator[None]:
    """Run the body of a ``with`` in namespace ``name`` on this thread, then come back.

    Sockets made inside the body stay in ``name`` after it ends. ``None`` stays put.
    """
    if name is None:
        yield
        return
    home = os.open(f"/proc/self/task/{threading.get_native_id()}/ns/net", os.O_RDONLY)
    try:
        enter_netns(name)
        try:
            yield
        finally:
            _setns(home)
    finally:
        os.close(home)
