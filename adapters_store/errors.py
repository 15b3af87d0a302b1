"""Exception hierarchy of :mod:`adapters_store`.

Every error raised on purpose by the store derives from :class:`StoreError`,
so callers (and the CLI) can catch one type.  Each message says *what* went
wrong and *where* (object digest, file path, task name or tensor name).

.. code-block:: text

    StoreError
    ├── CorruptObject          stored bytes do not match their name (size/digest)
    ├── InvalidName            bad task name or digest string
    ├── InvalidObject          validation failure before an object becomes visible
    │   ├── NotSafetensors     not parseable as safetensors (short, bad JSON, truncated, ...)
    │   │   └── HeaderTooLarge header longer than MAX_HEADER_BYTES
    │   ├── BadTensor          unknown/missing tensor, wrong dtype/shape, bad offsets
    │   │   ├── NonFiniteValues NaN/Inf (or negative variance)
    │   │   └── ValueOutOfRange a value outside its documented bound (adapters_store.values)
    │   ├── BadMetadata        missing/ill-typed metadata key, wrong kind or version, a setting out of bounds
    │   ├── BadSignatureDocument a signature document that is too large, not JSON, or about another adapter
    │   └── BadInputFile       a file that is not a regular file, is too large, or cannot be read
    ├── IncompatibleAdapter    adapter's base not found, or dims do not match the base
    ├── UnknownTask            no ref for that task name
    ├── BadRef                 a ref or history entry that is not a regular file, unreadable or malformed
    ├── ObjectNotFound         no object with that digest
    └── LockTimeout            could not take the store lock in time
"""

from __future__ import annotations

import os

__all__ = [
    "StoreError",
    "CorruptObject",
    "InvalidName",
    "InvalidObject",
    "NotSafetensors",
    "HeaderTooLarge",
    "BadTensor",
    "NonFiniteValues",
    "ValueOutOfRange",
    "BadMetadata",
    "BadSignatureDocument",
    "BadInputFile",
    "IncompatibleAdapter",
    "UnknownTask",
    "BadRef",
    "ObjectNotFound",
    "LockTimeout",
]


class StoreError(Exception):
    """Base class of every error raised by the adapter store."""


class CorruptObject(StoreError):
    """A stored object's bytes do not match its size or digest.

    The object has been moved to ``quarantine/`` (when the store is writable)
    and its bytes are never returned.

    :ivar digest: the digest the object was stored under.
    :ivar path: where the object was found.
    :ivar quarantined_to: where it was moved, or ``None``.
    """

    def __init__(
        self, message: str, *, digest: str | None = None, path: str | None = None, quarantined_to: str | None = None
    ) -> None:
        super().__init__(message)
        self.digest = digest
        self.path = path
        self.quarantined_to = quarantined_to


class InvalidName(StoreError, ValueError):
    """A task name or digest string does not match its documented pattern."""


class InvalidObject(StoreError, ValueError):
    """An object failed validation; it was not (and will not be) stored."""


class NotSafetensors(InvalidObject):
    """The bytes are not a well-formed safetensors file."""


class HeaderTooLarge(NotSafetensors):
    """The safetensors header is longer than the allowed bound."""


class BadTensor(InvalidObject):
    """A tensor is unknown, missing, mis-typed, mis-shaped or badly laid out."""


class NonFiniteValues(BadTensor):
    """A tensor holds NaN or infinite values (or a negative variance)."""


class ValueOutOfRange(BadTensor):
    """A tensor holds a value outside the documented bound of its kind (see :mod:`adapters_store.values`)."""


class BadMetadata(InvalidObject):
    """The ``__metadata__`` section is missing a key, ill-typed, of the wrong kind, or out of bounds."""


class BadSignatureDocument(InvalidObject):
    """A signature document is too large, not a JSON object with a ``statement``, or names another adapter.

    The store checks only the document's form and its link to the adapter; whether the
    signature is valid is for the caller's trust policy to decide.
    """


class BadInputFile(InvalidObject):
    """A file the store was asked to read was refused before (or while) reading it.

    It is not a regular file (a FIFO, a directory, a device, or, inside the store, a
    symbolic link), it is larger than any file of its kind can be, or it cannot be read.

    :ivar path: the file.
    :ivar reason: why it was refused.
    :ivar stat: its ``lstat`` result, when it could be taken.
    """

    def __init__(self, message: str, *, path: str, reason: str, stat: os.stat_result | None = None) -> None:
        super().__init__(message)
        self.path = path
        self.reason = reason
        self.stat = stat


class IncompatibleAdapter(StoreError):
    """An adapter's base cannot be found, or its dimensions do not match the base."""


class UnknownTask(StoreError, LookupError):
    """No ref exists for the given task name."""


class BadRef(StoreError):
    """A ref (or history) entry cannot be used: a FIFO, a link or another non-regular file,
    unreadable, or malformed (not JSON, or naming an invalid digest). The store is damaged
    there: ``policylib adapters verify`` reports it, ``rollback`` or ``remove`` mends it."""


class ObjectNotFound(StoreError, LookupError):
    """No object with the given digest exists in the store."""


class LockTimeout(StoreError):
    """The store lock could not be acquired within the timeout."""
