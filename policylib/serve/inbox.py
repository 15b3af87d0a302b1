"""A queryable's queries handed from zenoh's receive thread to one serving thread, without idle wake-ups.

A thread blocked in a zenoh FIFO channel's ``recv()`` wakes up periodically (to check for
Python signals), and takes the GIL each time: a server of many robots with a thread per
queryable spends CPU on those wake-ups while every robot is idle. An :class:`Inbox` is the
queryable's callback instead, run on zenoh's receive thread (``indirect=False``): it puts the
query on a C-level queue, where the serving thread sleeps without a timeout.
"""

from __future__ import annotations

import queue
from collections.abc import Callable
from typing import Any

import zenoh

#: what :meth:`Inbox.recv` returns when its timeout passes with no query
EMPTY: Any = object()


class Inbox:
    """The queries of one queryable, for one serving thread.

    :param capacity: the most queries waiting; a query beyond them is answered at once by ``refuse``.
    :param refuse: called as ``refuse(query)`` on zenoh's thread for a query beyond ``capacity``
        (it replies an error; the query is dropped after it).
    """

    __slots__ = ("capacity", "refuse", "_queue")

    def __init__(self, capacity: int, refuse: Callable[[Any], None]) -> None:
        self.capacity = int(capacity)
        self.refuse = refuse
        self._queue: queue.SimpleQueue = queue.SimpleQueue()

    def handler(self) -> zenoh.handlers.Callback:
        """The queryable's handler: queries to the inbox; the queryable's end (its session closed) ends :meth:`recv`."""
        return zenoh.handlers.Callback(self._put, self.close, indirect=False)

    def _put(self, query: Any) -> None:
        if self._queue.qsize() >= self.capacity:
            try:
                self.refuse(query)
            finally:
                query.drop()
            return
        self._queue.put(query)

    def close(self) -> None:
        """Make :meth:`recv` return ``None`` once the queries before now are taken."""
        self._queue.put(None)

    def recv(self, timeout: float | None = None) -> Any:
        """The next query, or ``None`` once closed (then every later call returns ``None`` too).

        :param timeout: the longest wait, in s (``None``: no limit; ``<= 0``: none); when it
            passes with no query, :data:`EMPTY`.
        """
        try:
            item = self._queue.get(timeout=None if timeout is None else max(0.0, timeout))
        except queue.Empty:
            return EMPTY
        if item is None:
            self._queue.put(None)
        return item

    def try_recv(self) -> Any:
        """The next query if one waits, else ``None`` (also once closed: :meth:`recv` then says so).

        The poll of :func:`policylib.serve.hostqos.poll` calls it.
        """
        try:
            item = self._queue.get_nowait()
        except queue.Empty:
            return None
        if item is None:
            self._queue.put(None)
        return item
