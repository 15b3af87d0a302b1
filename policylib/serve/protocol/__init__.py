"""The wire contract of the policy service: key expressions, messages, codec, limits, errors.

This package owns the contract shared by the server (:mod:`policylib.serve.server`), the
client (:mod:`policylib.serve.client`), the supervisor, the trainer push and the examples.
It imports neither zenoh (the transport) nor the runtime (the model); it turns Python
values into bytes and back, and says which error code an exception becomes on the wire.

- :mod:`~policylib.serve.protocol.keys`: key expressions, endpoint names, limits;
- :mod:`~policylib.serve.protocol.messages`: the pydantic request, reply and event models;
- :mod:`~policylib.serve.protocol.codec`: encoding and bounded decoding (the act hot path by hand);
- :mod:`~policylib.serve.protocol.errors`: exception -> wire code, and back to ``Remote*`` exceptions.

Every public name is re-exported here (``from policylib.serve import protocol; protocol.Keys``).
See ``docs/protocol.md`` for the same contract with examples.
"""

# ruff: noqa: F401  (every name imported here is re-exported: __all__ is computed from them below)
import types

from policylib.errors import (
    BadObservation,
    BadReply,
    BadRequest,
    DigestMismatch,
    ErrorCode,
    ProtocolError,
    RemoteBadObs,
    RemoteBadPolicy,
    RemoteBadRequest,
    RemoteCorruptAdapter,
    RemoteIncompatibleAdapter,
    RemoteInternal,
    RemoteNoActiveTask,
    RemoteRegistryUnreachable,
    RemoteStorageError,
    RemoteTaskMismatch,
    RemoteTooLarge,
    RemoteUnknownTask,
    RemoteUntrustedAdapter,
    ServiceError,
    ServiceTimeout,
    TooLarge,
)
from policylib.serve.protocol.codec import (
    ACT_FAST_PREFIX,
    REPLY_LIMITS,
    UNPACK_LIMITS,
    ActReplyEncoder,
    act_fast_prefix,
    check_size,
    decode_act,
    decode_act_reply,
    decode_error,
    decode_event,
    decode_reply,
    decode_request,
    encode,
    encode_act,
    encode_error,
    encode_event,
    error_payload,
    pack,
    unpack,
)
from policylib.serve.protocol.errors import (
    ERROR_CODES,
    REMOTE_ERRORS,
    code_of,
    error_message,
    foreign_codes,
    service_error,
)
from policylib.serve.protocol.keys import (
    ACT,
    ADD,
    ALIVE,
    CONTROLLER_EVENTS,
    DEFAULT_ROBOT,
    EVENTS,
    KEY_PREFIX,
    MAX_OBS_VALUES,
    MAX_PAYLOAD,
    MAX_PREFETCH_TASKS,
    MAX_STR,
    MAX_TASK_LEN,
    PREFETCH,
    PROTOCOL_VERSION,
    QUERYABLES,
    ROBOT_PATTERN,
    SELECT,
    SELECTED_EVENTS,
    SERVER_EVENTS,
    STATUS,
    Keys,
    KiB,
    MiB,
    key,
    liveliness_key,
    validate_robot,
)
from policylib.serve.protocol.messages import (
    DIGEST_RE,
    F32LE,
    REPLIES,
    REQUESTS,
    Action,
    ActReply,
    ActRequest,
    AddReply,
    AddRequest,
    ErrorReply,
    Event,
    Message,
    PrefetchReply,
    PrefetchRequest,
    PrefetchResult,
    SelectReply,
    SelectRequest,
    StatusReply,
    StatusRequest,
    decode_obs,
    f32_array,
    f32_bytes,
)
from policylib.spec import ACT_DIM, OBS_DIM

#: Every public name imported above (the submodules are reached as attributes, not re-exported).
__all__ = sorted(n for n, v in globals().items() if not n.startswith("_") and not isinstance(v, types.ModuleType))
