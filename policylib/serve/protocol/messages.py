"""The messages of the wire contract: one pydantic model per request, reply and event.

Models are strict (no coercion), frozen, and ignore unknown keys (forward compatible).
Float arrays travel as msgpack ``bin`` holding little-endian float32 values; an
observation may also be a msgpack array of numbers. :func:`decode_obs` and
:func:`f32_array` are those field rules, shared by the models and the codec's hand-written
act path (:mod:`policylib.serve.protocol.codec`), which turns these models into bytes and back.
"""

from __future__ import annotations

import math
import re
import time
from typing import Annotated, Any, Literal, NamedTuple

import numpy as np
from pydantic import AliasChoices, BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from policylib import __version__
from policylib.errors import BadObservation
from policylib.serve.protocol.keys import (
    ACT,
    ADD,
    MAX_OBS_VALUES,
    MAX_PREFETCH_TASKS,
    MAX_TASK_LEN,
    PREFETCH,
    PROTOCOL_VERSION,
    SELECT,
    STATUS,
)

#: The wire dtype of float arrays.
F32LE = np.dtype("<f4")
#: Adapter and base digests: ``sha256:<64 lowercase hex>``.
DIGEST_RE = re.compile(r"^sha256:[0-9a-f]{64}$")
#: The range of ``seq`` (signed or unsigned 64-bit).
SEQ_MIN, SEQ_END = -(2**63), 2**64

# --------------------------------------------------------------------------- field rules


def f32_bytes(values: Any) -> bytes:
    """A float array as little-endian float32 bytes (the wire form).

    :param values: anything ``numpy.ascontiguousarray`` takes.
    :return: the bytes.
    """
    return np.ascontiguousarray(values, dtype=F32LE).tobytes()


def f32_array(data: bytes, n: int | None = None, what: str = "array") -> np.ndarray:
    """Little-endian float32 bytes as a (writable) ``float32`` array.

    :param data: the bytes.
    :param n: the number of values required (``None``: any).
    :param what: the field's name, for the message.
    :raises BadObservation: length not a multiple of 4 (or not ``n`` values).
    :return: the array.
    """
    if len(data) % 4:
        raise BadObservation(f"{what} must be little-endian float32 bytes, got {len(data)} bytes (not a multiple of 4)")
    if n is not None and len(data) != 4 * n:
        raise BadObservation(
            f"{what} must have {n} float32 values ({4 * n} bytes), got {len(data) // 4} ({len(data)} bytes)"
        )
    return np.frombuffer(data, dtype=F32LE).astype(np.float32)


def _list_obs(value: list[Any]) -> np.ndarray:
    if len(value) > MAX_OBS_VALUES:
        raise BadObservation(f"obs has {len(value)} values, more than {MAX_OBS_VALUES}")
    for v in value:
        if type(v) is not float and type(v) is not int:
            raise BadObservation(f"obs values must be numbers, got {type(v).__name__}")
    with np.errstate(over="ignore"):
        try:
            return np.array(value, dtype=np.float32)
        except OverflowError:  # ints beyond float range: make them Inf (rejected as non-finite)
            return np.array(
                [float(v) if abs(v) < 2**127 else math.copysign(math.inf, v) for v in value], dtype=np.float32
            )


def decode_obs(value: Any) -> np.ndarray:
    """An ``obs`` field (float32 ``bin`` or array of numbers) as a float32 vector.

    A ``bin`` becomes a read-only view of the payload bytes (no copy). The exact length
    and finiteness are checked by the runtime against its base (``bad_obs`` either way);
    here: type, dtype and a bound on the length.

    :param value: the unpacked field.
    :raises BadObservation: not a float32 ``bin`` or an array of numbers, or longer than :data:`MAX_OBS_VALUES`.
    :return: the observation.
    """
    if type(value) is bytes:
        n = len(value)
        if n % 4:
            raise BadObservation(f"obs must be little-endian float32 bytes, got {n} bytes (not a multiple of 4)")
        if n > 4 * MAX_OBS_VALUES:
            raise BadObservation(f"obs has {n} bytes, more than {4 * MAX_OBS_VALUES}")
        return np.frombuffer(value, F32LE)  # a read-only view: no copy on the hot path
    if isinstance(value, list):
        return _list_obs(value)
    raise BadObservation(f"obs must be float32 bin or an array of numbers, got {type(value).__name__}")


def _action(value: Any) -> Any:
    return f32_array(value, None, "action") if isinstance(value, bytes) else value


# --------------------------------------------------------------------------- messages

#: The adapter bytes of a push (``adapters/add``, the registry's ``publish``): ``adapter``, or
#: ``bundle``, its older name, read for one release.
ADAPTER_FIELD = AliasChoices("adapter", "bundle")

_TaskName = Annotated[str, Field(min_length=1, max_length=MAX_TASK_LEN)]
_Digest = Annotated[str, Field(pattern=DIGEST_RE.pattern)]
_Seq = Annotated[int, Field(ge=SEQ_MIN, lt=SEQ_END)]


class Message(BaseModel):
    """Base of wire messages: strict types, frozen, unknown keys ignored (forward compatible)."""

    model_config = ConfigDict(strict=True, frozen=True, extra="ignore", arbitrary_types_allowed=True)


class ActRequest(Message):
    """``act`` request: ``obs`` (float32 ``bin``, or an array of numbers), ``seq`` echoed back,
    ``task`` that must be the active one."""

    obs: Annotated[np.ndarray, BeforeValidator(decode_obs)]
    seq: _Seq | None = None
    task: _TaskName | None = None


class ActReply(Message):
    """``act`` reply: the action (float32, as many as the base's action space has: 4 for Meta-World),
    the task and adapter digest that computed it."""

    action: Annotated[np.ndarray, BeforeValidator(_action)]
    task: str
    adapter: _Digest
    seq: _Seq | None = None


class Action(NamedTuple):
    """A decoded ``act`` reply: the fields of :class:`ActReply` in a plain tuple (cheaper on the hot path)."""

    action: np.ndarray
    task: str
    adapter: str
    seq: int | None = None


class SelectRequest(Message):
    """``select`` request: make ``task`` (a task name or an adapter digest) active."""

    task: _TaskName


def _select_time(data: Any) -> Any:
    """Either name of the select time gives both (``swap_ms`` is the older name, sent for one release)."""
    if isinstance(data, dict):
        if "select_ms" not in data and "swap_ms" in data:
            return {**data, "select_ms": data["swap_ms"]}
        if "swap_ms" not in data and "select_ms" in data:
            return {**data, "swap_ms": data["select_ms"]}
    return data


class SelectReply(Message):
    """``select`` reply, sent once the new adapter serves. ``select_ms``: server-side select time
    (``swap_ms``, the older name of the same figure, is sent beside it for one release, and a
    reply that has only ``swap_ms`` is read)."""

    task: str
    adapter: _Digest
    select_ms: float
    swap_ms: float
    cached: bool = False
    #: set when the shipped library marks the selected adapter below its success bar (names the figure)
    warning: str | None = None
    #: ``serve --registry``: whether the adapter was fetched from the registry by this select
    fetched: bool = False
    #: ``serve --registry``: ``fetched``, ``current`` (held already), ``local`` (the registry does not
    #: list the robot's adapter) or ``unreachable`` (no registry answered: served from the robot's store)
    registry: str | None = None

    _both_names = model_validator(mode="before")(_select_time)


class StatusRequest(Message):
    """``status`` request: an empty map (or no payload)."""


class StatusReply(Message):
    """``status`` reply."""

    robot: str
    active_task: str | None = None
    adapter: str | None = None
    base: str
    cached_tasks: list[str] = []
    tasks: list[str] = []
    #: the store's refs, task -> adapter digest (what a digest prefix is resolved against);
    #: ``None`` from a server that does not list them
    adapters: dict[str, str] | None = None
    #: requests answered (every endpoint), and error replies sent
    served: int = 0
    errors: int = 0
    #: successful acts since the start (a rate is the difference of two replies over their interval)
    acts: int = 0
    #: error replies sent since the start, by wire code (``{"bad_obs": 3, ...}``)
    errors_by_code: dict[str, int] = {}
    #: the endpoints the session listens on (none for a client-mode server, which only connects)
    listeners: list[str] = []
    #: the zenoh routers and peers the session is connected to
    routers: int = 0
    peers: int = 0
    uptime_s: float = 0.0
    #: server-side time of the recent successful acts (from receipt to reply sent), in µs:
    #: ``{"p50": .., "p99": .., "n": ..}``; empty before the first act
    act_us: dict[str, float] = {}
    #: the act thread's busy-poll window in µs (``policylib serve --poll-us``; 0: never polls)
    act_poll_us: float = 0.0
    #: whether a trust policy is on (``policylib serve --trust``): only signed adapters are accepted
    trust_policy: bool = False
    #: the signer of the active adapter, verified by the trust policy (``None`` without one)
    signer: str | None = None
    #: the robots the same server process serves (``policylib serve --robot r1 --robot r2``)
    robots: list[str] = []
    #: bytes: ``robot`` (what this robot holds alone), and once for the process ``base`` (actor
    #: weights), ``adapters`` (the shared cache), ``folded`` (folded copies), ``rss`` (resident set),
    #: and ``robots`` (how many it serves)
    memory: dict[str, int] = {}
    #: the store's tasks whose adapter the shipped library marks below its success bar, task -> the figure
    below_bar: dict[str, str] = {}
    #: the base's task family (``metaworld-v3``, ...) and spaces: observation and action sizes, and
    #: the action bounds (``None`` for an unbounded side); ``None`` from a server that does not say
    family: str | None = None
    obs_dim: int | None = None
    act_dim: int | None = None
    action_low: list[float | None] | None = None
    action_high: list[float | None] | None = None
    version: str = __version__
    protocol: int = PROTOCOL_VERSION


class AddRequest(Message):
    """``adapters/add`` request: an adapter (the safetensors file's bytes) for ``task``,
    optionally with its detached ``signature`` document (:mod:`policylib.trust.statement`),
    which the robot checks against its trust policy and stores beside the adapter.
    ``bundle``, the older name of the ``adapter`` field, is read for one release."""

    task: _TaskName
    adapter: bytes = Field(min_length=1, validation_alias=ADAPTER_FIELD)
    digest: _Digest | None = None
    signature: bytes | None = Field(None, min_length=1)


class AddReply(Message):
    """``adapters/add`` reply, once the adapter is verified, stored and loadable."""

    task: str
    adapter: _Digest
    existed: bool = False
    #: the adapter the task pointed at before (``None``: a new task; the same digest: no change)
    previous: _Digest | None = None


class PrefetchRequest(Message):
    """``prefetch`` request: load and verify these tasks' adapters (task names or digests) into the
    robot's adapter cache; the active task does not change."""

    tasks: list[_TaskName] = Field(min_length=1, max_length=MAX_PREFETCH_TASKS)


class PrefetchResult(Message):
    """What a ``prefetch`` did for one task: its adapter and where it came from, or the error."""

    task: str
    ok: bool
    #: the adapter now in the cache
    adapter: _Digest | None = None
    #: ``cached`` (in the cache already), ``loaded`` (read from the robot's store and verified) or
    #: ``fetched`` (from the registry, verified and stored, then loaded)
    source: Literal["cached", "loaded", "fetched"] | None = None
    #: ``serve --registry``: what the registry step said (as a select reply's ``registry``)
    registry: str | None = None
    #: the error's wire code (``unknown_task``, ``corrupt_adapter``, ...) and message
    error: str | None = None
    message: str | None = None


class PrefetchReply(Message):
    """``prefetch`` reply: one result per task requested, in order, and the active task and adapter
    after the prefetch (unchanged by it)."""

    results: list[PrefetchResult]
    active_task: str | None = None
    adapter: str | None = None


class ErrorReply(Message):
    """The payload of every error reply."""

    error: str
    message: str


class Event(Message):
    """A publication on ``events``. Known kinds: ``started``, ``task_selected`` (and ``task_switched``, its
    older name, published beside it for one release), ``adapter_added``, ``error``, ``stopped`` (from the server) and ``episode`` (from the controller:
    ``task``, ``success``, ``steps``, ...). Extra keys are kept.
    """

    model_config = ConfigDict(strict=True, frozen=True, extra="allow")

    event: Annotated[str, Field(min_length=1, max_length=64)]
    time: float = Field(default_factory=time.time)
    robot: str | None = None
    task: str | None = None


#: The request model of each queryable endpoint.
REQUESTS: dict[str, type[Message]] = {
    ACT: ActRequest,
    SELECT: SelectRequest,
    STATUS: StatusRequest,
    ADD: AddRequest,
    PREFETCH: PrefetchRequest,
}
#: The reply model of each queryable endpoint.
REPLIES: dict[str, type[Message]] = {
    ACT: ActReply,
    SELECT: SelectReply,
    STATUS: StatusReply,
    ADD: AddReply,
    PREFETCH: PrefetchReply,
}
