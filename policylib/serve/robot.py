"""One robot of a :class:`~policylib.serve.server.PolicyServer`: its queryables, serving loops and counters.

Each robot a server serves has a :class:`RobotService`: its own
:class:`~policylib.serve.runtime.Runtime` (active task, persisted state, select lock) over the
server's shared :class:`~policylib.serve.fleet.Fleet`, its own queryables on
``policylib/<robot>/...`` with one thread each (the act thread's is the server's, shared, when it
serves several robots: :mod:`policylib.serve.batched`), its own events publisher,
counters and act-time ring. Nothing a client sends to one robot (a failed select, a bad
request, a flood of acts) reaches the queue, the lock or the state of another.

- ``act`` runs on a dedicated thread that drains the robot's act channel, so its acts are
  serialized and never wait behind a select or an upload. The hot path is: size check,
  msgpack decode, validation, normalization + actor MLP (:meth:`Runtime.act`), encode, reply.
  No store I/O, no info-level logging. Between fast acts the thread busy-polls the channel
  instead of sleeping (:class:`~policylib.serve.actwait.QueryPoller`, ``poll_us``). With a
  warm-ahead (``warm_ahead_us``), it warms the act path shortly before the robot's next act is
  due (:class:`~policylib.serve.actwait.WarmPoller`).
- ``select``, ``status``, ``adapters/add`` and ``prefetch`` (:mod:`policylib.serve.prefetch`) each
  have their own thread (off the hot path).
  On a server whose config asks for zenoh's low-latency transport, the first of their replies
  above that transport's message limit is logged (:func:`warn_large_reply`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from policylib import __version__
from policylib.errors import BadRequest
from policylib.serve import protocol, zconfig
from policylib.serve.actwait import QueryPoller, WarmPoller, warm_up
from policylib.serve.inbox import Inbox
from policylib.serve.intake import check_adapter
from policylib.serve.options import ServiceOptions
from policylib.serve.prefetch import prefetch
from policylib.serve.protocol import ACT, ADD, PREFETCH, SELECT, STATUS, Keys
from policylib.stats import percentiles

logger = logging.getLogger(__name__)

#: server-side act times kept for ``status`` (a power of two)
ACT_TIMES = 4096
#: error replies also logged as warnings: the robot's own state or policy is at fault, not the request
_WARN_CODES = frozenset({protocol.ErrorCode.BAD_POLICY.value, protocol.ErrorCode.STORAGE_ERROR.value})
#: held by the first thread that warns of a reply too large for the low-latency transport (never
#: released: one warning per process)
_LARGE_REPLY_WARNING = threading.Lock()


def warn_large_reply(robot: str, endpoint: str, size: int) -> None:
    """Log, once per process, that a reply exceeds :data:`~policylib.serve.zconfig.LOWLATENCY_MAX_PAYLOAD`
    while the server's config asks for zenoh's low-latency unicast transport.

    The server cannot tell which transport a link uses (a client without the option makes the
    link fall back to zenoh's default transport, which fragments), so this is a warning, not an error.

    :param robot: the robot whose queryable replied.
    :param endpoint: the endpoint (``status``, ...).
    :param size: the reply's size in bytes.
    """
    if _LARGE_REPLY_WARNING.acquire(blocking=False):
        logger.warning(
            "the %s byte %s reply of robot %s exceeds the %s byte limit of zenoh's low-latency unicast transport "
            "(--lowlatency), which does not fragment: a client on that transport does not receive it and its "
            "request times out; a client on zenoh's default transport does (logged once)",
            f"{size:,}",
            endpoint,
            robot,
            f"{zconfig.LOWLATENCY_MAX_PAYLOAD:,}",
        )


def state_file_for(store_root: Path, robot: str) -> Path:
    """Where the active task of ``robot`` is persisted: ``<store>/runtime/<robot>.json``."""
    return Path(store_root) / "runtime" / f"{protocol.validate_robot(robot)}.json"


class RobotService:
    """The queryables, serving loops, events and counters of one robot of a server.

    :param options: what it shares with the other robots of its server (:class:`ServiceOptions`).
    :param robot: the robot id.
    :param runtime: the robot's :class:`~policylib.serve.runtime.Runtime` (on the server's fleet).
    """

    def __init__(self, options: ServiceOptions, robot: str, runtime: Any) -> None:
        self.options = options
        self.keys = Keys(robot)
        self.robot = robot
        self.runtime = runtime
        self._publisher: Any = None
        self._act_queryable: Any = None  # the act queryable when the server's act thread answers it
        self._queryables: list[Any] = []  # the others (kept: a queryable lives while it is referenced)
        self._pub_lock = threading.Lock()
        self.threads: list[threading.Thread] = []
        self.served = {ep: 0 for ep in protocol.QUERYABLES}  # each entry written by one thread only
        self.errors = {ep: 0 for ep in protocol.QUERYABLES}
        self._act_times = np.zeros(ACT_TIMES, np.float64)  # ring of server-side act times (s)
        self._last_warning = ""
        self._codes: dict[str, int] = {}  # error replies by code (written under _codes_lock)
        self._codes_lock = threading.Lock()
        #: the registry step of selects (set by a ``registry=True`` server once its session is open)
        self.registry_select: Any = None
        #: the server's Prometheus metrics (set when ``serve --metrics-port`` serves them)
        self.metrics: Any = None
        #: how the act thread waits (a :class:`~policylib.serve.actwait.QueryPoller` or, with a warm-ahead,
        #: a :class:`~policylib.serve.actwait.WarmPoller`: its ``warms`` counts the warm-ups), once declared
        self.act_poller: Any = None

    # -- lifecycle ---------------------------------------------------------------------
    def initial_select(self, task: str | None) -> None:
        """Restore the robot's persisted task; else select ``task`` (an error if it cannot serve)."""
        restored = None
        try:
            restored = self.runtime.restore()
        except Exception as e:
            logger.warning(
                "could not restore the last active task of robot %s from %s: %s", self.robot, self.runtime.state_file, e
            )
        if restored is not None:
            logger.info("restored active task %s (%s) of robot %s", restored.task, restored.digest, self.robot)
        elif task:
            # An explicit --task that cannot serve is a start error; one that cannot be persisted
            # (a full disk) serves from memory, and the runtime logs that a restart will not restore it.
            self.runtime.select(task, must_persist=False)

    def declare(self, session: zenoh.Session, act_handler: Any = None) -> None:
        """Declare the events publisher and one queryable (and its serving thread) per endpoint.

        :param act_handler: the act queryable's handler when the server's act thread answers every
            robot's acts (:class:`~policylib.serve.batched.BatchedActs`); then this robot has no act
            thread of its own. ``None``: a FIFO channel and an act thread of this robot's.
        :raises NetworkError: a declaration failed.
        """
        queue_size = self.options.queue_size
        endpoints = [e for e in protocol.QUERYABLES if not (e == ACT and act_handler is not None)]
        try:
            self._publisher = session.declare_publisher(self.keys.events)
            # The act thread's poller needs a FIFO channel, its warm-ahead a wait with a timeout (an Inbox);
            # the control threads sleep in an Inbox.
            warm = self.options.warm_ahead_us > 0
            inboxes = {e: Inbox(queue_size, self._refuser(e)) for e in endpoints if e != ACT or warm}
            queryables = [
                session.declare_queryable(
                    protocol.key(self.robot, e),
                    inboxes[e].handler() if e in inboxes else zenoh.handlers.FifoChannel(queue_size),
                )
                for e in endpoints
            ]
            if act_handler is not None:
                self._act_queryable = session.declare_queryable(self.keys.act, act_handler)
        except zenoh.ZError as e:
            raise zconfig.session_error(e, self.options.config, f"declare the keys of robot {self.robot}") from None
        handlers = {
            SELECT: self._handle_select,
            STATUS: self._handle_status,
            ADD: self._handle_add,
            PREFETCH: self._handle_prefetch,
        }
        self._queryables = queryables
        for endpoint, q in zip(endpoints, queryables, strict=True):
            if endpoint == ACT:
                loop, args = self._act_loop, (self._poller(inboxes.get(ACT, q)),)
            else:
                loop, args = self._control_loop, (inboxes[endpoint], endpoint, handlers[endpoint])
            name = f"policylib-{self.robot}-{endpoint.replace('/', '-')}"
            self.threads.append(threading.Thread(target=loop, args=args, daemon=True, name=name))

    # -- events ------------------------------------------------------------------------
    def publish(self, event: str, **fields: Any) -> None:
        """Publish one event on ``policylib/<robot>/events`` (never raises); the server's metrics see it too."""
        metrics = self.metrics
        if metrics is not None:
            metrics.observe_event(self.robot, event, fields)
        pub = self._publisher
        if pub is None:
            return
        try:
            data = protocol.encode_event(event, robot=self.robot, **fields)
            with self._pub_lock:
                pub.put(data)
        except Exception as e:
            logger.debug("could not publish %s event: %s", event, e)

    # -- serving loops -------------------------------------------------------------------
    def _reply_error(self, query, exc: BaseException, endpoint: str) -> None:
        try:
            code, payload = protocol.error_payload(exc)
            if code == protocol.ErrorCode.INTERNAL.value:
                logger.error("internal error on %s of robot %s: %s", endpoint, self.robot, exc, exc_info=exc)
            elif code in _WARN_CODES:
                message = protocol.error_message(exc)
                if message != self._last_warning:  # once per cause, not once per act
                    self._last_warning = message
                    logger.warning("%s error reply %s (robot %s): %s", endpoint, code, self.robot, message)
            else:
                logger.debug("%s error reply %s (robot %s): %s", endpoint, code, self.robot, exc)
            # Counted before the reply: a status asked after the querier saw this error counts it.
            self.errors[endpoint] += 1
            with self._codes_lock:
                self._codes[code] = self._codes.get(code, 0) + 1
            query.reply_err(payload)
            self.publish("error", endpoint=endpoint, code=code, message=protocol.error_message(exc))
        except Exception as e:  # the querier may be gone; never let this kill the loop
            logger.debug("could not send an error reply on %s: %s", endpoint, e)

    def _poller(self, queryable: Any) -> Any:
        """The act thread's poller (:attr:`act_poller`) over the act queryable's FIFO channel, or over its
        inbox with a warm-ahead."""
        opts = self.options
        if isinstance(queryable, Inbox):
            runtime = self.runtime
            warm = lambda payload: warm_up(runtime, payload)  # noqa: E731
            self.act_poller = WarmPoller(queryable, opts.poll_us, opts.spin_backoff, opts.warm_ahead_us, warm)
        else:
            self.act_poller = QueryPoller(queryable, opts.poll_us, opts.spin_backoff)
        return self.act_poller

    def _act_loop(self, poller: Any) -> None:
        """The hot path. One thread, FIFO: acts are computed one at a time, in order.

        Polls for the next act after one that came within ``poll_us`` of its predecessor
        (see :class:`~policylib.serve.server.PolicyServer`); otherwise sleeps in ``recv()``.

        :param poller: how it waits for the next act (:meth:`_poller`).
        """
        np.seterr(invalid="ignore")  # this thread only: a NaN/Inf obs is an error reply, not also a warning
        runtime = self.runtime
        reply_key = zenoh.KeyExpr(self.keys.act)
        decode, obs_dim = protocol.decode_act, runtime.fleet.obs_dim
        limit = protocol.MAX_PAYLOAD[ACT]
        served = self.served
        encode = protocol.ActReplyEncoder("", "")  # replaced on the first act of each adapter
        ring, mask, clock = self._act_times, len(self._act_times) - 1, time.perf_counter
        while True:
            try:
                query = poller.next()
            except zenoh.ZError:
                return  # session closed
            if query is None:  # the inbox closed with the session
                logger.info("robot %s: %d acts, %d warm-ups of the act path", self.robot, served[ACT], poller.warms)
                return
            t0 = clock()
            raw = answered = None
            with query:
                try:
                    payload = query.payload
                    if payload is None:
                        raise BadRequest(f'act needs a payload: {{"obs": <{obs_dim} x float32>}}')
                    if len(payload) > limit:
                        protocol.check_size(ACT, len(payload))
                    raw = payload.to_bytes()
                    obs, seq, task = decode(raw, obs_dim)
                    r = runtime.act(obs, task)
                    if r.digest is not encode.adapter or r.task is not encode.task:
                        encode = protocol.ActReplyEncoder(r.task, r.digest)
                    n = served[ACT]
                    served[ACT] = n + 1  # before the reply, so that a status asked after it counts this act
                    try:
                        query.reply(reply_key, encode(r.action, seq))
                    except BaseException:
                        served[ACT] = n  # not served: the error reply counts it
                        raise
                    ring[n & mask] = clock() - t0
                    answered = raw
                except Exception as e:
                    self._reply_error(query, e, ACT)
            poller.answered(answered)

    def _refuser(self, endpoint: str) -> Callable[[Any], None]:
        """What answers a query of ``endpoint`` beyond the queue's capacity: a ``bad_request`` error reply."""
        exc = BadRequest(f"robot {self.robot} has {self.options.queue_size} {endpoint} requests waiting; try again")
        return lambda query: self._reply_error(query, exc, endpoint)

    def _control_loop(self, inbox: Inbox, endpoint: str, handler: Callable[[bytes | None], bytes]) -> None:
        reply_key = zenoh.KeyExpr(protocol.key(self.robot, endpoint))
        limit = protocol.MAX_PAYLOAD[endpoint]
        reply_limit = zconfig.LOWLATENCY_MAX_PAYLOAD if zconfig.is_lowlatency(self.options.config) else None
        while (query := inbox.recv()) is not None:
            with query:
                try:
                    payload = query.payload
                    data = None
                    if payload is not None:
                        if len(payload) > limit:
                            protocol.check_size(endpoint, len(payload))
                        data = payload.to_bytes()
                    reply = handler(data)
                    self.served[endpoint] += 1  # before the reply, as for acts
                    try:
                        query.reply(reply_key, reply)
                    except BaseException:
                        self.served[endpoint] -= 1
                        raise
                    if reply_limit is not None and len(reply) > reply_limit:
                        warn_large_reply(self.robot, endpoint, len(reply))
                except Exception as e:
                    self._reply_error(query, e, endpoint)

    def _handle_select(self, data: bytes | None) -> bytes:
        if data is None:
            raise BadRequest('select needs a payload: {"task": <name>}')
        req = protocol.decode_request(SELECT, data)
        prev = self.runtime.active
        via = self.registry_select
        fetched, registry = False, None
        if via is not None:  # serve --registry: fetch a task this robot lacks or holds at an older adapter
            step = via.select(self, req.task)
            r, fetched, registry = step.result, step.fetched, step.registry
        else:
            r = self.runtime.select(req.task)
        warning = self.bar_warning(r.task, r.digest)
        if warning is not None:
            logger.warning("robot %s selected %s", self.robot, warning)
        selected = {
            "task": r.task,
            "adapter": r.digest,
            "select_ms": r.select_ms,
            "swap_ms": r.select_ms,  # the older name, for one release
            "cached": r.cached,
            "previous": prev.task if prev else None,
            **({"fetched": fetched, "registry": registry} if via is not None else {}),
        }
        for event in protocol.SELECTED_EVENTS:  # the event, then its older name, for one release
            self.publish(event, **selected)
        reply = protocol.SelectReply(
            task=r.task,
            adapter=r.digest,
            select_ms=r.select_ms,
            cached=r.cached,
            warning=warning,
            fetched=fetched,
            registry=registry,
        )
        return protocol.encode(reply)

    # -- status ------------------------------------------------------------------------
    def bar_warning(self, task: str, digest: str) -> str | None:
        """``<task> (adapter <digest>), which the shipped library marks below the 98% bar: held-out ...``,
        or ``None`` for an adapter the library does not mark below its bar."""
        found = self.options.library_marks.get(str(digest))
        if found is None:
            return None
        return f"{task} (adapter {digest}), which the shipped library marks {found[1].text()}"

    def below_bar(self, refs: dict[str, str]) -> dict[str, str]:
        """The tasks of ``refs`` (task -> digest) whose adapter the shipped library marks below its bar,
        task -> the mark's text."""
        marks = self.options.library_marks
        return {t: marks[d][1].text() for t, d in refs.items() if d in marks}

    def refs(self) -> dict[str, str] | None:
        """The store's refs, task -> adapter digest; ``None`` (and a warning) when it cannot list them."""
        try:
            return {t: str(d) for t, d in self.options.store.refs().items()}
        except Exception as e:  # the status reply says so (no task list) rather than failing
            logger.warning("cannot list the store's tasks: %s", e)
            return None

    def memory(self) -> dict[str, int]:
        """Bytes of this robot (``robot``: its act-time ring and its share of the folded copy it acts
        with) and of the whole process (``base``, ``adapters``, ``folded``, ``rss``), and ``robots``."""
        mem = {"robot": int(self._act_times.nbytes + self.runtime.own_nbytes())}
        mem.update(self.runtime.fleet.memory())
        mem["robots"] = len(self.options.robots)
        return mem

    def status(self) -> protocol.StatusReply:
        """The current status (what the ``status`` queryable replies)."""
        opts, active, refs = self.options, self.runtime.active, self.refs()
        with self._codes_lock:
            codes = dict(self._codes)
        links = opts.links()
        return protocol.StatusReply(
            robot=self.robot,
            active_task=active.task if active else None,
            adapter=active.digest if active else None,
            base=self.runtime.fleet.base_digest,
            cached_tasks=self.runtime.fleet.cached(),
            tasks=sorted(refs or ()),
            adapters=refs,
            served=sum(self.served.values()),
            errors=sum(self.errors.values()),
            acts=self.served[ACT],
            errors_by_code=codes,
            listeners=links.listeners,
            routers=links.routers,
            peers=links.peers,
            uptime_s=links.uptime_s,
            act_us=self.act_times_us(),
            act_poll_us=opts.poll_us,
            trust_policy=opts.trust.enabled,
            signer=opts.trust.signer_of(active.task, active.digest) if active else None,
            robots=list(opts.robots),
            memory=self.memory(),
            below_bar=self.below_bar(refs or {}),
            **self.runtime.fleet.spec.status_fields(),
            version=__version__,
            protocol=protocol.PROTOCOL_VERSION,
        )

    def act_times_us(self) -> dict[str, float]:
        """p50/p99 (µs) of the server-side time of the last (up to :data:`ACT_TIMES`) successful acts.

        :return: ``{"p50", "p99", "n"}``, or ``{}`` before the first act.
        """
        n = min(self.served[ACT], len(self._act_times))
        if n == 0:
            return {}
        p = percentiles(self._act_times[:n], scale=1e6)
        return {"p50": p["p50"], "p99": p["p99"], "n": float(p["n"])}

    def _handle_status(self, data: bytes | None) -> bytes:
        protocol.decode_request(STATUS, data)
        return protocol.encode(self.status())

    # -- adapters/add ------------------------------------------------------------------
    def add_adapter(
        self, task: str, data: bytes, digest: str | None = None, signature: bytes | None = None
    ) -> protocol.AddReply:
        """Verify an adapter against the server's base, store it under ``task``, cache it.

        The store and the cache are the server's: every robot it serves can select the task next.

        :param task: the task name to store it under.
        :param data: the adapter file's bytes.
        :param digest: the sha256 digest announced with it (checked when given).
        :param signature: its detached signature document, stored with it.
        :raises DigestMismatch, AdapterError, IncompatibleAdapterError: see
            :func:`policylib.serve.intake.check_adapter`.
        :raises UntrustedAdapterError: refused by the trust policy
            (:meth:`policylib.serve.trustcheck.AdapterTrust.accept_push`).
        :raises adapters_store.StoreError: invalid task name or tensors, or the store write failed.
        :return: the reply (stored digest, whether it was stored already).
        """
        store, trust = self.options.store, self.options.trust
        adapter = check_adapter(data, digest, self.runtime.fleet.base_digest, self.runtime.fleet.base_meta)
        new_signature = trust.accept_push(task, adapter, signature)
        res = store.add_adapter(adapter, task)
        if new_signature is not None:
            store.add_signature(adapter, new_signature)
        self.runtime.fleet.preload(task, adapter)  # verified, loadable, and the next select is a cache hit
        logger.info(
            "added adapter %s for task %s (%d bytes%s)",
            res.digest,
            task,
            len(data),
            ", already stored" if res.existed else "",
        )
        self.publish("adapter_added", task=task, adapter=str(res.digest), previous=res.previous, size=len(data))
        previous = str(res.previous) if res.previous else None
        return protocol.AddReply(task=task, adapter=str(res.digest), existed=bool(res.existed), previous=previous)

    def _handle_add(self, data: bytes | None) -> bytes:
        if data is None:
            raise BadRequest('adapters/add needs a payload: {"task": <name>, "adapter": <bytes>}')
        req = protocol.decode_request(ADD, data)
        return protocol.encode(self.add_adapter(req.task, req.adapter, req.digest, req.signature))

    def _handle_prefetch(self, data: bytes | None) -> bytes:
        if data is None:
            raise BadRequest('prefetch needs a payload: {"tasks": [<name>, ...]}')
        return protocol.encode(prefetch(self, protocol.decode_request(PREFETCH, data)))  # type: ignore[arg-type]
