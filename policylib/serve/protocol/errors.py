"""Exceptions on the wire: which error code an exception becomes, and back.

The server turns any exception raised while serving a request into an error reply with
:func:`code_of` and :func:`error_message`; a client turns an error reply back into the
``Remote*`` exception of its code with :func:`service_error`. The exception classes
themselves are defined in :mod:`policylib.errors` (the ``Remote*`` ones are re-exported by
:mod:`policylib.serve.protocol`).

A policylib exception carries its own code (the ``code`` class attribute). The store's
exceptions (:mod:`adapters_store.errors`) and pydantic's ``ValidationError`` know nothing
of the wire; their codes are listed in :func:`foreign_codes`. Anything else (a bug, an OS
error) is ``internal``.
"""

from __future__ import annotations

from types import MappingProxyType

from pydantic import ValidationError

from policylib.errors import ErrorCode, PolicylibError, ServiceError
from policylib.serve.protocol.keys import MAX_STR

#: Every wire error code, in :class:`ErrorCode` order.
ERROR_CODES: tuple[str, ...] = tuple(c.value for c in ErrorCode)

#: The client-side exception class of each wire error code (a read-only constant): the
#: ``Remote<Code>`` classes of :mod:`policylib.errors`.
REMOTE_ERRORS: MappingProxyType[str, type[ServiceError]] = MappingProxyType(
    {c.code: c for c in ServiceError.__subclasses__() if c.code in ERROR_CODES}
)


def foreign_codes() -> dict[type[BaseException], str]:
    """The wire codes of exceptions defined outside policylib (the store's, pydantic's).

    The store is imported here, on the error path only, so that clients and the supervisor
    can use the protocol without loading it.

    :return: exception class -> wire code; a subclass inherits its nearest listed base's code.
    """
    from adapters_store import errors as se

    e = ErrorCode
    return {
        se.UnknownTask: e.UNKNOWN_TASK.value,
        se.ObjectNotFound: e.UNKNOWN_TASK.value,
        se.InvalidName: e.BAD_REQUEST.value,
        se.IncompatibleAdapter: e.INCOMPATIBLE_ADAPTER.value,
        se.CorruptObject: e.CORRUPT_ADAPTER.value,
        se.InvalidObject: e.CORRUPT_ADAPTER.value,
        se.StoreError: e.STORAGE_ERROR.value,  # a damaged entry (a bad ref), a lock timeout
        OSError: e.STORAGE_ERROR.value,  # ENOSPC, EROFS, EDQUOT, EIO on a write: never internal
        ValidationError: e.BAD_REQUEST.value,
    }


def code_of(exc: BaseException) -> str:
    """The wire error code of an exception raised while serving a request.

    The most specific class with a code wins: a policylib class's own ``code``, or the
    code :func:`foreign_codes` lists for it. Client-side exceptions (:class:`ServiceError`)
    and anything unmapped are ``internal``.

    :param exc: the exception.
    :return: one of :data:`ERROR_CODES`.
    """
    if isinstance(exc, ServiceError):
        return ErrorCode.INTERNAL.value
    foreign: dict[type[BaseException], str] | None = None
    for klass in type(exc).__mro__:
        if issubclass(klass, PolicylibError):
            code = klass.__dict__.get("code")
            if isinstance(code, str):
                return code
            continue
        if foreign is None:
            foreign = foreign_codes()
        if klass in foreign:
            return foreign[klass]
    return ErrorCode.INTERNAL.value


def error_message(exc: BaseException) -> str:
    """A one-line message of at most :data:`MAX_STR` characters for an error reply.

    :param exc: the exception.
    :return: its message (pydantic errors summarized as ``field: problem``).
    """
    if isinstance(exc, ValidationError):
        errs = exc.errors(include_url=False, include_input=False)
        msg = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'message'}: {e['msg']}" for e in errs[:5])
    else:
        msg = str(exc) or type(exc).__name__
    msg = " ".join(msg.split())
    return msg if len(msg) <= MAX_STR else msg[: MAX_STR - 3] + "..."


def service_error(code: str, message: str) -> ServiceError:
    """The client-side exception for an error reply.

    :param code: the reply's wire code; a code without a class keeps it on a plain :class:`ServiceError`.
    :param message: the reply's message.
    :return: the exception (to raise).
    """
    cls = REMOTE_ERRORS.get(code)
    return cls(message) if cls is not None else ServiceError(message, code=code)
