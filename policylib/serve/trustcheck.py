"""The robot's trust policy applied to its store: which adapters may be selected or added.

:class:`AdapterTrust` holds the :class:`~policylib.trust.TrustSet` of ``policylib serve
--trust`` and the store. With at least one trusted key (a trust policy is on):

- a ``select`` makes an adapter active only if one of its signatures (stored in the store,
  linked to the adapter's digest) is a valid signature by a trusted key over that adapter,
  the task selected and the base served (:meth:`AdapterTrust.verify`); selecting by digest
  makes the adapter active as a task a trusted statement names for it and that base (the
  task its ref names if a statement covers that one, else the statement's), never as a task
  no trusted statement names, so no ref can launder a signature onto another task;
- an ``adapters/add`` is accepted only with such a signature, sent along or already stored
  (:meth:`AdapterTrust.accept_push`);
- otherwise :class:`~policylib.errors.UntrustedAdapterError` (wire code ``untrusted_adapter``)
  says why, and the previous task keeps serving.

The check runs when an adapter is selected, so removing a key from the trust set (and
restarting) makes the adapters it signed unselectable. Without a trusted key nothing is
checked; a signature sent with a push is still stored if it is about the pushed adapter.
"""

from __future__ import annotations

import logging
import threading

from adapters_store.formats import ParsedObject
from policylib.errors import UntrustedAdapterError
from policylib.trust import SignedStatement, TrustSet, parse_signature

logger = logging.getLogger(__name__)

__all__ = ["AdapterTrust"]


def _is_digest(name: str) -> bool:
    return name.lower().startswith("sha256:")


class AdapterTrust:
    """The trust policy of one server.

    :param trust: the trusted keys; ``None`` or an empty set: no trust policy.
    :param store: the server's :class:`adapters_store.Store` (it keeps the signatures).
    """

    def __init__(self, trust: TrustSet | None, store) -> None:
        self.trust = trust if trust is not None else TrustSet()
        self.store = store
        self._signers: dict[tuple[str, str], str] = {}
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        """Whether a trust policy is on (at least one trusted key)."""
        return self.trust.enabled

    def describe(self) -> str:
        """The trusted keys, ``"name (key id), ..."``, or ``"none"``."""
        return ", ".join(self.trust.describe()) or "none"

    def signer_of(self, task: str, digest: str) -> str | None:
        """The signer (its trusted key's name) whose signature let ``digest`` serve ``task`` (``None`` if not verified)."""
        with self._lock:
            return self._signers.get((task, digest))

    def _stored(self, digest: str) -> tuple[list[bytes], list[str]]:
        from adapters_store.errors import StoreError

        try:
            return list(self.store.signatures(digest)), []
        except StoreError as e:
            return [], [f"its stored signatures cannot be read: {e}"]

    def _first_valid(
        self,
        task: str,
        digest: str,
        base_digest: str,
        candidates: list[bytes],
        reasons: list[str],
        prefer: str | None = None,
    ) -> tuple[SignedStatement, bytes]:
        """The first candidate that verifies for ``task`` (for a digest: for any task, ``prefer``'s first)."""
        valid: list[tuple[SignedStatement, bytes]] = []
        for document in candidates:
            try:
                for_task = None if _is_digest(task) else task  # a digest: the task the statement names
                signed = self.trust.verify(document, adapter_digest=digest, task=for_task, base_digest=base_digest)
            except UntrustedAdapterError as e:
                reasons.append(str(e))
                continue
            valid.append((signed, document))
            if for_task is not None or signed.statement.task == prefer:
                break
        if valid:
            signed, document = next((v for v in valid if v[0].statement.task == prefer), valid[0])
            with self._lock:
                self._signers[(signed.statement.task, digest)] = self.trust.name_of(signed.statement.key_id) or ""
            return signed, document
        if not candidates and not reasons:
            reasons.append(f"adapter {digest} for task {task!r} has no signature")
        why = "; ".join(dict.fromkeys(reasons))
        raise UntrustedAdapterError(
            f"{why}. This robot serves only adapters signed by a trusted key ({self.describe()}): "
            "sign it with `policylib sign ADAPTER --key KEY` and store or push the signature with it"
        )

    def verify(self, task: str, digest: str, base_digest: str, prefer: str | None = None) -> SignedStatement | None:
        """Check that a stored signature lets ``digest`` serve ``task`` on ``base_digest``.

        What :class:`~policylib.serve.runtime.Runtime` calls before a select builds a policy
        (at a select, at start and at a restore after a restart).

        :param task: the task selected (or the adapter digest, when selected by digest).
        :param digest: the adapter the task resolves to.
        :param base_digest: the base the robot serves.
        :param prefer: for a select by digest, the task to serve it as if a trusted statement
            names it (the task whose ref points at the adapter).
        :raises UntrustedAdapterError: a trust policy is on and no stored signature is valid.
        :return: the verified statement, whose task is the one to serve (for a select by digest,
            ``prefer`` or another task a trusted statement names), or ``None`` without a trust policy.
        """
        if not self.enabled:
            return None
        candidates, reasons = self._stored(digest)
        return self._first_valid(task, digest, base_digest, candidates, reasons, prefer)[0]

    def accept_push(self, task: str, adapter: ParsedObject, signature: bytes | None) -> bytes | None:
        """Check a pushed adapter and the signature sent with it; return the signature to store.

        :param task: the task the adapter is pushed for.
        :param adapter: the pushed adapter, validated against the base the robot serves
            (:func:`policylib.serve.intake.check_adapter`): its digest and base digest are checked.
        :param signature: the signature document sent along, if any.
        :raises UntrustedAdapterError: a trust policy is on and neither the signature sent nor
            a stored one is valid; or, without one, a signature that is malformed or about
            another adapter.
        :return: the signature document to store with the adapter (``None``: nothing new).
        """
        digest, base_digest = str(adapter.digest), adapter.meta["base_digest"]
        if not self.enabled:
            if signature is None:
                return None
            covered = parse_signature(signature).statement.adapter
            if covered != digest:
                raise UntrustedAdapterError(f"the signature sent covers adapter {covered}, not {digest}")
            return signature
        offered = [signature] if signature else []
        stored, reasons = self._stored(digest)
        signed, document = self._first_valid(task, digest, base_digest, offered + stored, reasons)
        kid = signed.statement.key_id
        logger.info("adapter %s for task %s is signed by %s (%s)", digest, task, self.trust.name_of(kid), kid)
        return document if signature is not None and document is signature else None
