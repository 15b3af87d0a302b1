"""The registry's part of the wire contract: a store served read-only over Zenoh.

Key expressions (one registry or several replicas of one store declare the same keys)::

    policylib/registry/ref         queryable  {"task"} -> {"task", "digest", "size", "history"}
    policylib/registry/object      queryable  {"digest", "offset", "length"} -> {"digest", "size", "offset", "data"}
    policylib/registry/signatures  queryable  {"digest"} -> {"digest", "signatures": [<bin>, ...]}
    policylib/registry/publish     queryable  {"task", "adapter", "digest", "signature"?} -> {"task", "adapter", "existed", "previous"}

``publish`` is the registry's only write. An object travels in chunks of at most
:data:`MAX_CHUNK` bytes, asked for one by one, and never more than :data:`MAX_OBJECT`
bytes in all: a robot refuses a ref that announces a larger object before it asks for a byte.
Errors are the robot keys' error replies (:func:`~policylib.serve.protocol.codec.encode_error`).
"""

from __future__ import annotations

from pydantic import Field, ValidationError

from policylib.errors import BadReply, BadRequest, TooLarge
from policylib.serve.protocol.codec import _unpack_limits, _validate, pack, unpack_map
from policylib.serve.protocol.keys import KEY_PREFIX, KiB, MiB
from policylib.serve.protocol.messages import ADAPTER_FIELD, AddReply, Message, _Digest, _TaskName

#: The robot id chunk the registry's keys use (no robot may be called this).
REGISTRY = "registry"
#: The registry's endpoints.
REF, OBJECT, SIGNATURES, PUBLISH = "ref", "object", "signatures", "publish"
REGISTRY_ENDPOINTS = (REF, OBJECT, SIGNATURES, PUBLISH)
#: The read-only endpoints (what a robot may query).
REGISTRY_READS = (REF, OBJECT, SIGNATURES)
#: Largest chunk of an object one reply carries.
MAX_CHUNK = 256 * KiB
#: Largest object a registry serves or a robot fetches (the ``adapters/add`` bound).
MAX_OBJECT = 16 * MiB
#: Most history entries a ref reply carries (the latest ones).
MAX_HISTORY = 64
#: Most signatures a signatures reply carries, and the largest one.
MAX_SIGNATURES = 16
MAX_SIGNATURE = 4 * KiB
#: Largest request payload per endpoint.
REGISTRY_MAX_PAYLOAD: dict[str, int] = {
    REF: 4 * KiB,
    OBJECT: 4 * KiB,
    SIGNATURES: 4 * KiB,
    PUBLISH: MAX_OBJECT + 64 * KiB,
}
_REQUEST_LIMITS = {
    REF: _unpack_limits(1 * KiB, 16, 16),
    OBJECT: _unpack_limits(1 * KiB, 16, 16),
    SIGNATURES: _unpack_limits(1 * KiB, 16, 16),
    PUBLISH: _unpack_limits(MAX_OBJECT, 16, 16),
}
_REPLY_LIMITS = {
    REF: _unpack_limits(1 * KiB, MAX_HISTORY, 64),
    OBJECT: _unpack_limits(MAX_CHUNK, 16, 16),
    SIGNATURES: _unpack_limits(MAX_SIGNATURE, MAX_SIGNATURES, 16),
    PUBLISH: _unpack_limits(1 * KiB, 16, 16),
}


def registry_key(endpoint: str) -> str:
    """``policylib/registry/<endpoint>``.

    :raises ValueError: an unknown endpoint.
    """
    if endpoint not in REGISTRY_ENDPOINTS:
        raise ValueError(f"unknown registry endpoint {endpoint!r}; expected one of {', '.join(REGISTRY_ENDPOINTS)}")
    return f"{KEY_PREFIX}/{REGISTRY}/{endpoint}"


class RefRequest(Message):
    """``ref`` request: the task whose ref to read."""

    task: _TaskName


class HistoryEntry(Message):
    """One change of a ref: ``time`` (UNIX s), ``action`` (``set``, ``rollback``, ``remove``), the new ``digest``."""

    time: float
    action: str
    digest: _Digest | None = None


class RefReply(Message):
    """``ref`` reply: the task's adapter, its size in bytes, and the latest changes (oldest first)."""

    task: str
    digest: _Digest
    size: int = Field(ge=1)
    history: list[HistoryEntry] = []


class ChunkRequest(Message):
    """``object`` request: ``length`` bytes of an object from ``offset``."""

    digest: _Digest
    offset: int = Field(ge=0)
    length: int = Field(ge=1, le=MAX_CHUNK)


class ChunkReply(Message):
    """``object`` reply: the object's total ``size`` and the bytes from ``offset``."""

    digest: _Digest
    size: int = Field(ge=1)
    offset: int = Field(ge=0)
    data: bytes


class SignaturesRequest(Message):
    """``signatures`` request: the adapter whose signature documents to read."""

    digest: _Digest


class SignaturesReply(Message):
    """``signatures`` reply: the adapter's stored signature documents."""

    digest: _Digest
    signatures: list[bytes] = []


class PublishRequest(Message):
    """``publish`` request: an adapter file for ``task`` and, optionally, its signature document
    (``bundle``, the older name of ``adapter``, is read for one release)."""

    task: _TaskName
    adapter: bytes = Field(min_length=1, validation_alias=ADAPTER_FIELD)
    digest: _Digest
    signature: bytes | None = Field(None, min_length=1)


class PublishReply(AddReply):
    """``publish`` reply: the stored adapter, whether it was stored already, the ref's previous digest."""


_REQUESTS: dict[str, type[Message]] = {
    REF: RefRequest,
    OBJECT: ChunkRequest,
    SIGNATURES: SignaturesRequest,
    PUBLISH: PublishRequest,
}
_REPLIES: dict[str, type[Message]] = {
    REF: RefReply,
    OBJECT: ChunkReply,
    SIGNATURES: SignaturesReply,
    PUBLISH: PublishReply,
}


def decode_registry_request(endpoint: str, data: bytes | None) -> Message:
    """Size-check, unpack (bounded) and validate a registry request.

    :raises TooLarge: above :data:`REGISTRY_MAX_PAYLOAD`.
    :raises BadRequest: not a well-formed request of the endpoint.
    """
    if data is None:
        raise BadRequest(f"registry {endpoint} needs a payload")
    if len(data) > REGISTRY_MAX_PAYLOAD[endpoint]:
        raise TooLarge(f"registry {endpoint} payload is {len(data)} bytes, above {REGISTRY_MAX_PAYLOAD[endpoint]}")
    what = f"registry {endpoint} request"
    return _validate(_REQUESTS[endpoint], unpack_map(data, _REQUEST_LIMITS[endpoint], what), what)


def decode_registry_reply(endpoint: str, data: bytes) -> Message:
    """Unpack (bounded) and validate a registry reply.

    :raises BadReply: anything else than a well-formed reply of the endpoint.
    """
    try:
        obj = unpack_map(data, _REPLY_LIMITS[endpoint], f"registry {endpoint} reply")
        return _REPLIES[endpoint].model_validate(obj)
    except (BadRequest, ValidationError) as e:
        raise BadReply(f"malformed registry {endpoint} reply: {e}") from None


def encode_message(message: Message) -> bytes:
    """A registry message as msgpack."""
    return pack(message.model_dump(exclude_none=True))
