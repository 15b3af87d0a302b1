"""The registry: a store served read-only over Zenoh, and its one write, ``publish``.

``policylib registry serve --store DIR`` declares the queryables of
:mod:`policylib.serve.protocol.registry` on one session: each task's ref (digest, size and
its latest history), objects by digest in chunks of at most
:data:`~policylib.serve.protocol.registry.MAX_CHUNK` bytes, and an adapter's signature
documents. ``publish`` (``policylib publish``) adds an adapter and its signature; the store
validates the adapter against its base (``Store.add_adapter``) before the ref moves, so a
publish lands whole or not at all. In a deployment of ``policylib secure init``, only the
trainer role may query ``publish`` and robots may only read.

Two registries serving the same store are replicas: the digest makes their answers
interchangeable, and a robot takes whichever answers (:mod:`policylib.serve.fetch`).

Every read is verified (``Store.get`` checks the object's sha256), so a corrupted store file
is an error reply, never bytes that lie.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from adapters_store import digest_of, formats
from policylib.errors import BadRequest, RegistryUnreachable
from policylib.serve import protocol, zconfig
from policylib.serve.protocol import registry as rp

logger = logging.getLogger(__name__)

__all__ = ["RegistryServer", "publish_adapter"]


class RegistryServer:
    """Serves one store under ``policylib/registry/...``.

    :param store: an :class:`adapters_store.Store` or a store directory.
    :param config: the zenoh config (default :func:`policylib.serve.zconfig.server_config`).
    :param writable: declare ``publish`` (``False``: a mirror that only reads).
    """

    def __init__(self, store: Any, config: zenoh.Config | None = None, *, writable: bool = True) -> None:
        from adapters_store import Store

        self.store = store if isinstance(store, Store) else Store(store)
        self.config = config if config is not None else zconfig.server_config()
        self.writable = writable
        self._session: zenoh.Session | None = None
        self._queryables: list[Any] = []
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self.served = {e: 0 for e in rp.REGISTRY_ENDPOINTS}
        self.errors = {e: 0 for e in rp.REGISTRY_ENDPOINTS}

    # -- the endpoints --------------------------------------------------------------------
    def ref(self, req: rp.RefRequest) -> rp.RefReply:
        """The task's ref: its digest, its size and its latest history."""
        digest = self.store.resolve(req.task) if not req.task.startswith("sha256:") else None
        if digest is None:
            raise BadRequest("a registry ref names a task, not a digest")
        history = [
            rp.HistoryEntry(time=float(e.get("time", 0.0)), action=str(e.get("action", "")), digest=e.get("digest"))
            for e in self.store.history(req.task)[-rp.MAX_HISTORY :]
        ]
        size = self.store.path(str(digest), verify=False).stat().st_size
        return rp.RefReply(task=req.task, digest=str(digest), size=size, history=history)

    def chunk(self, req: rp.ChunkRequest) -> rp.ChunkReply:
        """``length`` bytes of an object from ``offset`` (the whole object is verified on each read)."""
        data = self.store.get(req.digest)
        if len(data) > rp.MAX_OBJECT:
            raise protocol.TooLarge(f"object {req.digest} is {len(data)} bytes, above {rp.MAX_OBJECT}")
        if req.offset >= len(data):
            raise BadRequest(f"offset {req.offset} is beyond the {len(data)} bytes of {req.digest}")
        return rp.ChunkReply(
            digest=req.digest, size=len(data), offset=req.offset, data=data[req.offset : req.offset + req.length]
        )

    def signatures(self, req: rp.SignaturesRequest) -> rp.SignaturesReply:
        """The adapter's stored signature documents."""
        docs = [d for d in self.store.signatures(req.digest) if len(d) <= rp.MAX_SIGNATURE]
        return rp.SignaturesReply(digest=req.digest, signatures=docs[: rp.MAX_SIGNATURES])

    def publish(self, req: rp.PublishRequest) -> rp.PublishReply:
        """Store an adapter (validated against the store's base) under its task, and its signature."""
        from policylib.trust import parse_signature

        got = str(digest_of(req.adapter))
        if got != req.digest:
            raise protocol.DigestMismatch(f"adapter hashes to {got}, not the announced {req.digest}")
        if req.signature is not None and parse_signature(req.signature).statement.adapter != got:
            raise protocol.BadRequest(f"the signature sent does not cover adapter {got}")
        source = f"published {got[:19]}"
        with self._lock:
            res = self.store.add_adapter(formats.parse_object(req.adapter, source=source, digest=got), req.task)
            if req.signature is not None:
                self.store.add_signature(res.adapter, req.signature)
        logger.info("published %s for task %s (%d bytes)", got, req.task, len(req.adapter))
        return rp.PublishReply(task=req.task, adapter=got, existed=bool(res.existed), previous=res.previous)

    # -- lifecycle ------------------------------------------------------------------------
    def _handler(self, endpoint: str, fn: Callable[[Any], Any]) -> Callable[[zenoh.Query], None]:
        """The queryable's callback of ``endpoint``: each query answered by ``fn``, then finalized."""
        key = zenoh.KeyExpr(rp.registry_key(endpoint))
        return lambda query: self._answer(query, key, endpoint, fn)

    def _answer(self, query: zenoh.Query, key: zenoh.KeyExpr, endpoint: str, fn: Callable[[Any], Any]) -> None:
        with query:  # finalized on return: the querier gets its final message now, not at its timeout
            try:
                payload = query.payload
                req = rp.decode_registry_request(endpoint, payload.to_bytes() if payload is not None else None)
                reply = rp.encode_message(fn(req))
                self.served[endpoint] += 1
                query.reply(key, reply)
            except Exception as e:
                self.errors[endpoint] += 1
                code, payload = protocol.error_payload(e)
                log = logger.error if code == protocol.ErrorCode.INTERNAL.value else logger.debug
                log("registry %s error reply %s: %s", endpoint, code, e)
                try:
                    query.reply_err(payload)
                except Exception as exc:
                    logger.debug("could not send an error reply on registry %s: %s", endpoint, exc)

    def start(self) -> RegistryServer:
        """Open the session and declare the queryables.

        :raises NetworkError: the session cannot open or declare.
        """
        handlers = {REF: self.ref, OBJECT: self.chunk, SIGNATURES: self.signatures, PUBLISH: self.publish}
        self._session = s = zconfig.open_session(self.config)
        try:
            for endpoint, fn in handlers.items():
                if endpoint == PUBLISH and not self.writable:
                    continue
                self._queryables.append(s.declare_queryable(rp.registry_key(endpoint), self._handler(endpoint, fn)))
        except zenoh.ZError as e:
            s.close()
            raise zconfig.session_error(e, self.config, "declare the registry keys") from None
        logger.info("registry serving store %s: %s", self.store.root, zconfig.describe_links(self.config))
        return self

    def stop(self) -> None:
        """Close the session."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        if self._session is not None:
            self._session.close()
        logger.info("registry stopped")

    def wait(self, timeout: float | None = None) -> bool:
        """Block until :meth:`stop` (or ``timeout`` seconds); True once stopped."""
        return self._stopped.wait(timeout)

    def __enter__(self) -> RegistryServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


REF, OBJECT, SIGNATURES, PUBLISH = rp.REF, rp.OBJECT, rp.SIGNATURES, rp.PUBLISH


def publish_adapter(
    adapter: bytes | formats.ParsedObject,
    task: str,
    config: zenoh.Config | None = None,
    *,
    signature: bytes | None = None,
    timeout: float = 60.0,
) -> rp.PublishReply:
    """Publish an adapter to the registry (``policylib publish``).

    :param adapter: the adapter file's bytes, or the file parsed (whose digest is known).
    :param task: the task to publish it under.
    :param config: the zenoh config (default :func:`policylib.serve.zconfig.client_config`).
    :param signature: its detached signature document.
    :param timeout: seconds to wait for the registry's acknowledgement.
    :raises TooLarge: above :data:`~policylib.serve.protocol.registry.MAX_OBJECT`.
    :raises ServiceError: the registry refused it.
    :raises RegistryUnreachable: no registry answered within ``timeout`` (a query that nothing
        serves is retried until then: a registry may be starting), or the registry stalled.
    """
    from policylib.serve.client import adapter_payload
    from policylib.serve.fetch import EMPTY_ANSWER_GRACE, RegistryClient

    data, digest = adapter_payload(adapter)
    if len(data) > rp.MAX_OBJECT:
        raise protocol.TooLarge(f"the adapter is {len(data)} bytes, above the registry's {rp.MAX_OBJECT}")
    req = rp.PublishRequest(task=task, adapter=data, digest=digest, signature=signature)
    payload = rp.encode_message(req)
    end = time.monotonic() + timeout
    with RegistryClient(config if config is not None else zconfig.client_config()) as client:
        while True:  # a registry that is starting, or a session still joining, answers a moment later
            t0 = time.monotonic()
            try:
                data = client.request(PUBLISH, payload, end - t0)
                break
            except RegistryUnreachable:
                if time.monotonic() - t0 > EMPTY_ANSWER_GRACE + 1.0 or time.monotonic() + 0.25 >= end:  # a stall
                    raise
                time.sleep(0.25)
    reply = rp.decode_registry_reply(PUBLISH, data)
    assert isinstance(reply, rp.PublishReply)
    if reply.adapter != req.digest:
        raise protocol.BadReply(f"the registry acknowledged {reply.adapter}, but the adapter hashes to {req.digest}")
    return reply
