"""The zenoh edge of the policy runtime: ``policylib serve``.

One process serves one robot id or several (``policylib serve --robot r1 --robot r2``). It holds
one :class:`~policylib.serve.fleet.Fleet` (the frozen base and the adapter cache, in memory
once) and, for each robot, a :class:`~policylib.serve.robot.RobotService`: the robot's own
:class:`~policylib.serve.runtime.Runtime` (active task, persisted state, select lock), its
queryables of :mod:`policylib.serve.protocol` on ``policylib/<robot>/...``, its serving threads,
events and counters. One zenoh session carries them all.

- ``act``: for one robot, a dedicated thread drains the robot's FIFO channel, so its acts are
  serialized and never wait behind a select or an upload (:class:`~policylib.serve.robot.RobotService`).
  For several robots, one act thread answers them all, the acts that arrive together computed
  in one batched pass, at most one act per robot per pass (:mod:`policylib.serve.batched`);
  each robot keeps a queryable of its own rather than one wildcard queryable
  (docs/performance-notes.md, "Many robots per process").
- ``select``, ``status`` and ``adapters/add`` each have their own thread per robot (off the hot
  path). A select prepares the new policy completely, then swaps one reference; an act
  in flight finishes with the policy it started with.
- ``events`` carries ``started``, ``task_selected`` (and ``task_switched``, its older name, for
  one release), ``adapter_added``, ``error`` and ``stopped`` publications (and the controller's ``episode`` reports, published by the controller).
- While it serves, the session holds the liveliness token ``policylib/<robot>/alive`` of each
  robot, and the loss and return of its router or peers are logged
  (:mod:`policylib.serve.presence`).

Every request that fails gets an error reply (``Query.reply_err``) with a code from
:class:`policylib.errors.ErrorCode`; nothing a client sends stops the server or reaches
another robot. Each robot's active task is persisted under the store root
(``runtime/<robot>.json``) at every select, before the swap (a select that cannot persist it
fails with ``storage_error`` and changes nothing), and restored at start, so a restart (even
after ``kill -9``) comes back with every robot's task. An act whose action is not finite is
answered with ``bad_policy``, never with the action.

Run in-process with :class:`PolicyServer`, or as its own process by ``policylib serve``
(:func:`policylib.serve.process.serve`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from policylib import __version__
from policylib.errors import ConfigError
from policylib.library.marks import below_bar_adapters
from policylib.serve import protocol, zconfig
from policylib.serve.actwait import check_warm_ahead_us
from policylib.serve.batched import BatchedActs
from policylib.serve.hostqos import check_poll_us
from policylib.serve.options import QUEUE_SIZE, Links, ServiceOptions
from policylib.serve.presence import Presence
from policylib.serve.robot import ACT_TIMES, QueryPoller, RobotService, state_file_for
from policylib.serve.trustcheck import AdapterTrust
from policylib.trust import TrustSet

logger = logging.getLogger(__name__)

__all__ = ["ACT_TIMES", "QUEUE_SIZE", "PolicyServer", "QueryPoller", "check_robots", "state_file_for"]


def check_robots(robots: Sequence[str]) -> list[str]:
    """The robot ids of one server: at least one, each valid, no repeats.

    :param robots: the ids.
    :raises ConfigError: none, an invalid id, or one given twice.
    :return: the ids, in order.
    """
    ids = list(robots)
    if not ids:
        raise ConfigError("a server needs at least one robot id")
    for r in ids:
        protocol.validate_robot(r, ConfigError)
    repeated = sorted({r for r in ids if ids.count(r) > 1})
    if repeated:
        raise ConfigError(f"robot id(s) given more than once: {', '.join(repeated)}")
    return ids


class PolicyServer:
    """The policy service for one robot or several, usable in-process (demo, tests) or via
    :func:`policylib.serve.process.serve`.

    ::

        with PolicyServer(store_dir, robot="robot0", config=zconfig.server_config()) as server:
            server.wait()

        with PolicyServer(store_dir, robots=["arm1", "arm2", "arm3"], task="reach-v3") as server:
            server.wait()  # the base in memory once; each robot has its own task, state and counters

    :param store: an :class:`adapters_store.Store`, a store directory, or ``None`` for the
        default store.
    :param robot: robot id (the ``<robot>`` chunk of every key), when ``robots`` is not given.
    :param robots: the ids of the robots this process serves (one process, one session, the base
        and the adapter cache shared).
    :param config: the zenoh config (default: :func:`policylib.serve.zconfig.server_config`).
    :param task: task to select at start for each robot that no persisted state restores.
    :param base: base digest to serve (default: the only base in the store).
    :param cache_bytes: adapter cache budget (one cache for every robot).
    :param merge: fold LoRA into folded copies of the weights after a select where the fold rule
        says it pays (:data:`policylib.serve.fleet.FOLD_MAX_ADAPTERS`; always for one robot).
    :param state_file: where the active task is persisted, for a server of one robot (default
        :func:`state_file_for`, which every robot of a multi-robot server uses).
    :param queue_size: capacity of each queryable's FIFO channel.
    :param poll_us: busy-poll window of the act threads, in µs (see :class:`QueryPoller`): after
        an act that came within this long of the previous one, the thread polls for the next
        act instead of sleeping in ``recv()``, which skips the wake-up and keeps the actor
        weights in its core's cache (docs/benchmarks.md). ``0`` (the default here) never
        polls: an in-process server shares the GIL with its host's threads. ``policylib
        serve`` runs alone and defaults to :func:`policylib.serve.hostqos.auto_poll_us`.
    :param spin_backoff: the act threads' polling backs off while the CPU is contended
        (:class:`~policylib.serve.hostqos.SpinBackoff`); ``False`` spins the whole window even then.
    :param warm_ahead_us: the warm-ahead of a robot's own act thread, in µs (``0``, the default:
        off): it learns the robot's act period and, this long before the next act is due, runs the
        act path once on the last observation so that the act finds its caches warm
        (:mod:`policylib.serve.actwait`; docs/performance-notes.md, "Warming the act path ahead").
        Not with a batched act thread (``batch``).
    :param trust: the trusted signing keys (a :class:`policylib.trust.TrustSet`); with any key,
        only adapters with a valid signature by one of them are selected or added
        (:mod:`policylib.serve.trustcheck`). ``None`` or empty: no trust policy.
    :param batch: one act thread answers every robot's acts, and the acts that arrive together are
        computed in one batched pass (:mod:`policylib.serve.batched`); ``False``: an act thread per
        robot. Default: batched for several robots, an act thread of its own for one (``poll_us``
        applies to it).
    :param registry: resolve selects through the registry the session reaches
        (:mod:`policylib.serve.registry_select`): a task the robot lacks, or holds at an older
        adapter than the registry's ref, is fetched, verified and stored before the select.
    :param fetch_deadline: seconds one fetch may take (default
        :data:`policylib.serve.fetch.DEFAULT_FETCH_DEADLINE`). :func:`policylib.serve.process.serve`
        takes ``fetch_deadline`` alone: a number turns the registry on.
    :raises policylib.errors.ConfigError: ``poll_us`` or ``warm_ahead_us`` outside ``[0, 100000]``, no
        robot, an invalid or repeated robot id, ``state_file`` with several robots, or a warm-ahead
        with a batched act thread.

    The server owns its zenoh session: :meth:`stop` closes it, which is what ends the
    serving threads blocked in ``recv()``. :meth:`service` gives each robot's
    :class:`~policylib.serve.robot.RobotService` (its runtime, status, counters, ``add_adapter``).
    """

    def __init__(
        self,
        store=None,
        *,
        robot: str = protocol.DEFAULT_ROBOT,
        robots: Sequence[str] | None = None,
        config: zenoh.Config | None = None,
        task: str | None = None,
        base: str | None = None,
        cache_bytes: int | None = None,
        merge: bool = True,
        state_file: Path | None = None,
        queue_size: int = QUEUE_SIZE,
        poll_us: float = 0.0,
        spin_backoff: bool = True,
        trust: TrustSet | None = None,
        batch: bool | None = None,
        registry: bool = False,
        fetch_deadline: float | None = None,
        warm_ahead_us: float = 0.0,
    ) -> None:
        from adapters_store import Store
        from policylib.serve.runtime import DEFAULT_CACHE_BYTES, Fleet, Runtime

        poll_us, warm_ahead_us = check_poll_us(poll_us), check_warm_ahead_us(warm_ahead_us)
        self.robots = check_robots([robot] if robots is None else robots)
        self.batch = len(self.robots) > 1 if batch is None else bool(batch)
        if warm_ahead_us and self.batch:
            raise ConfigError(
                "a warm-ahead warms a robot's own act thread; a batched act thread (several robots, or batch) has none"
            )
        if state_file is not None and len(self.robots) > 1:
            raise ConfigError("state_file names one robot's state; a server of several robots keeps one per robot")
        self.store = store if isinstance(store, Store) else Store(store)
        self.trust = AdapterTrust(trust, self.store)
        self.fleet = Fleet(self.store, base, cache_bytes=DEFAULT_CACHE_BYTES if cache_bytes is None else cache_bytes)
        verify = self.trust.verify if self.trust.enabled else None
        self.config = config if config is not None else zconfig.server_config()
        self.queue_size = int(queue_size)
        options = ServiceOptions(
            store=self.store,
            trust=self.trust,
            config=self.config,
            robots=tuple(self.robots),
            links=self._links,
            poll_us=poll_us,
            spin_backoff=bool(spin_backoff),
            queue_size=self.queue_size,
            warm_ahead_us=warm_ahead_us,
            library_marks=below_bar_adapters(),
        )
        self._services: dict[str, RobotService] = {}
        for r in self.robots:
            sf = Path(state_file) if state_file else state_file_for(self.store.root, r)
            rt = Runtime(fleet=self.fleet, state_file=sf, merge=merge, verify=verify)
            self._services[r] = RobotService(options, r, rt)
        self.initial_task = task
        self._session: zenoh.Session | None = None
        self._stopped = threading.Event()
        self._started_at: float | None = None
        self._presence: Presence | None = None
        #: The Prometheus metrics (a :class:`policylib.serve.metrics.ServerMetrics`), when served.
        self.metrics: Any = None
        # One act thread for every robot, the acts that arrive together computed together.
        self._acts = BatchedActs(self.queue_size) if self.batch else None
        self.registry = bool(registry)
        self.fetch_deadline = fetch_deadline

    # -- the robots --------------------------------------------------------------------
    def service(self, robot: str) -> RobotService:
        """The serving state of one robot.

        :raises KeyError: not a robot of this server.
        """
        return self._services[robot]

    def services(self) -> list[RobotService]:
        """Every robot's serving state, in the order the robots were given."""
        return list(self._services.values())

    # -- lifecycle ---------------------------------------------------------------------
    def start(self) -> PolicyServer:
        """Select each robot's initial task, open the session, declare the queryables, start the threads.

        :raises NetworkError: the session cannot open or declare (one line naming the endpoint and the cause).
        :raises Exception: an initial task cannot be selected.
        :return: this server.
        """
        try:
            for svc in self._services.values():
                svc.initial_select(self.initial_task)
            self._session = s = zconfig.open_session(self.config)
        except BaseException:
            self.fleet.close()
            raise
        try:
            acts = self._acts
            for svc in self._services.values():
                svc.declare(s, acts.handler(svc) if acts is not None else None)
            self._presence = Presence(s, self.robots, self.config).start()
            if self.registry:
                registry_select = _registry_select(s, self.fetch_deadline)
                for svc in self._services.values():
                    svc.registry_select = registry_select
        except BaseException:
            s.close()
            self.fleet.close()
            raise
        self._started_at = time.time()
        if self._acts is not None:
            self._acts.start()
        for svc in self._services.values():
            for t in svc.threads:
                t.start()
        self._log_below_bar()
        links = zconfig.describe_links(self.config)
        for svc in self._services.values():
            active = svc.runtime.active
            task, adapter = (active.task, active.digest) if active else (None, None)
            svc.publish("started", task=task, adapter=adapter, base=self.fleet.base_digest, version=__version__)
            logger.info(
                "serving robot %s (base %s, active task %s): %s", svc.robot, self.fleet.base_digest, task, links
            )
        return self

    def _log_below_bar(self) -> None:
        """Warn once at start-up about each stored task whose adapter the shipped library marks below its bar."""
        first = self._services[self.robots[0]]  # the store and the marks are shared
        for task, text in sorted(first.below_bar(first.refs() or {}).items()):
            logger.warning("task %s is %s; selecting it still works", task, text)

    def locators(self) -> list[str]:
        """The endpoints this server listens on (none in client mode: :func:`.zconfig.listen_endpoints`)."""
        return zconfig.listen_endpoints(self.config)

    def _links(self) -> Links:
        """The session's links: listeners, connected routers and peers, uptime (0 before the start)."""
        routers, peers = self._presence.counts() if self._presence is not None else (0, 0)
        return Links(self.locators(), routers, peers, self.uptime_s())

    def uptime_s(self) -> float:
        """Seconds since the server started serving (0 before the start)."""
        return time.time() - (self._started_at or time.time())

    def stop(self) -> None:
        """Stop serving: close the session (which ends the serving threads), join them."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        for svc in self._services.values():
            svc.publish("stopped")
        if self._presence is not None:
            self._presence.close()  # the tokens go first: the robots are no longer listed as serving
        if self._session is not None:
            self._session.close()  # closes the channels: each loop's recv() raises and returns
        if self._acts is not None:
            self._acts.close()
        for svc in self._services.values():
            for t in svc.threads:
                t.join(timeout=5)
            svc.runtime.close()
        self.fleet.close()
        for r in self.robots:
            logger.info("stopped serving robot %s", r)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until :meth:`stop` (or ``timeout`` seconds); True once stopped."""
        return self._stopped.wait(timeout)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _registry_select(session: zenoh.Session, deadline: float | None) -> Any:
    """The registry step of a ``registry=True`` server's selects (:mod:`policylib.serve.registry_select`)."""
    from policylib.serve.fetch import DEFAULT_FETCH_DEADLINE
    from policylib.serve.registry_select import RegistrySelect

    return RegistrySelect(session, DEFAULT_FETCH_DEADLINE if deadline is None else deadline)
