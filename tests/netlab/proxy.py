"""A userspace TCP fault proxy: a link's latency, jitter, stalls, throughput and cuts.

:class:`FaultProxy` accepts TCP connections on one address and forwards each one, both
ways, to a target. Every chunk read from one side is held for the link's one-way
``delay_s`` ± ``jitter_s`` before it is written to the other (in order: a TCP stream never
reorders, so a chunk never overtakes the one before it). On top of that it can

- **stall** a direction at random (a Poisson process of ``stall_rate_hz`` stalls per second,
  each ``stall_s`` long),
- **throttle** a direction to ``rate_bps`` bytes per second,
- **block** the link (hold every byte until unblocked, as a partition that TCP rides out),
- **cut** every open connection at once (a reset on both sides), or **refuse** new ones,

and every setting can be changed while connections are open (:meth:`FaultProxy.set`), or on
a schedule (:meth:`FaultProxy.schedule`). Its forwarding threads run at nice
:data:`LINK_NICE` when allowed, so on a busy machine the proxy adds little scheduling delay
of its own.

Loss shows up as TCP sees it: as stalls. The proxy sits above TCP, so it cannot drop a
segment; a lost segment on a real link costs a retransmission timeout (200 ms or more),
during which the stream stalls and then delivers everything at once. ``stall_rate_hz`` and
``stall_s=0.2`` model that; a stall never loses or duplicates a byte.

The listening socket and the outgoing one may live in different network namespaces
(``listen_ns``, ``target_ns``: names from ``ip netns``), so the proxy can sit between two hosts
of a :class:`~netlab.lab.Lab` while the test process stays in its own namespace.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import queue
import random
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable

from .nsenter import enter_netns, in_netns

logger = logging.getLogger(__name__)

CHUNK = 65536


@dataclasses.dataclass
class LinkFaults:
    """What a link does to each direction of a stream.

    :ivar delay_s: one-way delay added to every chunk (the round trip gains twice this).
    :ivar jitter_s: uniform ± spread around ``delay_s`` (never below zero).
    :ivar stall_rate_hz: mean stalls per second per direction (0: none).
    :ivar stall_s: length of one stall.
    :ivar rate_bps: bytes per second per direction (``None``: unthrottled).
    :ivar blocked: hold every byte until unblocked.
    :ivar refuse: reset new connections as soon as they are accepted.
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    stall_rate_hz: float = 0.0
    stall_s: float = 0.2
    rate_bps: float | None = None
    blocked: bool = False
    refuse: bool = False


@dataclasses.dataclass
class ProxyStats:
    """Counters of what the proxy did (totals over both directions)."""

    connections: int = 0
    refused: int = 0
    cuts: int = 0
    stalls: int = 0
    bytes: int = 0


class _Pipe:
    """One direction of one connection: a reader thread and a writer thread."""

    def __init__(self, proxy: FaultProxy, src: socket.socket, dst: socket.socket, name: str) -> None:
        self.proxy, self.src, self.dst = proxy, src, dst
        self.q: queue.Queue[tuple[float, bytes] | None] = queue.Queue()
        self.done = threading.Event()
        self.last_release = 0.0
        self.next_stall = self._draw_stall(time.monotonic())
        self.threads = [
            threading.Thread(target=self._read, name=f"{name}-r", daemon=True),
            threading.Thread(target=self._write, name=f"{name}-w", daemon=True),
        ]
        for t in self.threads:
            t.start()

    def _draw_stall(self, now: float) -> float:
        rate = self.proxy.faults.stall_rate_hz
        return now + self.proxy.rng.expovariate(rate) if rate > 0 else float("inf")

    def _read(self) -> None:
        _link_priority()
        try:
            while not self.done.is_set():
                rate = self.proxy.faults.rate_bps  # a throttled link moves small chunks, evenly
                data = self.src.recv(CHUNK if not rate else max(256, min(CHUNK, int(rate / 50))))
                if not data:
                    break
                f = self.proxy.faults
                delay = max(0.0, f.delay_s + self.proxy.rng.uniform(-f.jitter_s, f.jitter_s))
                self.last_release = max(self.last_release, time.monotonic() + delay)
                self.q.put((self.last_release, data))
        except OSError:
            pass
        self.q.put(None)

    def _wait(self, seconds: float) -> bool:
        """Sleep ``seconds`` unless the pipe closes first (then ``False``)."""
        return not self.done.wait(max(0.0, seconds))

    def _write(self) -> None:
        _link_priority()
        try:
            while (item := self.q.get()) is not None:
                release, data = item
                if not self._wait(release - time.monotonic()) or not self._hold():
                    return
                rate = self.proxy.faults.rate_bps
                if rate and not self._wait(len(data) / rate):
                    return
                self.proxy._count(bytes_=len(data))
                self.dst.sendall(data)
            with contextlib.suppress(OSError):
                self.dst.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        finally:
            self.done.set()

    def _hold(self) -> bool:
        """Wait out a block or a due stall; ``False`` when the pipe closed meanwhile."""
        while self.proxy.faults.blocked:
            if not self._wait(0.01):
                return False
        now = time.monotonic()
        if self.proxy.faults.stall_rate_hz <= 0:
            self.next_stall = float("inf")
        elif self.next_stall == float("inf"):
            self.next_stall = self._draw_stall(now)
        if now >= self.next_stall:
            self.proxy._count(stalls=1)
            if not self._wait(self.proxy.faults.stall_s):
                return False
            self.next_stall = self._draw_stall(time.monotonic())
        return True


class FaultProxy:
    """Forward TCP from ``listen`` to ``target`` through a faulty link (see the module doc).

    :param target: ``(host, port)`` to connect each accepted connection to.
    :param listen: ``(host, port)`` to accept on; port 0 picks a free one (see :attr:`address`).
    :param listen_ns: namespace to listen in (``None``: this process's).
    :param target_ns: namespace to connect from (``None``: this process's).
    :param faults: the initial :class:`LinkFaults` (default: a clean link).
    :param seed: seed of the jitter and stall draws.
    """

    def __init__(
        self,
        target: tuple[str, int],
        listen: tuple[str, int] = ("127.0.0.1", 0),
        *,
        listen_ns: str | None = None,
        target_ns: str | None = None,
        faults: LinkFaults | None = None,
        seed: int = 0,
    ) -> None:
        self.target, self.listen, self.listen_ns, self.target_ns = target, listen, listen_ns, target_ns
        self.faults = faults or LinkFaults()
        self.rng = random.Random(seed)
        self.stats = ProxyStats()
        self._lock = threading.Lock()
        self._conns: list[tuple[socket.socket, socket.socket, _Pipe, _Pipe]] = []
        self._sock: socket.socket | None = None
        self._ready = threading.Event()
        self._closed = threading.Event()
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self.address: tuple[str, int] = listen

    def __enter__(self) -> FaultProxy:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> FaultProxy:
        """Bind and start accepting; returns once :attr:`address` holds the bound port."""
        self._thread = threading.Thread(target=self._serve, name="faultproxy", daemon=True)
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise self._error
        return self

    def set(self, **changes) -> LinkFaults:
        """Change the link at run time (fields of :class:`LinkFaults`); returns the new faults."""
        self.faults = dataclasses.replace(self.faults, **changes)
        return self.faults

    def cut(self) -> int:
        """Reset every open connection now; returns how many were cut."""
        with self._lock:
            conns, self._conns = self._conns, []
            self.stats.cuts += len(conns)
        for a, b, up, down in conns:
            up.done.set()
            down.done.set()
            _reset(a)
            _reset(b)
        return len(conns)

    def schedule(self, steps: Iterable[tuple[float, Callable[[], object]]]) -> threading.Thread:
        """Run each ``(at_s, action)`` at ``at_s`` seconds from now (in a daemon thread)."""
        t0, plan = time.monotonic(), sorted(steps, key=lambda s: s[0])

        def run() -> None:
            for at, action in plan:
                if self._closed.wait(max(0.0, t0 + at - time.monotonic())):
                    return
                action()

        t = threading.Thread(target=run, name="faultproxy-schedule", daemon=True)
        t.start()
        return t

    @property
    def open_connections(self) -> int:
        """Connections currently forwarded."""
        with self._lock:
            self._conns = [c for c in self._conns if not (c[2].done.is_set() and c[3].done.is_set())]
            return len(self._conns)

    def close(self) -> None:
        """Stop accepting and cut every connection (idempotent)."""
        self._closed.set()
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
        self.cut()
        if self._thread is not None:
            self._thread.join(5)

    def _count(self, bytes_: int = 0, stalls: int = 0) -> None:
        with self._lock:
            self.stats.bytes += bytes_
            self.stats.stalls += stalls

    def _serve(self) -> None:
        try:
            if self.listen_ns is not None:
                enter_netns(self.listen_ns)  # this thread only, for good
            sock = socket.create_server(self.listen, reuse_port=False)
            sock.settimeout(0.2)
            self._sock, self.address = sock, sock.getsockname()[:2]
        except BaseException as e:  # reported by start()
            self._error = e
            return
        finally:
            self._ready.set()
        while not self._closed.is_set():
            try:
                client, _ = sock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            self._accept(client)

    def _accept(self, client: socket.socket) -> None:
        client.settimeout(None)
        if self.faults.refuse:
            self.stats.refused += 1
            _reset(client)
            return
        try:
            with in_netns(self.target_ns):
                upstream = socket.create_connection(self.target, timeout=5)
            upstream.settimeout(None)
        except OSError as e:
            logger.info("fault proxy: connecting to %s failed: %s", self.target, e)
            _reset(client)
            return
        for s in (client, upstream):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            self.stats.connections += 1
            n = self.stats.connections
            up = _Pipe(self, client, upstream, f"fp{n}-up")
            down = _Pipe(self, upstream, client, f"fp{n}-down")
            self._conns.append((client, upstream, up, down))


#: The nice value of the proxy's forwarding threads (when allowed: root). A real link costs the
#: hosts no CPU; on a busy machine the proxy's thread wake-ups would otherwise add their own
#: scheduling delay to every chunk, on top of the link's.
LINK_NICE = -10


def _link_priority() -> None:
    """Give the calling forwarding thread :data:`LINK_NICE` (ignored when not permitted)."""
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), LINK_NICE)


def _reset(s: socket.socket) -> None:
    """Close ``s`` with a reset (linger 0), so the peer sees the connection cut, not ended."""
    with contextlib.suppress(OSError):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    with contextlib.suppress(OSError):
        s.close()
