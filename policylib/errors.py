"""The policylib exception hierarchy and the wire error codes.

Every error a user can cause (bad task name, bad rank, bad file, mismatched base) is a
subclass of :class:`PolicylibError` with a message that says what was wrong and where.
The CLI prints the message on one line. A class that the policy service can report has a
``code`` (its :class:`ErrorCode`); :func:`policylib.serve.protocol.code_of` turns an
exception into the code of its error reply (``internal`` for anything without one).

.. code-block:: text

    PolicylibError
    ├── UnknownTaskError          bad_request   (not a task of the family; a store without the task's
    │                                            ref raises the store's UnknownTask: unknown_task)
    ├── ConfigError               bad_request   (also a CPU latency request or pinning that cannot be made)
    ├── AdapterError              corrupt_adapter   (ArtifactError: its older name, for one release)
    │   └── IncompatibleAdapterError  incompatible_adapter
    ├── UntrustedAdapterError     untrusted_adapter
    ├── CheckpointError
    ├── NetworkError              (a Zenoh session that cannot open, listen or declare)
    │   ├── BadEndpoint           (also a ConfigError: a malformed or unusable endpoint)
    │   ├── AddressInUse
    │   └── NotReachable
    ├── ServingError              (the runtime's errors)
    │   ├── NoActiveTask          no_active_task
    │   ├── TaskMismatch          task_mismatch
    │   ├── BadPolicyError        bad_policy
    │   ├── StorageError          storage_error
    │   └── RegistryUnreachable   registry_unreachable
    ├── ProtocolError             bad_request   (the codec's errors, either side)
    │   ├── BadRequest            bad_request
    │   ├── BadObservation        bad_obs       (also a ValueError; the codec's and the runtime's)
    │   ├── TooLarge              too_large
    │   ├── DigestMismatch        corrupt_adapter
    │   └── BadReply              bad_request
    └── ServiceError              (client side: an error reply received)
        ├── ServiceTimeout        timeout (no reply; never on the wire)
        └── Remote<Code>          one class per ErrorCode

This module imports nothing but the standard library, so every layer may use it.
"""

from __future__ import annotations

from enum import Enum
from typing import ClassVar


class ErrorCode(str, Enum):
    """Wire error codes (the ``error`` field of an error reply; see ``docs/protocol.md``)."""

    BAD_REQUEST = "bad_request"
    BAD_OBS = "bad_obs"
    UNKNOWN_TASK = "unknown_task"
    TASK_MISMATCH = "task_mismatch"
    NO_ACTIVE_TASK = "no_active_task"
    INCOMPATIBLE_ADAPTER = "incompatible_adapter"
    CORRUPT_ADAPTER = "corrupt_adapter"
    UNTRUSTED_ADAPTER = "untrusted_adapter"
    BAD_POLICY = "bad_policy"
    STORAGE_ERROR = "storage_error"
    TOO_LARGE = "too_large"
    REGISTRY_UNREACHABLE = "registry_unreachable"
    INTERNAL = "internal"


class PolicylibError(Exception):
    """Base class of all policylib errors."""


class UnknownTaskError(PolicylibError, ValueError):
    """A name that is not a task of the family (Meta-World's v3 tasks, or a base's own family).

    Its wire code is ``bad_request``: the request names no task at all. ``unknown_task`` is the
    code of a real task that a store has no adapter for (the store's ``UnknownTask``: no ref).
    """

    code: ClassVar[str] = ErrorCode.BAD_REQUEST.value


class ConfigError(PolicylibError, ValueError):
    """An invalid training or service configuration value (r <= 0, bad YAML, ...), or a
    ``MUJOCO_GL`` that names no OpenGL back-end able to render offscreen."""

    code: ClassVar[str] = ErrorCode.BAD_REQUEST.value


class AdapterError(PolicylibError):
    """An adapter or base file, or a library of them, that cannot be used (corrupt, truncated, not safetensors)."""

    code: ClassVar[str] = ErrorCode.CORRUPT_ADAPTER.value


#: The older name of :class:`AdapterError`, kept for one release.
ArtifactError = AdapterError


class IncompatibleAdapterError(AdapterError):
    """An adapter that does not belong to the given base (digest or shapes differ)."""

    code: ClassVar[str] = ErrorCode.INCOMPATIBLE_ADAPTER.value


class UntrustedAdapterError(PolicylibError):
    """An adapter without a valid signature by a trusted key, while a trust set is configured.

    The message says why: no signature, an untrusted key, a bad signature, or a signed
    statement that covers another adapter, base or task.
    """

    code: ClassVar[str] = ErrorCode.UNTRUSTED_ADAPTER.value


class CheckpointError(PolicylibError):
    """A training checkpoint that is missing, incomplete or does not match the run."""


# --------------------------------------------------------------------------- network


class NetworkError(PolicylibError):
    """A Zenoh session that cannot open, listen or declare; the one-line message names the
    endpoint and the likely cause (:func:`policylib.serve.zconfig.open_session`)."""


class BadEndpoint(NetworkError, ConfigError):
    """A malformed endpoint (the message gives the expected form, ``tcp/HOST:PORT``), or one
    that cannot be listened on (a host that is not this machine's or does not resolve)."""


class AddressInUse(NetworkError):
    """A listen endpoint whose port another process holds (the message names the port)."""


class NotReachable(NetworkError):
    """Nothing answers at the endpoints a session must connect to (no router for a client)."""


# --------------------------------------------------------------------------- serving


class ServingError(PolicylibError):
    """Base of the errors the serving runtime raises for one request (the server keeps serving)."""


class NoActiveTask(ServingError):
    """``act`` before any successful ``select``."""

    code: ClassVar[str] = ErrorCode.NO_ACTIVE_TASK.value


class TaskMismatch(ServingError):
    """The caller expected another task than the active one."""

    code: ClassVar[str] = ErrorCode.TASK_MISMATCH.value


class BadPolicyError(ServingError):
    """The active policy computed an unusable action (a non-finite value); it is never sent."""

    code: ClassVar[str] = ErrorCode.BAD_POLICY.value


class StorageError(ServingError):
    """The robot could not write its own state (a full disk, a read-only or failing file system).

    A ``select`` that cannot persist the new active task raises it before the swap: the
    previous task keeps serving, and the persisted state still names it.
    """

    code: ClassVar[str] = ErrorCode.STORAGE_ERROR.value


class RegistryUnreachable(ServingError):
    """No registry answered a robot's fetch in time: none reachable, or a transfer that stalled.

    A ``select`` of a task the robot does not hold raises it; the previous task keeps serving.
    """

    code: ClassVar[str] = ErrorCode.REGISTRY_UNREACHABLE.value


# --------------------------------------------------------------------------- wire codec


class ProtocolError(PolicylibError):
    """A message that violates the wire contract (raised by the codec, on either side)."""

    code: ClassVar[str] = ErrorCode.BAD_REQUEST.value


class BadRequest(ProtocolError):
    """Not msgpack, not a map, a missing or ill-typed field, trailing bytes, ext types..."""


class BadObservation(ProtocolError, ValueError):
    """An observation that is not float32 ``bin`` or an array of numbers, is too long (the codec),
    or has the wrong length or a non-finite value (the runtime)."""

    code: ClassVar[str] = ErrorCode.BAD_OBS.value


class TooLarge(ProtocolError):
    """A payload above the endpoint's size limit."""

    code: ClassVar[str] = ErrorCode.TOO_LARGE.value


class DigestMismatch(ProtocolError):
    """A pushed adapter whose sha256 differs from the digest sent with it."""

    code: ClassVar[str] = ErrorCode.CORRUPT_ADAPTER.value


class BadReply(ProtocolError):
    """A reply that does not follow the contract (seen by a client)."""


# --------------------------------------------------------------------------- client side


class ServiceError(PolicylibError):
    """An error reply received from the service.

    ``str(e)`` is ``"<code>: <message>"``, so ``pytest.raises(ServiceError, match="unknown_task")``
    and a one-line CLI message both work. Each :class:`ErrorCode` has a subclass
    (``RemoteUnknownTask``, ...); a code this client does not know stays a plain
    :class:`ServiceError` carrying that code.

    :param message: the server's explanation.
    :param code: the wire code, for a code without a subclass.
    :ivar code: the wire error code, or ``"timeout"`` for no reply.
    :ivar message: the server's explanation.
    """

    code: str = ErrorCode.INTERNAL.value

    def __init__(self, message: str, code: str | None = None) -> None:
        if code is not None:
            self.code = code
        self.message = message
        super().__init__(f"{self.code}: {message}")


class ServiceTimeout(ServiceError):
    """No reply within the timeout (no server for that robot, or it is unreachable)."""

    code = "timeout"


class RemoteBadRequest(ServiceError):
    """The server rejected the request's format."""

    code = ErrorCode.BAD_REQUEST.value


class RemoteBadObs(ServiceError):
    """The observation was not 39 finite float32 values."""

    code = ErrorCode.BAD_OBS.value


class RemoteUnknownTask(ServiceError):
    """No adapter for that task in the store."""

    code = ErrorCode.UNKNOWN_TASK.value


class RemoteTaskMismatch(ServiceError):
    """Another task is active."""

    code = ErrorCode.TASK_MISMATCH.value


class RemoteNoActiveTask(ServiceError):
    """No task has been selected yet."""

    code = ErrorCode.NO_ACTIVE_TASK.value


class RemoteIncompatibleAdapter(ServiceError):
    """The adapter belongs to another base."""

    code = ErrorCode.INCOMPATIBLE_ADAPTER.value


class RemoteCorruptAdapter(ServiceError):
    """The adapter bytes are corrupt or not a valid adapter."""

    code = ErrorCode.CORRUPT_ADAPTER.value


class RemoteUntrustedAdapter(ServiceError):
    """The adapter is not signed by a key the robot trusts."""

    code = ErrorCode.UNTRUSTED_ADAPTER.value


class RemoteBadPolicy(ServiceError):
    """The active policy computed a non-finite action, which was not sent."""

    code = ErrorCode.BAD_POLICY.value


class RemoteStorageError(ServiceError):
    """The robot could not persist its state; the request changed nothing (the previous task serves)."""

    code = ErrorCode.STORAGE_ERROR.value


class RemoteTooLarge(ServiceError):
    """The payload exceeded the endpoint's limit."""

    code = ErrorCode.TOO_LARGE.value


class RemoteRegistryUnreachable(ServiceError):
    """The robot could not fetch the adapter from a registry; the previous task serves."""

    code = ErrorCode.REGISTRY_UNREACHABLE.value


class RemoteInternal(ServiceError):
    """The server failed unexpectedly (see its log)."""

    code = ErrorCode.INTERNAL.value
