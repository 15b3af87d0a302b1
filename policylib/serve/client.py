"""A small client of the policy service (used by the supervisor, the trainer push, the
robot controller example and the tests).

::

    from policylib.serve.client import PolicyClient
    from policylib.serve.zconfig import client_config

    with PolicyClient("robot0", client_config(["tcp/127.0.0.1:7447"])) as client:
        client.wait_ready()
        client.select("reach-v3")
        reply = client.act(obs, task="reach-v3")     # reply.action: float32 (4,)

Every error reply raises a :class:`policylib.errors.ServiceError` subclass
(``RemoteTaskMismatch``, ``RemoteUnknownTask``, ...) whose ``code`` is the wire code;
no reply within the timeout raises :class:`~policylib.errors.ServiceTimeout`, whose message
gives the time actually waited (a query that nothing serves ends before its timeout).
A session that cannot open raises :class:`~policylib.errors.NetworkError`
(:func:`policylib.serve.zconfig.open_session`).

:func:`serving_robots` lists the robots that serve (their liveliness tokens) and
:func:`subscribe_events` follows the events of one robot or of all.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import zenoh

from adapters_store.formats import ParsedObject
from adapters_store.names import digest_of
from adapters_store.readers import read_input_file
from policylib.errors import BadReply, ProtocolError, ServiceTimeout, TooLarge
from policylib.serve import protocol, zconfig
from policylib.serve.hostqos import SpinBackoff, check_poll_us, poll_recv
from policylib.serve.protocol import ADD, PREFETCH, SELECT, STATUS, Keys

logger = logging.getLogger(__name__)

DEFAULT_TIMEOUT = 5.0
#: the error payload zenoh replies with when a query times out (a server's errors are msgpack maps)
_ZENOH_TIMEOUT = b"Timeout"
#: Uploads can take longer (validation + fsync on the robot).
ADD_TIMEOUT = 60.0
#: Seconds before a request whose query ended without a reply is sent again (doubling each time).
EMPTY_RETRY_S = 0.05
#: The longest wait between two such repeats.
EMPTY_RETRY_MAX_S = 0.5
#: What a query or a view that got nothing says under TLS or access control (a denial looks like silence).
ACCESS_HINT = (
    "under access control a query the role may not make gets no reply either: check that this "
    "program has the config of a role allowed to use it (docs/security.md); the router or server "
    "run with --log-denials logs each denial"
)


def guarded(config: Any) -> bool:
    """Whether a Zenoh config has mutual TLS or access control (where a denial looks like silence)."""
    return config is not None and (zconfig.mtls_enabled(config) or zconfig.acl_enabled(config))


#: Seconds a liveliness query for the serving robots waits for answers.
DISCOVERY_TIMEOUT = 2.0
#: The liveliness key expression of every serving robot.
ALIVE_ANY = f"{protocol.KEY_PREFIX}/*/{protocol.ALIVE}"


def adapter_payload(adapter: bytes | Path | str | ParsedObject) -> tuple[bytes, str]:
    """An adapter to send and its digest, hashed once: the bytes given, those of a parsed file (whose
    digest is known), or those of a file, read with the store's one bounded reader (a regular file
    of at most :data:`adapters_store.MAX_OBJECT_BYTES`, as ``add-adapter`` reads; a FIFO or a
    device is refused, never read).

    :raises adapters_store.BadInputFile: a file that is missing, not a regular file, too large or unreadable.
    """
    if isinstance(adapter, ParsedObject):
        return adapter.data, str(adapter.digest)
    data = read_input_file(adapter, what="the adapter file") if isinstance(adapter, (str, Path)) else bytes(adapter)
    return data, str(digest_of(data))


def waited_phrase(t0: float, timeout: float) -> str:
    """``"within 3 s"``: the time waited since ``t0`` (``time.monotonic()``), as a message says it.

    :param t0: when the wait began.
    :param timeout: the configured timeout, said when the wait took that long.
    :return: the phrase (the measured time, and why, when the wait ended early).
    """
    waited = time.monotonic() - t0
    if abs(waited - timeout) <= max(0.1 * timeout, 0.05):
        return f"within {timeout:g} s"
    if waited < timeout:
        return f"within {waited:.2f} s: the query ended before its {timeout:g} s timeout, so no server answers it"
    return f"within {waited:.2f} s"


_User = TypeVar("_User", bound="SessionUser")


class SessionUser:
    """A client over one zenoh session: its own, opened from ``config`` (default
    :func:`~policylib.serve.zconfig.client_config`) and closed by :meth:`close`, or a shared
    ``session``, left open.

    :raises NetworkError: its own session cannot open (:func:`~policylib.serve.zconfig.open_session`).
    """

    def __init__(self, config: zenoh.Config | None = None, *, session: zenoh.Session | None = None) -> None:
        self._own = session is None
        self.session = session if session is not None else zconfig.open_session(config)

    def close(self) -> None:
        """Close the session (if this client opened it)."""
        if self._own and not self.session.is_closed():
            self.session.close()

    def __enter__(self: _User) -> _User:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PolicyClient(SessionUser):
    """Talks to ``policylib/<robot>/*``.

    :param robot: the robot id.
    :param config: a zenoh config (default: :func:`policylib.serve.zconfig.client_config`, which
        connects to ``tcp/127.0.0.1:7447``).
    :param timeout: default seconds to wait for a reply.
    :param session: an open session to share (not closed by :meth:`close`).
    :param spin_us: :meth:`act` polls for its reply (``try_recv``, with ``sched_yield()``
        between polls, so anything else runnable on the core goes first) for up to this many
        µs, then sleeps in ``recv()``. 0 (the default) always sleeps. A controller that waits
        for each action anyway saves the wake-up this way: ``examples/robot_controller.py``
        uses :data:`policylib.serve.hostqos.CONTROLLER_SPIN_US` (measured in docs/benchmarks.md).
        The spin backs off while the CPU is contended, as the server's does
        (:class:`~policylib.serve.hostqos.SpinBackoff`).
    :param lowlatency: whether the session uses zenoh's low-latency unicast transport, which does
        not fragment: a request above :data:`~policylib.serve.zconfig.LOWLATENCY_MAX_PAYLOAD` then
        raises :class:`~policylib.errors.TooLarge` before it is sent (:meth:`request`). ``None``
        (the default): what ``config`` asks for (:func:`~policylib.serve.zconfig.is_lowlatency`)
        when the client opens its session; for a shared ``session``, whose config zenoh does not
        expose, unknown and treated as ``False`` (no check).
    :param act_dim: the number of float32 an act reply must hold (``None``: any; a base's
        ``status`` names its ``act_dim``).
    :raises ConfigError: ``spin_us`` outside ``[0, MAX_POLL_US]`` or not a number.
    """

    def __init__(
        self,
        robot: str = protocol.DEFAULT_ROBOT,
        config: zenoh.Config | None = None,
        *,
        timeout: float = DEFAULT_TIMEOUT,
        session: zenoh.Session | None = None,
        spin_us: float = 0.0,
        lowlatency: bool | None = None,
        act_dim: int | None = None,
    ) -> None:
        self.keys = Keys(robot)
        #: the action size a reply must have (``None``: any; ``status`` names the base's, ``act_dim``)
        self.act_dim = act_dim
        self.spin_s = check_poll_us(spin_us) * 1e-6  # before the session opens: nothing to clean up
        self._backoff = SpinBackoff() if self.spin_s else None
        self.robot = robot
        self.timeout = float(timeout)
        if lowlatency is None:
            lowlatency = session is None and config is not None and zconfig.is_lowlatency(config)
        #: Whether requests are held to :data:`~policylib.serve.zconfig.LOWLATENCY_MAX_PAYLOAD`.
        self.lowlatency = bool(lowlatency)
        #: the config turns on mutual TLS or access control: a timeout may be a denial
        self.guarded = guarded(config)
        super().__init__(config, session=session)
        self._act_querier = self.session.declare_querier(self.keys.act, timeout=self.timeout)
        self._publisher: Any = None

    # -- plumbing ------------------------------------------------------------------------
    def _reply_payload(self, replies, spin_s: float = 0.0) -> bytes | None:
        """The first reply's payload; ``None`` when the query ended without one.

        :raises ServiceError: the first reply is a server's error reply.
        """
        try:
            # the first reply: no need to wait for the query's final message
            reply = poll_recv(replies, spin_s, self._backoff)
        except zenoh.ZError:  # the channel closed without a reply: nobody answered in time
            return None
        if reply is None:
            return None
        ok = reply.ok
        if ok is not None:
            return ok.payload.to_bytes()
        err = reply.err.payload.to_bytes()
        if err == _ZENOH_TIMEOUT:  # zenoh's own error reply when a reached queryable did not answer in time
            return None
        raise protocol.decode_error(err)

    def _no_reply(self, key: str, timeout: float, t0: float, tries: int = 1) -> ServiceTimeout:
        if tries == 1:
            waited = waited_phrase(t0, timeout)
        else:
            waited = f"within {timeout:g} s ({tries} queries, each ended without a reply)"
        hint = f"; {ACCESS_HINT}" if self.guarded else ""
        return ServiceTimeout(
            f"no reply on {key} {waited} (is `policylib serve --robot {self.robot}` running and reachable?{hint})"
        )

    def _first_reply(self, replies, key: str, timeout: float, t0: float, spin_s: float = 0.0) -> bytes:
        data = self._reply_payload(replies, spin_s)
        if data is None:
            raise self._no_reply(key, timeout, t0)
        return data

    def request(self, endpoint: str, payload: bytes | None, timeout: float | None = None) -> bytes:
        """Send raw bytes to a queryable endpoint; return the raw reply payload.

        A query that ends without any reply while the timeout has time left is sent again
        (after :data:`EMPTY_RETRY_S`, doubling up to :data:`EMPTY_RETRY_MAX_S`), until a reply
        comes or the timeout is spent: right after a server or a router reconnects, zenoh can
        end a query at once with no reply although the server is about to answer
        (eclipse-zenoh/zenoh#2767). select, status, prefetch and adapters/add are idempotent, so a repeat is safe.
        :meth:`act` does not repeat: its deadline is one control period.

        :raises TooLarge: before anything is sent, a payload above
            :data:`~policylib.serve.zconfig.LOWLATENCY_MAX_PAYLOAD` on a low-latency session
            (:func:`lowlatency_too_large`).
        :raises ServiceError: on an error reply; ServiceTimeout when nobody answers in time.
        """
        key = protocol.key(self.robot, endpoint)
        if self.lowlatency and payload is not None and len(payload) > zconfig.LOWLATENCY_MAX_PAYLOAD:
            raise lowlatency_too_large(key, len(payload))
        t = self.timeout if timeout is None else float(timeout)
        t0 = time.monotonic()
        deadline, pause, tries = t0 + t, EMPTY_RETRY_S, 0
        while True:
            tries += 1
            left = max(deadline - time.monotonic(), 0.001)
            data = self._reply_payload(self.session.get(key, payload=payload, timeout=left))
            if data is not None:
                return data
            left = deadline - time.monotonic()
            if left <= 0.01:
                raise self._no_reply(key, t, t0, tries)
            logger.debug("%s: query %d ended without a reply; again in %.2f s", key, tries, min(pause, left))
            time.sleep(min(pause, left))
            pause = min(pause * 2, EMPTY_RETRY_MAX_S)

    # -- the API -------------------------------------------------------------------------
    def act(self, obs: np.ndarray | list[float], task: str | None = None, seq: int | None = None) -> protocol.Action:
        """The active policy's action for one observation.

        :param task: if given, the server refuses (``task_mismatch``) when another task is active.
        :param seq: echoed back in the reply.
        :raises RemoteTaskMismatch, RemoteNoActiveTask, RemoteBadObs, ServiceTimeout:
        """
        payload = protocol.encode_act(np.asarray(obs, dtype=np.float32), seq, task)
        t0 = time.monotonic()
        replies = self._act_querier.get(payload=payload)
        data = self._first_reply(replies, self.keys.act, self.timeout, t0, self.spin_s)
        return protocol.decode_act_reply(data, self.act_dim)

    def select(self, task: str, timeout: float | None = None) -> protocol.SelectReply:
        """Make ``task`` active; returns once the new adapter serves.

        :raises RemoteUnknownTask, RemoteIncompatibleAdapter, RemoteCorruptAdapter, ServiceTimeout:
        """
        data = self.request(SELECT, protocol.encode(protocol.SelectRequest(task=task)), timeout)
        return protocol.decode_reply(SELECT, data)  # type: ignore[return-value]

    def prefetch(self, tasks: list[str] | tuple[str, ...], timeout: float | None = None) -> protocol.PrefetchReply:
        """Load and verify ``tasks``' adapters into the robot's cache (fetched from the registry by a
        ``serve --registry`` robot that lacks them); the active task does not change.

        A task that cannot be prefetched is not an error reply: its result says ``ok: false`` with
        the error's wire code (:class:`~policylib.serve.protocol.PrefetchResult`).

        :raises RemoteBadRequest: no task, more than :data:`~policylib.serve.protocol.MAX_PREFETCH_TASKS`, a bad name.
        :raises ServiceTimeout: no reply in time (a fetch included).
        """
        data = self.request(
            PREFETCH, protocol.encode(protocol.PrefetchRequest.model_construct(tasks=list(tasks))), timeout
        )
        return protocol.decode_reply(PREFETCH, data)  # type: ignore[return-value]

    def status(self, timeout: float | None = None) -> protocol.StatusReply:
        """The server's status (active task, adapter, base, cached tasks, counters)."""
        data = self.request(STATUS, protocol.pack({}), timeout)
        return protocol.decode_reply(STATUS, data)  # type: ignore[return-value]

    def add_adapter(
        self,
        task: str,
        adapter: bytes | Path | str | ParsedObject,
        timeout: float | None = None,
        signature: bytes | None = None,
    ) -> protocol.AddReply:
        """Push an adapter (bytes, a file path or a parsed file) for ``task``; returns the stored digest.

        The adapter's sha256 is sent along so the server detects corruption in transit.

        :param signature: the adapter's detached signature document (``policylib sign``); a
            robot with a trust policy refuses an adapter without a valid one.
        :raises TooLarge: locally, above the 16 MiB limit, or on a low-latency session above
            :data:`~policylib.serve.zconfig.LOWLATENCY_MAX_PAYLOAD` (a rank-8 adapter already is).
        :raises RemoteIncompatibleAdapter, RemoteCorruptAdapter, RemoteUntrustedAdapter, ServiceTimeout:
        """
        return self._add(task, *adapter_payload(adapter), timeout, signature)

    def _add(self, task: str, data: bytes, digest: str, timeout: float | None, signature: bytes | None):
        req = protocol.encode(protocol.AddRequest(task=task, adapter=data, digest=digest, signature=signature or None))
        protocol.check_size(ADD, len(req))
        reply = self.request(ADD, req, ADD_TIMEOUT if timeout is None else timeout)
        return protocol.decode_reply(ADD, reply)  # type: ignore[return-value]

    def wait_ready(self, timeout: float = 30.0, interval: float = 0.1) -> protocol.StatusReply:
        """Poll ``status`` until the server answers (e.g. right after it was started).

        :raises ServiceTimeout: no answer within ``timeout`` seconds.
        """
        t0 = time.monotonic()
        deadline = t0 + timeout
        while True:
            try:
                return self.status(timeout=min(2.0, max(0.1, deadline - time.monotonic())))
            except ServiceTimeout:
                if time.monotonic() >= deadline:
                    raise ServiceTimeout(
                        f"the server for robot {self.robot!r} did not answer {waited_phrase(t0, timeout)}"
                    ) from None
                time.sleep(max(0.0, min(interval, deadline - time.monotonic())))

    # -- events --------------------------------------------------------------------------
    def publish_event(self, event: str, **fields: Any) -> None:
        """Publish on ``policylib/<robot>/events/controller`` (the controller's ``episode`` reports,
        ``safe_stop``, ``resumed``); subscribers ignore server event kinds published there."""
        if self._publisher is None:
            self._publisher = self.session.declare_publisher(self.keys.controller_events)
        self._publisher.put(protocol.encode_event(event, robot=self.robot, **fields))

    def subscribe_events(self, callback: Callable[[protocol.Event], None]):
        """Call ``callback(event)`` for every well-formed event of this robot (malformed ones are skipped).

        :returns: the zenoh subscriber (undeclare it, or close the client, to stop).
        """
        return subscribe_events(self.session, callback, self.robot)


def lowlatency_too_large(key: str, size: int) -> TooLarge:
    """The error of a request too large for zenoh's low-latency unicast transport.

    :param key: the key expression the request was for.
    :param size: the payload's size in bytes.
    :return: the :class:`~policylib.errors.TooLarge` to raise (naming the key, the size, the limit,
        why and what to do).
    """
    return TooLarge(
        f"the {size:,} byte request to {key} exceeds the {zconfig.LOWLATENCY_MAX_PAYLOAD:,} byte limit of a "
        "session on zenoh's low-latency unicast transport, which does not fragment messages (zenoh would "
        "drop it without an error); send it over a session without the low-latency transport (no "
        "--lowlatency): it interoperates with a `policylib serve --lowlatency` server, whose link then "
        "falls back to zenoh's default transport"
    )


def events_key(robot: str = "*") -> str:
    """The events key expression of ``robot``, or of every robot for ``*``: the server's
    ``events`` and the controller's ``events/controller`` (``events/**`` matches both).

    :raises BadRequest: an invalid robot id.
    """
    where = "*" if robot == "*" else protocol.validate_robot(robot)
    return f"{protocol.KEY_PREFIX}/{where}/{protocol.EVENTS}/**"


def _forged(sample: zenoh.Sample, ev: protocol.Event) -> bool:
    """A server event kind published on a controller's key: a controller may not speak for the server."""
    return str(sample.key_expr).endswith("/" + protocol.CONTROLLER_EVENTS) and ev.event in protocol.SERVER_EVENTS


def subscribe_events(session: zenoh.Session, callback: Callable[[protocol.Event], None], robot: str = "*"):
    """Call ``callback(event)`` for every well-formed event of ``robot`` (``*``: of every robot).

    Malformed publications are skipped (logged at debug level); an exception of the callback
    is logged and the subscription goes on.

    :param session: an open zenoh session.
    :param callback: called from zenoh's thread with each :class:`~policylib.serve.protocol.Event`.
    :param robot: a robot id, or ``*``.
    :raises BadRequest: an invalid robot id.
    :returns: the zenoh subscriber (undeclare it, or close the session, to stop).
    """

    def _on_sample(sample: zenoh.Sample) -> None:
        try:
            ev = protocol.decode_event(sample.payload.to_bytes())
        except ProtocolError as e:
            logger.debug("ignoring malformed event: %s", e)
            return
        if _forged(sample, ev):
            logger.warning("ignoring a %r event published on %s: only the server emits it", ev.event, sample.key_expr)
            return
        try:
            callback(ev)
        except Exception:
            logger.exception("event callback failed")

    return session.declare_subscriber(events_key(robot), _on_sample)


def serving_robots(session: zenoh.Session, timeout: float = DISCOVERY_TIMEOUT) -> list[str]:
    """The robots whose server holds its liveliness token ``policylib/<robot>/alive``.

    :param session: an open zenoh session that reaches the robots (a peer of them, or through a router).
    :param timeout: seconds to wait for the answers.
    :return: the robot ids, sorted.
    """
    robots = set()
    for reply in session.liveliness().get(ALIVE_ANY, timeout=timeout):
        ok = reply.ok
        if ok is None:
            continue
        parts = str(ok.key_expr).split("/")
        if len(parts) == 3 and protocol.ROBOT_PATTERN.fullmatch(parts[1]):
            robots.add(parts[1])
    return sorted(robots)


def push_adapter(
    path: Path | str | ParsedObject,
    task: str,
    robot: str = protocol.DEFAULT_ROBOT,
    config: zenoh.Config | None = None,
    timeout: float = ADD_TIMEOUT,
    signature: bytes | None = None,
    reply: bool = False,
) -> Any:
    """Send an adapter file to ``policylib/<robot>/adapters/add``; return the acknowledged digest
    (with ``reply``: the whole :class:`~policylib.serve.protocol.AddReply`, ``previous`` included).

    This is what ``policylib push`` and ``policylib finetune --publish`` call, with the file they
    read and parsed once (``path`` may be that :class:`~adapters_store.formats.ParsedObject`).

    :param signature: the adapter's detached signature document, sent along.
    :raises TooLarge: ``config`` asks for zenoh's low-latency unicast transport and the request
        exceeds :data:`~policylib.serve.zconfig.LOWLATENCY_MAX_PAYLOAD` (push without it: a
        ``serve --lowlatency`` server accepts a default-transport session).
    :raises ServiceError: the robot refused the adapter (code says why) or did not answer.
    :raises adapters_store.BadInputFile: the file is missing, not a regular file, too large or unreadable.
    """
    data, digest = adapter_payload(path)
    with PolicyClient(robot, config, timeout=timeout) as client:
        client.wait_ready(timeout=min(timeout, 10.0))
        ack = client._add(task, data, digest, timeout, signature)
    if ack.adapter != digest:
        raise BadReply(f"the robot acknowledged {ack.adapter}, but the file hashes to {digest}")
    return ack if reply else ack.adapter
