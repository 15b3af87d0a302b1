"""Validation and publication of new objects: the write path behind :meth:`Store.put <adapters_store.Store.put>`.

An object is validated in full first (an adapter against its base), then written to a
temp file, and made visible (and, for :meth:`Store.add_adapter
<adapters_store.Store.add_adapter>`, named by its task's ref) under one hold of the store
lock, so a concurrent gc cannot collect it in between.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from . import formats
from .errors import BadMetadata, IncompatibleAdapter, InvalidObject, StoreError
from .formats import KIND_ADAPTER, KIND_BASE, ParsedObject
from .layout import StoreLock
from .names import Digest, digest_of
from .objects import ObjectFiles
from .readers import MAX_OBJECT_BYTES
from .refs import TaskRefs

__all__ = ["AddResult", "Publisher"]

_Bytes = bytes | bytearray | memoryview


@dataclass(frozen=True)
class AddResult:
    """Outcome of :meth:`Store.add_adapter <adapters_store.Store.add_adapter>` and ``add_base``.

    ``adapter`` is the validated adapter (``None`` for a base): what the caller hands on (to
    :meth:`Store.add_signature <adapters_store.Store.add_signature>`, to a cache) without
    reading it back.
    """

    digest: Digest
    kind: str
    size: int
    task: str | None
    previous: str | None
    base_digest: str | None
    existed: bool
    dry_run: bool
    adapter: ParsedObject | None = field(default=None, repr=False, compare=False)

    def to_json(self) -> dict[str, Any]:
        """Return a JSON-serialisable dict (without ``adapter``)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "adapter"}


class Publisher:
    """Validates and publishes objects into one store.

    :param files: the store's objects.
    :param refs: the store's refs.
    :param lock: the store lock.
    """

    def __init__(self, files: ObjectFiles, refs: TaskRefs, lock: StoreLock) -> None:
        self.files = files
        self.refs = refs
        self.lock = lock

    def validate(self, parsed: ParsedObject, source: str, *, kind: str | None, base: bytes | None) -> ParsedObject:
        """Validate a parsed base or adapter (against ``base``, or the stored base it names).

        An adapter already validated against the stored base it names is not checked again.

        :raises InvalidObject: validation failure.
        :raises IncompatibleAdapter: base missing or dims mismatch.
        :raises StoreError: ``base`` given for a base.
        """
        where = f"{source}: "
        if kind is not None and kind not in formats.KINDS:
            raise ValueError(f"unknown kind {kind!r}; expected one of {formats.KINDS}")
        if kind is not None and parsed.kind != kind:
            raise BadMetadata(
                f"{where}wrong kind: expected {'a base' if kind == KIND_BASE else 'an adapter'}, got {parsed.kind!r}"
            )
        if parsed.kind == KIND_BASE:
            if base is not None:
                raise StoreError(f"{where}base= is only meaningful for adapters, and this object is a base")
            return parsed if parsed.base_meta is not None else formats.validate_base(parsed, source=source)
        formats.check_adapter_meta(parsed.meta, source=source, version=parsed.version)
        if base is not None:
            return formats.validate_adapter(parsed, bytes(base), source=source)
        base_meta = self.files.base_meta(parsed.meta["base_digest"], where)
        if parsed.base_meta is not None and parsed.base_meta == base_meta:
            return parsed
        return formats.validate_adapter(parsed, base_meta, source=source)

    def parse(self, data: _Bytes | ParsedObject, source: str | None) -> tuple[ParsedObject, str]:
        """``data`` parsed (a :class:`ParsedObject` as it is), bounded, and the source its messages name.

        :raises InvalidObject: larger than :data:`MAX_OBJECT_BYTES`, or it does not parse.
        """
        size = data.size if isinstance(data, ParsedObject) else len(data)
        if size > MAX_OBJECT_BYTES:
            raise InvalidObject(f"{source or 'object'}: {size} bytes is larger than the {MAX_OBJECT_BYTES} byte limit")
        if isinstance(data, ParsedObject):
            return data, source or data.source or f"object {data.digest.short}"
        digest = digest_of(data)
        src = source or f"object {digest.short}"
        return formats.parse_object(data, source=src, digest=digest), src

    def put(
        self,
        data: _Bytes | ParsedObject,
        *,
        kind: str | None,
        base: _Bytes | None,
        source: str | None,
        task: str | None = None,
    ) -> tuple[ParsedObject, bool, str | None]:
        """Validate and store an object (and ``base``, if given); with ``task``, point the task at it.

        :return: the validated object, whether it existed already, and the task's previous digest.
        """
        parsed, src = self.parse(data, source)
        parsed = self.validate(parsed, src, kind=kind, base=bytes(base) if base is not None else None)
        requires: Digest | None = None
        if parsed.kind == KIND_ADAPTER:
            requires = Digest(parsed.meta["base_digest"])
            if base is not None:
                self.put(base, kind=KIND_BASE, base=None, source=f"base of {src}")
        existed, previous = self._publish(parsed, requires=requires, task=task, source=src)
        return parsed, existed, previous

    def _publish(
        self, parsed: ParsedObject, *, requires: Digest | None, task: str | None, source: str
    ) -> tuple[bool, str | None]:
        """Make the object visible and, with ``task``, point the task at it, under one lock hold."""
        data, digest = parsed.data, parsed.digest
        staged = self.files.stage(data, digest)
        try:
            with self.lock.held():
                if requires is not None and not self.files.has(requires):
                    raise IncompatibleAdapter(
                        f"{source}: base {requires} of this adapter is no longer in the store {self.files.layout.root}"
                    )
                existed, staged = self.files.commit_locked(data, digest, staged)
                if requires is not None:
                    self.files.touch(requires)
                if task is None:
                    return existed, None
                current = self.refs.ref(task)
                if existed and current == digest:  # a repeated push (a retry): the ref already names it
                    return existed, current
                return existed, self.refs.set_locked(task, digest, action="set", verified=parsed)
        finally:
            self.files.discard(staged)
