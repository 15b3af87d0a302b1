"""adapters_store -- a content-addressed, crash-safe store of policies and LoRA adapters.

Robots keep their library of policies here; a corrupted, half-written or
mismatched adapter must never reach the control loop.  The package depends on
the standard library, :mod:`numpy`, :mod:`filelock` and :mod:`platformdirs`
only (no torch, no zenoh), so it can run on its own.

Quick start::

    from adapters_store import Store
    store = Store()                       # $POLICYLIB_STORE or the user data dir
    base = store.put(base_bytes, kind="base")
    res = store.add_adapter(adapter_bytes, "pick-place")
    data = store.get(store.resolve("pick-place"))   # verified bytes
    store.add_signature(res.digest, signature_doc)  # a detached signature, linked to the adapter

See ``docs/store.md`` for the layout and guarantees.
"""

from __future__ import annotations

import logging

from . import bounds, formats, names
from .errors import (
    BadInputFile,
    BadMetadata,
    BadRef,
    BadSignatureDocument,
    BadTensor,
    CorruptObject,
    HeaderTooLarge,
    IncompatibleAdapter,
    InvalidName,
    InvalidObject,
    LockTimeout,
    NonFiniteValues,
    NotSafetensors,
    ObjectNotFound,
    StoreError,
    UnknownTask,
    ValueOutOfRange,
)
from .formats import ParsedObject
from .names import TASK_NAME_PATTERN, Digest, digest_of, validate_task_name
from .readers import MAX_OBJECT_BYTES, read_input_file
from .signatures import MAX_SIGNATURE_BYTES
from .store import (
    DEFAULT_GRACE_SECONDS,
    AddResult,
    GcReport,
    ObjectInfo,
    Problem,
    Store,
    VerifyReport,
    default_root,
)

__all__ = [
    "Store",
    "Digest",
    "digest_of",
    "validate_task_name",
    "TASK_NAME_PATTERN",
    "default_root",
    "DEFAULT_GRACE_SECONDS",
    "AddResult",
    "GcReport",
    "ObjectInfo",
    "ParsedObject",
    "Problem",
    "VerifyReport",
    "MAX_OBJECT_BYTES",
    "MAX_SIGNATURE_BYTES",
    "read_input_file",
    "bounds",
    "formats",
    "names",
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
    "BadRef",
    "IncompatibleAdapter",
    "UnknownTask",
    "ObjectNotFound",
    "LockTimeout",
]

__version__ = "0.1.0"

# Library logging: silent unless the application configures logging.
logging.getLogger(__name__).addHandler(logging.NullHandler())
