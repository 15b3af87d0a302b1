"""The signed statement about an adapter and its detached signature document.

A signer vouches for one adapter by signing this statement (all fields required, no others)::

    {"v": 1,
     "adapter": "sha256:<64 hex>",     the adapter object's digest
     "task": "drawer-open-v3",         the task name the adapter is published under
     "base": "sha256:<64 hex>",        the digest of the base policy it belongs to
     "signer": "alice",                the signer's name (its key files' stem)
     "key_id": "ed25519:<16 hex>",     the signing key (see policylib.trust.keys.key_id)
     "time": "2025-01-31T12:00:00Z"}   when it was signed, RFC 3339 in UTC, whole seconds

The bytes signed (Ed25519) are the statement's canonical JSON: keys sorted, no whitespace,
UTF-8 (:func:`canonical_json`). The detached signature document is the canonical JSON of
``{"statement": {...}, "signature": "<base64 of the 64-byte signature>"}``.

:func:`parse_signature` reads a document strictly (size limit, exact keys, types, digest
and name formats) and raises :class:`~policylib.errors.UntrustedAdapterError` on anything
else; it does not check the signature itself, which is the job of
:meth:`policylib.trust.trustset.TrustSet.verify`.
"""

from __future__ import annotations

import base64
import binascii
import json
import re
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from policylib.errors import ConfigError, UntrustedAdapterError
from policylib.trust.keys import KEY_ID_PATTERN, SIGNER_PATTERN, key_id, validate_signer

#: Version of the statement format (the ``v`` field).
STATEMENT_VERSION = 1
#: Largest signature document accepted (a real one is about 400 bytes).
MAX_SIGNATURE_BYTES = 4096
#: Object digests, the store's ``sha256:<64 lowercase hex>`` form.
DIGEST_PATTERN = re.compile(r"^sha256:[0-9a-f]{64}$")
#: Task names, the store's task-name form.
TASK_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
#: Signing times: RFC 3339 in UTC with whole seconds.
TIME_PATTERN = re.compile(r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}Z$")
TIME_FORMAT = "%Y-%m-%dT%H:%M:%SZ"
#: Length of an Ed25519 signature.
SIGNATURE_SIZE = 64

STATEMENT_FIELDS = ("v", "adapter", "task", "base", "signer", "key_id", "time")
DOCUMENT_FIELDS = ("statement", "signature")


def canonical_json(value: Any) -> bytes:
    """Canonical JSON bytes: keys sorted, no whitespace, UTF-8, no NaN.

    :param value: a JSON-serializable value.
    :return: its canonical encoding.
    """
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode()


def format_time(when: datetime) -> str:
    """``when`` as RFC 3339 in UTC with whole seconds (``2025-01-31T12:00:00Z``).

    :param when: a timezone-aware datetime.
    :raises ConfigError: a naive datetime (its zone is unknown).
    :return: the formatted time.
    """
    if when.tzinfo is None or when.utcoffset() is None:
        raise ConfigError(f"signing time {when!r} has no timezone; pass an aware datetime (e.g. UTC)")
    return when.astimezone(timezone.utc).strftime(TIME_FORMAT)


@dataclass(frozen=True)
class Statement:
    """What a signer vouches for (see the module docstring for the fields)."""

    adapter: str
    task: str
    base: str
    signer: str
    key_id: str
    time: str
    v: int = STATEMENT_VERSION

    def to_dict(self) -> dict[str, Any]:
        """The statement as a JSON object."""
        return asdict(self)

    def canonical(self) -> bytes:
        """The bytes that are signed: the statement's canonical JSON."""
        return canonical_json(self.to_dict())

    @property
    def signed_at(self) -> datetime:
        """The signing time as an aware UTC datetime."""
        return datetime.strptime(self.time, TIME_FORMAT).replace(tzinfo=timezone.utc)


@dataclass(frozen=True)
class SignedStatement:
    """A statement and its Ed25519 signature (a parsed signature document).

    :ivar statement: the statement.
    :ivar signature: the 64 signature bytes over ``statement.canonical()``.
    """

    statement: Statement
    signature: bytes

    def to_bytes(self) -> bytes:
        """The detached signature document (canonical JSON)."""
        return canonical_json(
            {"statement": self.statement.to_dict(), "signature": base64.b64encode(self.signature).decode("ascii")}
        )

    def verifies_with(self, public_key: Ed25519PublicKey) -> bool:
        """Whether the signature is valid for the statement under ``public_key``."""
        try:
            public_key.verify(self.signature, self.statement.canonical())
        except InvalidSignature:
            return False
        return True


def _check(pattern: re.Pattern[str], value: str, what: str) -> str:
    if not pattern.fullmatch(value):
        raise ConfigError(f"invalid {what} {value!r}: must match {pattern.pattern}")
    return value


def sign_adapter(
    private_key: Ed25519PrivateKey,
    signer: str,
    adapter_digest: str,
    task: str,
    base_digest: str,
    time: datetime | None = None,
) -> bytes:
    """Sign a statement about one adapter and return the detached signature document.

    :param private_key: the signer's Ed25519 private key.
    :param signer: the signer's name (the key files' stem).
    :param adapter_digest: the adapter object's digest, ``sha256:<64 hex>``.
    :param task: the task the adapter is published under.
    :param base_digest: the digest of the adapter's base policy.
    :param time: the signing time (aware datetime); the current UTC time if ``None``.
    :raises ConfigError: an invalid name, digest, task or time.
    :return: the signature document (JSON bytes, see :meth:`SignedStatement.to_bytes`).
    """
    statement = Statement(
        adapter=_check(DIGEST_PATTERN, adapter_digest, "adapter digest"),
        task=_check(TASK_PATTERN, task, "task name"),
        base=_check(DIGEST_PATTERN, base_digest, "base digest"),
        signer=validate_signer(signer),
        key_id=key_id(private_key),
        time=format_time(time if time is not None else datetime.now(timezone.utc)),
    )
    return SignedStatement(statement, private_key.sign(statement.canonical())).to_bytes()


def _reject_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, value in pairs:
        if k in out:
            raise UntrustedAdapterError(f"signature document repeats the key {k!r}")
        out[k] = value
    return out


def _reject_constant(name: str) -> Any:
    raise UntrustedAdapterError(f"signature document holds the non-JSON constant {name}")


def _exact_keys(obj: object, fields: tuple[str, ...], what: str) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise UntrustedAdapterError(f"{what} must be a JSON object, got {type(obj).__name__}")
    if set(obj) != set(fields):
        missing, extra = sorted(set(fields) - set(obj)), sorted(set(obj) - set(fields))
        raise UntrustedAdapterError(
            f"{what} must have exactly the keys {', '.join(fields)} (missing {missing}, unknown {extra})"
        )
    return obj


def _field(obj: dict[str, Any], name: str, pattern: re.Pattern[str]) -> str:
    value = obj[name]
    if not isinstance(value, str) or not pattern.fullmatch(value):
        raise UntrustedAdapterError(f"statement field {name!r} is invalid: {value!r} does not match {pattern.pattern}")
    return value


def _parse_statement(obj: object) -> Statement:
    st = _exact_keys(obj, STATEMENT_FIELDS, "statement")
    if type(st["v"]) is not int or st["v"] != STATEMENT_VERSION:
        raise UntrustedAdapterError(f"statement version {st['v']!r} is not supported (expected {STATEMENT_VERSION})")
    time = _field(st, "time", TIME_PATTERN)
    try:
        datetime.strptime(time, TIME_FORMAT)
    except ValueError as exc:
        raise UntrustedAdapterError(f"statement time {time!r} is not a valid date and time") from exc
    return Statement(
        adapter=_field(st, "adapter", DIGEST_PATTERN),
        task=_field(st, "task", TASK_PATTERN),
        base=_field(st, "base", DIGEST_PATTERN),
        signer=_field(st, "signer", SIGNER_PATTERN),
        key_id=_field(st, "key_id", KEY_ID_PATTERN),
        time=time,
    )


def parse_signature(data: bytes) -> SignedStatement:
    """Parse a detached signature document strictly (the signature itself is not checked).

    :param data: the document's bytes.
    :raises UntrustedAdapterError: empty, too large, not UTF-8 JSON, repeated or missing or
        unknown keys, wrong types, malformed digests/names/time, or a signature that is not
        64 bytes of base64.
    :return: the statement and its signature bytes.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise UntrustedAdapterError(f"signature document must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if not data:
        raise UntrustedAdapterError("signature document is empty")
    if len(data) > MAX_SIGNATURE_BYTES:
        raise UntrustedAdapterError(
            f"signature document is {len(data)} bytes, over the {MAX_SIGNATURE_BYTES}-byte limit"
        )
    try:
        obj = json.loads(data.decode("utf-8"), object_pairs_hook=_reject_duplicates, parse_constant=_reject_constant)
    except UnicodeDecodeError as exc:
        raise UntrustedAdapterError(f"signature document is not UTF-8: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise UntrustedAdapterError(f"signature document is not JSON: {exc}") from exc
    doc = _exact_keys(obj, DOCUMENT_FIELDS, "signature document")
    statement = _parse_statement(doc["statement"])
    sig_text = doc["signature"]
    if not isinstance(sig_text, str):
        raise UntrustedAdapterError(f"signature must be a base64 string, got {type(sig_text).__name__}")
    try:
        signature = base64.b64decode(sig_text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise UntrustedAdapterError(f"signature is not valid base64: {exc}") from exc
    if len(signature) != SIGNATURE_SIZE:
        raise UntrustedAdapterError(f"signature is {len(signature)} bytes, an Ed25519 signature is {SIGNATURE_SIZE}")
    return SignedStatement(statement, signature)


def check_covers(document: bytes, adapter_digest: str, base_digest: str, task: str) -> None:
    """Refuse a signature whose statement is not about this adapter, task and base.

    What storing or pushing an adapter with a signature checks first (the signature itself is
    verified by :meth:`policylib.trust.trustset.TrustSet.verify` where a trust policy is on).

    :param document: the signature document.
    :param adapter_digest: the adapter's digest.
    :param base_digest: its base's digest.
    :param task: the task the adapter is stored or published under.
    :raises UntrustedAdapterError: malformed, or a statement about another adapter, task or base.
    """
    st = parse_signature(document).statement
    for what, signed, actual in (("adapter", st.adapter, adapter_digest), ("base", st.base, base_digest)):
        if signed != actual:
            raise UntrustedAdapterError(f"the signature covers {what} {signed}, not {actual}")
    if st.task != task:
        raise UntrustedAdapterError(
            f"the signature covers task {st.task!r}, not {task!r}: sign it for this task with "
            f"`policylib sign ADAPTER --key KEY --task {task}`"
        )


def describe_signature(document: bytes) -> dict[str, str]:
    """What a stored signature says, for listings: its statement's fields, or the parse error.

    :param document: the signature document.
    :return: the statement (``signer``, ``key_id``, ``task``, ``base``, ``time``, ...) or ``{"error": ...}``.
    """
    try:
        return {k: str(v) for k, v in parse_signature(document).statement.to_dict().items()}
    except UntrustedAdapterError as e:
        return {"error": str(e)}
