"""The codec of the wire contract: messages to msgpack bytes and back, bounded and typed.

Every payload is one msgpack map. Unpacking is bounded per endpoint (``max_bin_len``,
``max_str_len``, ``max_array_len``, ``max_map_len``, no ext types, string map keys only)
and a request is size-checked (:data:`~policylib.serve.protocol.keys.MAX_PAYLOAD`)
*before* it is unpacked. Decoding never raises anything but a
:class:`~policylib.errors.ProtocolError` subclass.

Each act message has one encoder and one decoder, which the server and the client call
directly (no pydantic per request):

- request: :func:`encode_act` writes the canonical msgpack map; :func:`decode_act` reads
  the canonical ``{"obs": <n x f32 bin>}`` straight from its fixed layout and anything
  else through msgpack, with the same rules as :class:`~.messages.ActRequest`;
- reply: :class:`ActReplyEncoder` writes the canonical map with the constant parts packed
  once per adapter; :func:`decode_act_reply` reads it with the rules of :class:`~.messages.ActReply`.

:func:`encode` and :func:`decode_request` / :func:`decode_reply` use the same functions for
act messages, so there is one wire form of each message.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import msgpack
import numpy as np
from pydantic import ValidationError

from policylib.errors import BadObservation, BadReply, BadRequest, ProtocolError, RemoteInternal, ServiceError, TooLarge
from policylib.serve.protocol.errors import code_of, error_message, service_error
from policylib.serve.protocol.keys import (
    ACT,
    ADD,
    EVENTS,
    MAX_OBS_VALUES,
    MAX_PAYLOAD,
    MAX_PREFETCH_TASKS,
    MAX_STR,
    MAX_TASK_LEN,
    PREFETCH,
    SELECT,
    STATUS,
    KiB,
)
from policylib.serve.protocol.messages import (
    DIGEST_RE,
    F32LE,
    REPLIES,
    REQUESTS,
    SEQ_END,
    SEQ_MIN,
    Action,
    ActReply,
    ActRequest,
    ErrorReply,
    Event,
    Message,
    decode_obs,
    f32_bytes,
)
from policylib.spec import ACT_DIM, OBS_DIM

# --------------------------------------------------------------------------- msgpack, bounded


def _reject_ext(code: int, data: bytes) -> Any:  # belt and braces: max_ext_len=0 rejects them first
    raise BadRequest(f"msgpack ext types are not allowed (got type {code})")


def _unpack_limits(max_bin: int, max_array: int, max_map: int) -> dict[str, Any]:
    return dict(
        raw=False,
        strict_map_key=True,
        use_list=True,
        max_bin_len=max_bin,
        max_str_len=MAX_STR,
        max_array_len=max_array,
        max_map_len=max_map,
        max_ext_len=0,
        ext_hook=_reject_ext,
        timestamp=0,
    )


#: msgpack unpack options of each endpoint's requests (the size limit is checked separately, first).
UNPACK_LIMITS: dict[str, dict[str, Any]] = {
    ACT: _unpack_limits(MAX_PAYLOAD[ACT], MAX_OBS_VALUES, 16),
    SELECT: _unpack_limits(4 * KiB, 64, 16),
    STATUS: _unpack_limits(4 * KiB, 64, 16),
    ADD: _unpack_limits(MAX_PAYLOAD[ADD], 64, 16),
    PREFETCH: _unpack_limits(4 * KiB, MAX_PREFETCH_TASKS + 1, 16),
    EVENTS: _unpack_limits(4 * KiB, MAX_OBS_VALUES, 64),
}
#: msgpack unpack options of each endpoint's replies (read by clients; ``status`` lists many tasks).
REPLY_LIMITS: dict[str, dict[str, Any]] = {
    **UNPACK_LIMITS,  # select, prefetch and events: as their requests
    ACT: _unpack_limits(4 * KiB, 64, 16),
    STATUS: _unpack_limits(64 * KiB, 100_000, 100_000),  # tasks and adapters: one entry per task
    ADD: _unpack_limits(4 * KiB, 64, 16),
}


def check_size(endpoint: str, size: int) -> None:
    """Reject a payload above the endpoint's limit (call before unpacking).

    :param endpoint: the endpoint (a key of :data:`MAX_PAYLOAD`).
    :param size: the payload's length in bytes.
    :raises TooLarge: above the limit.
    """
    limit = MAX_PAYLOAD[endpoint]
    if size > limit:
        raise TooLarge(f"{endpoint} payload of {size} bytes exceeds the {limit} byte limit")


def unpack(data: bytes | bytearray | memoryview, endpoint: str, *, reply: bool = False) -> dict[str, Any]:
    """Size-check and unpack one msgpack map with the endpoint's limits.

    :param data: the payload.
    :param endpoint: whose limits apply.
    :param reply: a reply (:data:`REPLY_LIMITS`, no size check) instead of a request.
    :raises TooLarge: above :data:`MAX_PAYLOAD` (requests only).
    :raises BadRequest: anything that is not exactly one well-formed msgpack map.
    :return: the map.
    """
    if not reply:
        check_size(endpoint, len(data))
    return unpack_map(data, (REPLY_LIMITS if reply else UNPACK_LIMITS)[endpoint], f"{endpoint} payload")


def unpack_map(data: bytes | bytearray | memoryview, limits: dict[str, Any], what: str) -> dict[str, Any]:
    """Unpack one msgpack map with ``limits`` (:func:`_unpack_limits`); ``what`` names it in the errors.

    :raises BadRequest: anything that is not exactly one well-formed msgpack map.
    """
    try:
        obj = msgpack.unpackb(data, **limits)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises ValueError, TypeError, UnicodeDecodeError, StackError, ...
        if "max_ext_len" in str(e):
            raise BadRequest(f"msgpack ext types are not allowed in {what}s") from None
        detail = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        raise BadRequest(f"malformed msgpack in {what} ({detail})") from None
    if not isinstance(obj, dict):
        raise BadRequest(f"{what} must be a msgpack map, got {type(obj).__name__}")
    return obj


def pack(obj: dict[str, Any]) -> bytes:
    """msgpack-encode one map (bin for bytes, str for str, no ext types).

    :param obj: the map.
    :return: the payload.
    """
    return msgpack.packb(obj, use_bin_type=True)


# --------------------------------------------------------------------------- act request


@functools.lru_cache(maxsize=64)
def act_fast_prefix(obs_dim: int) -> bytes:
    """The bytes before the floats in the canonical ``{"obs": <obs_dim x f32 bin>}`` (what
    :func:`encode_act` writes without seq and task): fixmap(1), fixstr "obs", the bin header.

    :param obs_dim: the observation size of the base served.
    """
    return msgpack.packb({"obs": bytes(4 * obs_dim)}, use_bin_type=True)[: -4 * obs_dim]


#: :func:`act_fast_prefix` of Meta-World's 39 observations: fixmap(1), fixstr "obs", bin8 of 156 bytes.
ACT_FAST_PREFIX = act_fast_prefix(OBS_DIM)


def encode_act(obs: np.ndarray, seq: int | None = None, task: str | None = None) -> bytes:
    """Encode an ``act`` request (``obs`` as float32 ``bin``).

    :param obs: the observation.
    :param seq: echoed back in the reply.
    :param task: the task the caller executes (the server refuses if another is active).
    :return: the payload.
    """
    m: dict[str, Any] = {"obs": f32_bytes(obs)}
    if seq is not None:
        m["seq"] = seq
    if task is not None:
        m["task"] = task
    return pack(m)


def decode_act(
    data: bytes | bytearray | memoryview, obs_dim: int = OBS_DIM
) -> tuple[np.ndarray, int | None, str | None]:
    """Decode an ``act`` request into ``(obs, seq, task)`` (the rules of :class:`ActRequest`).

    The canonical request (exactly ``{"obs": <obs_dim x f32 bin>}``) is read straight from its
    fixed layout (a read-only view of ``data``); anything else goes through msgpack. Both
    give the same result. The observation's length is checked against the base by the runtime.

    :param data: the payload.
    :param obs_dim: the observation size of the base served (39: Meta-World's).
    :raises TooLarge, BadRequest, BadObservation: only protocol errors.
    :return: the observation, ``seq`` and ``task`` (``None`` when absent).
    """
    prefix = ACT_FAST_PREFIX if obs_dim == OBS_DIM else act_fast_prefix(obs_dim)
    if len(data) == len(prefix) + 4 * obs_dim and data[: len(prefix)] == prefix:
        return np.frombuffer(data, F32LE, obs_dim, len(prefix)), None, None
    m = unpack(data, ACT)
    if "obs" not in m:
        raise BadRequest("act: obs: Field required")
    obs = decode_obs(m["obs"])
    seq = m.get("seq")
    if seq is not None and (type(seq) is not int or not SEQ_MIN <= seq < SEQ_END):
        raise BadRequest(f"act: seq must be an integer, got {type(seq).__name__}")
    task = m.get("task")
    if task is not None and (type(task) is not str or not 0 < len(task) <= MAX_TASK_LEN):
        raise BadRequest(f"act: task must be a non-empty string of at most {MAX_TASK_LEN} characters")
    return obs, seq, task


# --------------------------------------------------------------------------- act reply

_ACTION_KEY = msgpack.packb("action")
#: fixmap(3) (action, task, adapter) and fixmap(4) (... seq), then "action" and the bin8 header of 4 float32.
_REPLY_HEAD = {n: bytes([0x80 | n]) + _ACTION_KEY + b"\xc4" + bytes([4 * ACT_DIM]) for n in (3, 4)}
_SEQ_KEY = msgpack.packb("seq")


class ActReplyEncoder:
    """The encoder of ``act`` replies computed by one ``(task, adapter)``.

    ``encoder(action, seq)`` returns the canonical msgpack encoding of ``{"action":
    <float32 bin>, "task": task, "adapter": adapter, "seq": seq}`` (``seq`` omitted when
    ``None``): the bytes ``msgpack.packb`` writes for that map. The constant parts are
    packed once, here; a float32 action of :data:`~policylib.spec.ACT_DIM` values (Meta-World's)
    is then joined in without packing, and an action of another size with its own bin header.

    :param task: the task that computes the actions.
    :param adapter: its adapter digest.
    """

    __slots__ = ("task", "adapter", "_tail")

    def __init__(self, task: str, adapter: str) -> None:
        self.task, self.adapter = task, adapter
        packb = msgpack.packb
        self._tail = packb("task") + packb(task) + packb("adapter") + packb(adapter)

    def __call__(self, action: np.ndarray, seq: int | None = None) -> bytes:
        """Encode one reply.

        :param action: the action (any float array; sent as float32).
        :param seq: the request's ``seq``.
        :return: the payload.
        """
        n = 3 if seq is None else 4
        if action.dtype == F32LE and action.shape == (ACT_DIM,):
            head, raw = _REPLY_HEAD[n], action.tobytes()
        else:  # another length or dtype: the bin header depends on the length
            head, raw = bytes([0x80 | n]) + _ACTION_KEY, msgpack.packb(f32_bytes(action))
        if seq is None:
            return b"".join((head, raw, self._tail))
        return b"".join((head, raw, self._tail, _SEQ_KEY, msgpack.packb(seq)))


def decode_act_reply(data: bytes | bytearray | memoryview, act_dim: int | None = ACT_DIM) -> Action:
    """Decode an ``act`` reply (the rules of :class:`ActReply`, without pydantic).

    :param data: the payload.
    :param act_dim: the number of float32 the action must have (default: Meta-World's 4;
        ``None``: any number, at least one).
    :raises BadReply: anything that is not a well-formed act reply.
    :return: the action (a writable float32 copy), task, adapter and ``seq``.
    """
    try:
        m = unpack(data, ACT, reply=True)
    except ProtocolError as e:
        raise BadReply(f"malformed act reply: {e}") from None
    action, task, adapter, seq = m.get("action"), m.get("task"), m.get("adapter"), m.get("seq")
    if type(action) is not bytes or (
        len(action) != 4 * act_dim if act_dim is not None else not action or len(action) % 4
    ):
        n = f"{act_dim} float32 ({4 * act_dim} bytes of bin)" if act_dim is not None else "float32 bin"
        raise BadReply(f"malformed act reply: action must be {n}")
    if type(task) is not str:
        raise BadReply("malformed act reply: task must be a string")
    if type(adapter) is not str or not DIGEST_RE.fullmatch(adapter):
        raise BadReply("malformed act reply: adapter must match sha256:<64 hex>")
    if seq is not None and type(seq) is not int:
        raise BadReply("malformed act reply: seq must be an integer")
    return Action(np.frombuffer(action, F32LE).copy(), task, adapter, seq)


# --------------------------------------------------------------------------- any message


def encode(message: Message) -> bytes:
    """Encode a message (``None`` optional fields omitted; act messages by their encoders).

    :param message: any model of :mod:`policylib.serve.protocol.messages`.
    :return: the payload.
    """
    if isinstance(message, ActRequest):
        return encode_act(message.obs, message.seq, message.task)
    if isinstance(message, ActReply):
        return ActReplyEncoder(message.task, message.adapter)(message.action, message.seq)
    return pack(message.model_dump(exclude_none=True))


def _validate(model: type[Message], obj: dict[str, Any], endpoint: str) -> Message:
    """``obj`` as a ``model`` (:class:`BadObservation` or :class:`BadRequest` naming ``endpoint``)."""
    try:
        return model.model_validate(obj)
    except ValidationError as e:
        obs_errors = [x for x in e.errors(include_url=False) if x["loc"][:1] == ("obs",) and x["type"] != "missing"]
        if obs_errors:
            raise BadObservation(f"{endpoint}: obs: {obs_errors[0]['msg'].removeprefix('Value error, ')}") from None
        raise BadRequest(f"{endpoint}: {error_message(e)}") from None


def decode_request(endpoint: str, data: bytes | bytearray | memoryview | None) -> Message:
    """Size-check, unpack and validate a request payload (``None`` means an empty map).

    :param endpoint: one of the queryable endpoints.
    :param data: the payload.
    :raises TooLarge, BadRequest, BadObservation: only protocol errors.
    :return: the endpoint's request model.
    """
    if endpoint == ACT:
        obs, seq, task = decode_act(pack({}) if data is None else data)
        return ActRequest.model_construct(obs=obs, seq=seq, task=task)
    obj = {} if data is None or (endpoint == STATUS and len(data) == 0) else unpack(data, endpoint)
    return _validate(REQUESTS[endpoint], obj, endpoint)


def decode_reply(endpoint: str, data: bytes | bytearray | memoryview) -> Message:
    """Unpack and validate a reply payload.

    :param endpoint: one of the queryable endpoints.
    :param data: the payload.
    :raises BadReply: a reply that does not follow the contract.
    :return: the endpoint's reply model.
    """
    if endpoint == ACT:
        r = decode_act_reply(data)
        return ActReply.model_construct(action=r.action, task=r.task, adapter=r.adapter, seq=r.seq)
    try:
        return _validate(REPLIES[endpoint], unpack(data, endpoint, reply=True), endpoint)
    except ProtocolError as e:
        raise BadReply(f"malformed {endpoint} reply: {e}") from None


# --------------------------------------------------------------------------- errors and events


def encode_error(code: str, message: str) -> bytes:
    """Encode an error reply payload.

    :param code: the wire error code.
    :param message: a one-line explanation.
    :return: the payload.
    """
    return pack({"error": code, "message": message})


def error_payload(exc: BaseException) -> tuple[str, bytes]:
    """The error reply for an exception raised while serving (the server's one call).

    :param exc: the exception.
    :return: its wire code and the reply payload.
    """
    code = code_of(exc)
    return code, encode_error(code, error_message(exc))


def decode_error(data: bytes | bytearray | memoryview) -> ServiceError:
    """Decode an error reply payload into the matching :class:`~policylib.errors.ServiceError` subclass.

    :param data: the payload.
    :return: the exception (never raises: an unreadable payload becomes ``RemoteInternal``).
    """
    try:
        e = ErrorReply.model_validate(unpack(data, ACT, reply=True))
    except (ProtocolError, ValidationError):
        return RemoteInternal(f"unreadable error reply ({len(data)} bytes)")
    return service_error(e.error, e.message)


def encode_event(event: str, **fields: Any) -> bytes:
    """Encode an ``events`` publication (``time`` added if missing, ``None`` fields omitted).

    :param event: the event kind.
    :param fields: its other fields.
    :return: the payload.
    """
    fields.setdefault("time", time.time())
    return pack({"event": event, **{k: v for k, v in fields.items() if v is not None}})


def decode_event(data: bytes | bytearray | memoryview) -> Event:
    """Decode an ``events`` publication.

    :param data: the payload.
    :raises TooLarge, BadRequest: only protocol errors.
    :return: the event.
    """
    obj = unpack(data, EVENTS)
    try:
        return Event.model_validate(obj)
    except ValidationError as e:
        raise BadRequest(f"events: {error_message(e)}") from None
