"""The trust policy: a set of Ed25519 public keys whose signatures make an adapter acceptable.

A :class:`TrustSet` is built from ``.pub`` files and directories of them
(:meth:`TrustSet.from_paths`). Several keys may be trusted at once, so a signing key can
rotate: add the new key, re-sign or keep serving the old adapters, then drop the old key.
An empty set means that no trust policy is configured (:attr:`TrustSet.enabled` is
``False``); the caller then accepts adapters without signatures.

:meth:`TrustSet.verify` checks a signature document against the adapter it is offered
with and raises :class:`~policylib.errors.UntrustedAdapterError` with the reason. The
signer's name is the trust set's, never the statement's word alone: a key is trusted under
its file's stem, and a statement whose ``signer`` differs from that name is refused. A
statement dated later than :data:`MAX_CLOCK_SKEW_S` past this machine's clock is refused too.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from policylib.errors import ConfigError, UntrustedAdapterError
from policylib.trust.keys import PUBLIC_SUFFIX, key_id, load_public_key
from policylib.trust.statement import SignedStatement, describe_signature, parse_signature

logger = logging.getLogger(__name__)

#: How far in the future (seconds, by this machine's clock) a statement's signing time may be.
MAX_CLOCK_SKEW_S = 300


class TrustSet:
    """Trusted Ed25519 public keys, by key id.

    :param keys: signer name -> public key, or ``(name, public_key)`` pairs (the name is the
        key file's stem); a key given twice is kept once, under its first name.
    """

    def __init__(
        self, keys: Mapping[str, Ed25519PublicKey] | Iterable[tuple[str, Ed25519PublicKey]] | None = None
    ) -> None:
        self._keys: dict[str, tuple[str, Ed25519PublicKey]] = {}
        pairs = keys.items() if isinstance(keys, Mapping) else (keys or ())
        for name, public_key in pairs:
            self._keys.setdefault(key_id(public_key), (name, public_key))

    @classmethod
    def from_paths(cls, paths: Iterable[str | Path]) -> TrustSet:
        """Load the public keys named by ``paths``: ``.pub`` files, or directories of them.

        A directory contributes every ``*.pub`` file directly inside it.

        :param paths: files and directories; an empty iterable gives an empty (disabled) set.
        :raises ConfigError: a path that does not exist, a directory holding no ``*.pub``
            file, or a file that is not an Ed25519 public key.
        :return: the trust set.
        """
        keys: list[tuple[str, Ed25519PublicKey]] = []
        for raw in paths:
            path = Path(raw)
            if path.is_dir():
                files = sorted(path.glob(f"*{PUBLIC_SUFFIX}"))
                if not files:
                    raise ConfigError(f"trust directory {path} holds no *{PUBLIC_SUFFIX} public key")
            elif path.exists():
                files = [path]
            else:
                raise ConfigError(f"trust key {path} does not exist")
            keys.extend((file.stem, load_public_key(file)) for file in files)
        trust = cls(keys)
        if trust.enabled:
            logger.info("trusting %d signing key(s): %s", len(trust), ", ".join(trust.describe()))
        return trust

    @property
    def enabled(self) -> bool:
        """Whether a trust policy is configured (at least one trusted key)."""
        return bool(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def __contains__(self, kid: object) -> bool:
        return kid in self._keys

    def name_of(self, kid: str) -> str | None:
        """The name a trusted key was loaded under, or ``None`` if ``kid`` is not trusted."""
        entry = self._keys.get(kid)
        return entry[0] if entry else None

    def describe(self) -> list[str]:
        """``"<name> (<key id>)"`` for every trusted key, sorted by name."""
        return sorted(f"{name} ({kid})" for kid, (name, _) in self._keys.items())

    def verify(
        self, signature: bytes | None, *, adapter_digest: str, task: str | None, base_digest: str
    ) -> SignedStatement:
        """Check that ``signature`` is a valid signature by a trusted key over this adapter.

        :param signature: the detached signature document, or ``None`` if the adapter has none.
        :param adapter_digest: the digest of the adapter offered.
        :param task: the task it is offered for; ``None``: the task the statement names
            (the caller then serves the adapter as that task, and no other).
        :param base_digest: the digest of the base policy it is served on.
        :raises UntrustedAdapterError: no signature, a malformed document, a key that is not
            trusted, a signature that does not verify, a declared signer other than the key's
            trusted name, a signing time in the future beyond :data:`MAX_CLOCK_SKEW_S`, or a
            statement about another adapter, task or base.
        :return: the verified statement.
        """
        if not signature:
            raise UntrustedAdapterError(f"adapter {adapter_digest} for task {task!r} has no signature")
        signed = parse_signature(signature)
        st = signed.statement
        entry = self._keys.get(st.key_id)
        if entry is None:
            trusted = ", ".join(self.describe()) or "none"
            raise UntrustedAdapterError(
                f"adapter {adapter_digest} is signed by {st.signer!r} with key {st.key_id}, "
                f"which is not trusted (trusted: {trusted})"
            )
        if not signed.verifies_with(entry[1]):
            raise UntrustedAdapterError(
                f"the signature of adapter {adapter_digest} does not verify against key {st.key_id} ({entry[0]})"
            )
        if st.adapter != adapter_digest:
            raise UntrustedAdapterError(f"the signature covers adapter {st.adapter}, not {adapter_digest}")
        if st.base != base_digest:
            raise UntrustedAdapterError(
                f"the signature of adapter {adapter_digest} covers base {st.base}, not {base_digest}"
            )
        if st.signer != entry[0]:
            raise UntrustedAdapterError(
                f"the signature of adapter {adapter_digest} declares signer {st.signer!r}, but its key "
                f"{st.key_id} is trusted as {entry[0]!r}: a statement must name its key's signer"
            )
        now = time.time()
        if st.signed_at.timestamp() > now + MAX_CLOCK_SKEW_S:
            raise UntrustedAdapterError(
                f"the signature of adapter {adapter_digest} is dated {st.time}, in the future: more than the "
                f"allowed clock skew of {MAX_CLOCK_SKEW_S} s past this machine's clock "
                f"({time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime(now))})"
            )
        if task is not None and st.task != task:
            raise UntrustedAdapterError(
                f"the signature of adapter {adapter_digest} covers task {st.task!r}, not {task!r}"
            )
        return signed


def stored_signatures(
    documents: Iterable[bytes], digest: str, trust: TrustSet | None = None, base: str | None = None
) -> list[dict[str, Any]]:
    """What an adapter's stored signatures say, for listings. Without ``trust`` each is what its
    statement declares (``verified`` is ``None``); with a trust set each is verified for the
    adapter and ``base``: ``verified`` is the trusted key's name (the trust set's, not the
    statement's), or ``refused`` says why.

    :param documents: the signature documents stored with the adapter.
    :param digest: the adapter's digest.
    :return: one dict per document (:func:`~policylib.trust.statement.describe_signature`, plus
        ``verified`` and ``refused``).
    """
    out = []
    for doc in documents:
        sig: dict[str, Any] = {**describe_signature(doc), "verified": None}
        if trust is not None and "error" not in sig:
            try:
                signed = trust.verify(doc, adapter_digest=digest, task=None, base_digest=base or "")
                sig["verified"] = trust.name_of(signed.statement.key_id)
            except UntrustedAdapterError as e:
                sig["refused"] = str(e)
        out.append(sig)
    return out
