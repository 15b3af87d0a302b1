"""``serve --registry``: a select of a task the robot lacks, or holds at an older adapter, fetches it.

:meth:`RegistrySelect.select` resolves a select by task name like this:

1. read the registry's ref of the task (:meth:`~policylib.serve.fetch.RegistryClient.ref`);
2. when the robot holds no adapter for the task, or holds one that the ref's history lists
   as an earlier version, fetch the ref's object (bounded chunks, one deadline:
   :meth:`~policylib.serve.fetch.RegistryClient.fetch`);
3. check it as ``adapters/add`` does (:func:`~policylib.serve.intake.check_adapter`: digest,
   safetensors adapter, the robot's base, tensors and metadata) and against the trust
   policy with the registry's signatures (:meth:`~policylib.serve.trustcheck.AdapterTrust.accept_push`);
4. store it (``Store.add_adapter``: whole or not at all) with the signature that passed;
5. select it (:meth:`~policylib.serve.runtime.Runtime.select`).

A robot never changes its active adapter on its own: a select fetches and swaps, and a
``prefetch`` (:mod:`policylib.serve.prefetch`) runs the same registry step (:meth:`RegistrySelect.resolve`)
and only loads the adapter into the cache. When no registry
answers, a task the robot holds serves from its store and the reply says ``"registry":
"unreachable"``; a task it does not hold fails with ``registry_unreachable``. A transfer that
lies or exceeds a bound fails with ``corrupt_adapter``. Either way nothing was stored and the
previous task keeps serving. A select by digest, or of a task whose local adapter the registry
does not list, serves the robot's own store.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from adapters_store.errors import UnknownTask
from policylib.errors import RegistryUnreachable, ServiceError, UntrustedAdapterError
from policylib.serve import protocol
from policylib.serve.fetch import DEFAULT_FETCH_DEADLINE, RegistryClient
from policylib.serve.intake import check_adapter

logger = logging.getLogger(__name__)

__all__ = ["CURRENT", "FETCHED", "LOCAL", "UNREACHABLE", "RegistrySelect", "RegistrySelectResult"]

#: What a select reply's ``registry`` field says.
FETCHED = "fetched"  # fetched from the registry now
CURRENT = "current"  # the robot already held the registry's adapter
LOCAL = "local"  # the registry does not know the task or the robot's adapter: the robot's own served
UNREACHABLE = "unreachable"  # no registry answered: served from the robot's store


@dataclass(frozen=True)
class RegistrySelectResult:
    """A select through the registry: the runtime's outcome and what the registry step did."""

    result: object  # a SelectResult
    registry: str
    fetched: bool


class RegistrySelect:
    """The registry step of one server's selects.

    :param session: the server's open zenoh session.
    :param deadline_s: the deadline of one fetch, in seconds.
    """

    def __init__(self, session, deadline_s: float = DEFAULT_FETCH_DEADLINE) -> None:
        self.client = RegistryClient(session=session)
        self.deadline_s = float(deadline_s)

    def select(self, service, task: str) -> RegistrySelectResult:
        """Select ``task`` on ``service``'s robot, fetching it first when the registry has a newer one.

        :raises RegistryUnreachable: the robot lacks the task and no registry answered, or the fetch stalled.
        :raises AdapterError, IncompatibleAdapterError, UntrustedAdapterError: the fetched
            adapter was refused (nothing stored).
        :raises UnknownTask: neither the robot nor the registry knows the task.
        """
        registry, fetched = self.resolve(service, task)
        return RegistrySelectResult(service.runtime.select(task), registry, fetched)

    def resolve(self, service, task: str) -> tuple[str, bool]:
        """The registry step of a select of ``task`` (or of a ``prefetch``): fetch, check and store the
        registry's adapter when the robot lacks the task or holds an older one; never selects.

        :raises: as :meth:`select` (nothing stored on any error).
        :return: what the select reply's ``registry`` says, and whether the adapter was fetched now.
        """
        store = service.runtime.fleet.store
        if task.lower().startswith("sha256:"):
            return LOCAL, False
        local = store.ref(task)
        try:
            ref = self.client.ref(task)
        except RegistryUnreachable as e:
            if local is None:
                raise RegistryUnreachable(
                    f"robot {service.robot} does not hold {task!r} and cannot fetch it: {e}"
                ) from None
            logger.warning("serving %s from the local store of robot %s: %s", task, service.robot, e)
            return UNREACHABLE, False
        except protocol.RemoteUnknownTask as e:
            if local is None:
                raise UnknownTask(f"unknown task {task!r}: not in this robot's store, nor the registry's") from e
            return LOCAL, False
        if local is not None and str(local) == ref.digest:
            return CURRENT, False
        older = {h.digest for h in ref.history if h.digest is not None}
        if local is not None and str(local) not in older:
            logger.info("robot %s holds %s at %s, which the registry does not list: served", service.robot, task, local)
            return LOCAL, False
        self._fetch_and_store(service, task, ref)
        return FETCHED, True

    def _fetch_and_store(self, service, task: str, ref) -> None:
        """Fetch, check and store the ref's adapter (nothing is stored unless every check passes)."""
        runtime, trust = service.runtime, service.options.trust
        data = self.client.fetch(ref.digest, ref.size, self.deadline_s)
        adapter = check_adapter(data, ref.digest, runtime.fleet.base_digest, runtime.fleet.base_meta)
        digest = str(adapter.digest)
        try:
            documents = self.client.signatures(digest)
        except (RegistryUnreachable, ServiceError) as e:
            logger.warning("no signatures of %s from the registry: %s", digest, e)
            documents = []
        keep = self._trusted(trust, task, adapter, documents)
        res = runtime.fleet.store.add_adapter(adapter, task, source=f"fetched {digest[:19]}")
        for document in keep:
            runtime.fleet.store.add_signature(adapter, document)
        logger.info("robot %s stored %s for %s from the registry (%d bytes)", service.robot, digest, task, len(data))
        service.publish("adapter_added", task=task, adapter=digest, previous=res.previous, size=len(data))

    @staticmethod
    def _trusted(trust, task: str, adapter, documents: list[bytes]) -> list[bytes]:
        """The signature documents to store: with a trust policy, the first valid one (else raise)."""
        if not trust.enabled:
            keep = []
            for document in documents:
                try:
                    if trust.accept_push(task, adapter, document) is not None:
                        keep.append(document)
                except UntrustedAdapterError as e:
                    logger.warning("dropping a registry signature of %s: %s", adapter.digest, e)
            return keep
        error: UntrustedAdapterError | None = None
        for document in documents or [None]:
            try:
                chosen = trust.accept_push(task, adapter, document)
                return [chosen] if chosen is not None else []
            except UntrustedAdapterError as e:
                error = e
        assert error is not None
        raise error
