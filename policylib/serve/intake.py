"""What a pushed adapter must pass before the store sees it (``adapters/add``).

:func:`check_adapter` checks, in order: the bytes hash to the digest announced with them;
they are a safetensors adapter file of policylib; it was trained on the base this robot
serves; its tensors and metadata validate against that base. The bytes are hashed, parsed
and value-checked once: the validated :class:`~adapters_store.formats.ParsedObject` it returns
is what the trust policy (:meth:`policylib.serve.trustcheck.AdapterTrust.accept_push`), the
store and the adapter cache take next.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from adapters_store import digest_of, formats
from policylib.errors import AdapterError, DigestMismatch, IncompatibleAdapterError

__all__ = ["check_adapter"]


def check_adapter(
    data: bytes, digest: str | None, base_digest: str, base_meta: Mapping[str, Any]
) -> formats.ParsedObject:
    """Check a pushed adapter against the announced digest and the served base.

    :param data: the adapter file's bytes.
    :param digest: the sha256 digest announced with it (checked when given).
    :param base_digest: the digest of the base the robot serves.
    :param base_meta: that base's metadata.
    :raises DigestMismatch: the bytes do not hash to ``digest``.
    :raises AdapterError: not an adapter file.
    :raises IncompatibleAdapterError: trained on another base.
    :raises adapters_store.StoreError: invalid tensors or metadata.
    :return: the validated adapter (its ``digest`` is that of ``data``).
    """
    got = digest_of(data)
    if digest is not None and digest != got:
        raise DigestMismatch(f"adapter hashes to {got}, not the announced {digest} (corrupted in transit?)")
    source = f"pushed adapter {got[:19]}"
    parsed = formats.parse_object(data, source=source, digest=got)
    if parsed.kind != formats.KIND_ADAPTER:
        raise AdapterError(f"{source} is a {parsed.kind!r} file, not an adapter")
    bd = parsed.meta.get("base_digest")
    if bd != base_digest:
        raise IncompatibleAdapterError(f"adapter was trained on base {bd}, this robot serves base {base_digest}")
    return formats.validate_adapter(parsed, base_meta)
