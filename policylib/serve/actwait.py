"""How the act thread of a one-robot server waits for its next act: :class:`QueryPoller`, :class:`WarmPoller`.

- :class:`QueryPoller` (the default): after an act that came within the poll window of the
  previous answer, busy-poll for the next one; otherwise sleep in the channel's ``recv()``.
- :class:`WarmPoller` (``PolicyServer(warm_ahead_us=N)``, ``policylib serve --warm-ahead-us N``):
  the same, and the **warm-ahead**. A robot sends one observation per control period; between two
  acts the serving core idles and the act path's working set (the actor's weights, about 1.35 MB
  of float32, the codec, the interpreter's own code and data) leaves its caches, so the act after
  a think time runs slower than one sent back to back. The poller learns the robot's period from
  the acts' arrival times (:class:`PeriodLearner`: the median of the last intervals, trusted only
  while most of them agree with it) and, ``N`` µs before the next act is due, wakes up, runs the
  act path once on the last observation (:func:`warm_up`: decode, forward, encode, nothing sent)
  and then waits for the act as after a fast one: it polls for the server's poll window, then
  sleeps. The wait with a deadline needs a queue with a timeout, so the act queryable hands its
  queries to an :class:`~policylib.serve.inbox.Inbox` instead of a FIFO channel.

The warm-up never changes a reply: it reads the active policy once and never sets it, its forward
writes only the actor's scratch buffers (which every act overwrites whole before it reads them),
and its encoded reply is thrown away. It never runs while the period is unknown (fewer than
:data:`MIN_INTERVALS` intervals seen) or irregular, for a period under :data:`MIN_PERIOD_S` (acts
that close are already served hot by the poll window), once the act is overdue, or more than once
per act. Off (the default), the act thread waits as it always did, on a FIFO channel.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from policylib.errors import ConfigError
from policylib.serve import protocol
from policylib.serve.hostqos import MAX_POLL_US, SpinBackoff, check_us, poll
from policylib.serve.inbox import EMPTY, Inbox

logger = logging.getLogger(__name__)

#: intervals between acts the period is learned from (the last ones)
PERIOD_WINDOW = 16
#: intervals needed before a period is trusted
MIN_INTERVALS = 8
#: an interval agrees with the period when it is within this fraction of it
PERIOD_TOLERANCE = 0.1
#: the share of the window's intervals that must agree with the period for it to be trusted
PERIOD_QUORUM = 0.75
#: the shortest period warmed for, s (500 Hz: below it, acts come while the poll window is open)
MIN_PERIOD_S = 0.002
#: the longest period warmed for, s
MAX_PERIOD_S = 10.0
#: the largest warm-ahead accepted, µs
MAX_WARM_AHEAD_US = MAX_POLL_US


def check_warm_ahead_us(warm_ahead_us: float) -> float:
    """A warm-ahead (µs, 0: off) as a float.

    :raises ConfigError: outside ``[0, MAX_WARM_AHEAD_US]``, NaN, or not a number.
    """
    return check_us(warm_ahead_us, "the warm-ahead", MAX_WARM_AHEAD_US)


class PeriodLearner:
    """A robot's act period, learned from its acts' arrival times.

    :meth:`arrived` takes each act's arrival time; :attr:`period` is the median of the last
    ``window`` intervals once ``min_intervals`` were seen, while at least ``quorum`` of them lie
    within ``tolerance`` of that median and it lies in ``[min_period_s, max_period_s]``; else
    ``None`` (unknown or irregular). The learner reads no clock: it is deterministic in the
    times it is given.

    :raises ConfigError: a window under ``min_intervals``, ``min_intervals < 2``, a tolerance or
        quorum outside ``(0, 1]``, or a period range that is empty.
    """

    __slots__ = ("window", "min_intervals", "tolerance", "quorum", "min_period_s", "max_period_s")
    __slots__ += ("_intervals", "_next", "_last", "period")

    def __init__(
        self,
        window: int = PERIOD_WINDOW,
        min_intervals: int = MIN_INTERVALS,
        tolerance: float = PERIOD_TOLERANCE,
        quorum: float = PERIOD_QUORUM,
        min_period_s: float = MIN_PERIOD_S,
        max_period_s: float = MAX_PERIOD_S,
    ) -> None:
        if not (2 <= int(min_intervals) <= int(window) and 0 < tolerance <= 1 and 0 < quorum <= 1):
            raise ConfigError(
                "a period learner needs 2 <= min_intervals <= window and a tolerance and quorum in (0, 1], got "
                f"window={window!r}, min_intervals={min_intervals!r}, tolerance={tolerance!r}, quorum={quorum!r}"
            )
        if not 0 < min_period_s <= max_period_s:
            raise ConfigError(f"a period range needs 0 < min <= max, got {min_period_s!r}..{max_period_s!r}")
        self.window, self.min_intervals = int(window), int(min_intervals)
        self.tolerance, self.quorum = float(tolerance), float(quorum)
        self.min_period_s, self.max_period_s = float(min_period_s), float(max_period_s)
        self._intervals: list[float] = []
        self._next = 0  # where the next interval goes once the window is full
        self._last: float | None = None
        #: the learned period, s (``None``: unknown or irregular)
        self.period: float | None = None

    def arrived(self, t: float) -> None:
        """An act arrived at ``t`` (s, any monotonic clock); updates :attr:`period`."""
        last, self._last = self._last, t
        if last is None:
            return
        iv = self._intervals
        if len(iv) < self.window:
            iv.append(t - last)
        else:
            iv[self._next] = t - last
            self._next = (self._next + 1) % self.window
        self.period = self._period(iv)

    def _period(self, iv: list[float]) -> float | None:
        if len(iv) < self.min_intervals:
            return None
        ordered = sorted(iv)
        n = len(ordered)
        median = ordered[n // 2] if n % 2 else 0.5 * (ordered[n // 2 - 1] + ordered[n // 2])
        if not self.min_period_s <= median <= self.max_period_s:
            return None
        slack = self.tolerance * median
        agree = sum(1 for x in iv if abs(x - median) <= slack)
        return median if agree >= self.quorum * n else None

    def due(self) -> float | None:
        """When the next act is due (the last arrival plus the period), or ``None`` without a period."""
        p = self.period
        return None if p is None or self._last is None else self._last + p

    def reset(self) -> None:
        """Forget every arrival (the period is unknown again)."""
        self._intervals.clear()
        self._next, self._last, self.period = 0, None, None


class QueryPoller:
    """Adaptive busy-polling of a queryable's FIFO channel: spin, then sleep.

    :meth:`next` polls ``try_recv()`` for up to ``poll_us`` when the previous query came
    within ``poll_us`` of the previous answer (a fast client: the next query is due soon),
    and otherwise, or when the window passes, sleeps in ``recv()``. A thread that never
    sleeps skips the wake-up, and its core keeps its caches. Slow clients never trigger
    the spin, so it costs CPU only while queries come that fast. ``poll_us=0`` always sleeps.

    The spin is polite: each empty poll calls ``sched_yield()``
    (:func:`policylib.serve.hostqos.poll`), so a thread woken on this core (Zenoh's own I/O
    threads, which carry the reply out and the next query in) runs at once instead of
    waiting for the scheduler to preempt the spinner, and the GIL is released for the
    server's other threads (select, status, adapters/add) between polls. The effect on the
    act's latency is measured in docs/benchmarks.md.

    The spin backs off while the CPU is contended (:class:`~policylib.serve.hostqos.SpinBackoff`):
    once spins keep losing the CPU to other runnable threads, the thread sleeps in ``recv()``
    after every act for a back-off that grows while the contention lasts, then tries a spin
    again (docs/performance-notes.md, "A spin that backs off under contention").

    :param queryable: a zenoh queryable with a FIFO channel handler.
    :param poll_us: the polling window, in µs.
    :param backoff: back off under contention (``False``: spin the whole window even then).
    """

    __slots__ = ("queryable", "window", "backoff", "_answered", "_hot")

    def __init__(self, queryable, poll_us: float, backoff: bool = True) -> None:
        self.queryable = queryable
        self.window = float(poll_us) * 1e-6
        self.backoff: SpinBackoff | None = SpinBackoff() if backoff and self.window else None
        self._answered = 0.0  # perf_counter when the previous query was answered
        self._hot = False

    def next(self):
        """The next query (raises ``zenoh.ZError`` once the session is closed)."""
        if self._hot and (query := poll(self.queryable, self.window, self.backoff)) is not None:
            return query
        query = self.queryable.recv()
        self._hot = time.perf_counter() - self._answered <= self.window
        return query

    def answered(self, payload: bytes | None = None) -> None:
        """Mark the current query answered (starts the window for the next one).

        :param payload: the act's request payload when it was answered with an action (unused here:
            :class:`WarmPoller` keeps it).
        """
        self._answered = time.perf_counter()

    @property
    def polling(self) -> bool:
        """Whether the next :meth:`next` polls before it sleeps."""
        return self._hot


class WarmPoller:
    """:class:`QueryPoller`'s waiting over an :class:`~policylib.serve.inbox.Inbox`, with the warm-ahead.

    :param inbox: the act queryable's inbox.
    :param poll_us: the polling window, in µs (after a fast act, and after a warm-up).
    :param backoff: the polling backs off under contention (:class:`~policylib.serve.hostqos.SpinBackoff`).
    :param ahead_us: how long before the next act is due the warm-up runs, in µs (> 0).
    :param warm: called as ``warm(payload)`` with the last act's request payload to run the act
        path without replying (:func:`warm_up`); an exception it raises is logged, never raised.
    :param learner: the period learner (default: a :class:`PeriodLearner` of the default settings).
    :param clock: the clock, in s.
    """

    __slots__ = ("inbox", "window", "ahead", "backoff", "warm", "learner", "clock", "warms", "_answered")
    __slots__ += ("_hot", "_last")

    def __init__(
        self,
        inbox: Inbox,
        poll_us: float,
        backoff: bool,
        ahead_us: float,
        warm: Callable[[bytes], None],
        learner: PeriodLearner | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.inbox, self.window, self.ahead = inbox, float(poll_us) * 1e-6, float(ahead_us) * 1e-6
        self.backoff: SpinBackoff | None = SpinBackoff() if backoff and self.window else None
        self.warm, self.learner, self.clock = warm, learner or PeriodLearner(), clock
        self.warms = 0  # warm-ups run
        self._answered = 0.0
        self._hot = False
        self._last: bytes | None = None  # the payload of the last act answered with an action

    def next(self) -> Any:
        """The next query, or ``None`` once the inbox is closed."""
        inbox, clock = self.inbox, self.clock
        query = None
        if self._hot:
            query = poll(inbox, self.window, self.backoff)
        if query is None:
            due = self.learner.due()
            if due is not None and self._last is not None and clock() < due:
                query = inbox.recv(due - self.ahead - clock())
                if query is EMPTY:  # the act is due soon and not here yet
                    self._warm_up(self._last)
                    query = poll(inbox, self.window, self.backoff) if self.window else None
            if query is None or query is EMPTY:
                query = inbox.recv()
        t = clock()
        self._hot = t - self._answered <= self.window
        if query is not None:
            self.learner.arrived(t)
        return query

    def _warm_up(self, payload: bytes) -> None:
        self.warms += 1
        try:
            self.warm(payload)
        except Exception as e:  # a warm-up is never worth an act
            logger.debug("warm-up failed: %s", e)

    def answered(self, payload: bytes | None = None) -> None:
        """Mark the current query answered; ``payload``: its request, when answered with an action."""
        self._answered = self.clock()
        if payload is not None:
            self._last = payload

    @property
    def polling(self) -> bool:
        """Whether the next :meth:`next` polls before it waits."""
        return self._hot


def warm_up(runtime: Any, payload: bytes) -> None:
    """Run the act path of ``runtime`` once on an act request's ``payload``, and throw the result away.

    The active policy is read once; its forward runs under its lock into the actor's scratch
    buffers, and the reply is encoded and dropped. Nothing is sent, counted or set.

    :param runtime: the robot's :class:`~policylib.serve.runtime.Runtime`.
    :param payload: an act request that was answered with an action.
    """
    p = runtime.active
    if p is None:
        return
    obs, _seq, _task = protocol.decode_act(payload, runtime.fleet.obs_dim)
    with p.lock:
        action = p.actor.act_into(obs)
        protocol.ActReplyEncoder(p.task, p.digest)(action)
