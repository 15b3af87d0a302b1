"""Content-addressed, crash-safe store of base policies and LoRA adapters.

:class:`Store` is the facade; the work is done by :mod:`~adapters_store.objects` (object
files, verified reads, quarantine), :mod:`~adapters_store.publish` (validation and
publication), :mod:`~adapters_store.refs` (task refs and history),
:mod:`~adapters_store.signatures` (signature links) and :mod:`~adapters_store.maintenance`
(gc and fsck), on the directory layout of :mod:`~adapters_store.layout`.

Guarantees:

* An object becomes visible only complete and validated (temp file, write,
  fsync, rename, fsync of the directory); a writer killed at any point leaves
  no object or a complete one.
* Every read is bounded (a regular file of at most ``MAX_OBJECT_BYTES``, never a
  symbolic link, FIFO, directory or device; see :mod:`~adapters_store.readers`) and checks
  size and digest; a mismatch raises :class:`~adapters_store.errors.CorruptObject`,
  quarantines the entry, and never returns its bytes.
* A ref only ever names a complete, verified object (and, for an adapter,
  one whose base is present); a history line counts only once its ref update is durable
  (:mod:`~adapters_store.history`).
* Values are bounded (:mod:`~adapters_store.bounds`): an object that cannot give a sane
  policy is refused like a malformed one.
* :meth:`Store.gc` never removes a referenced object, the base of a
  referenced (or kept) adapter, a signature of a kept adapter, or anything younger than
  the grace period.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from . import formats
from .errors import ObjectNotFound, StoreError, UnknownTask
from .formats import KIND_ADAPTER, KIND_BASE, KIND_SIGNATURE, ParsedObject
from .layout import ENV_VAR, LAYOUT_VERSION, Layout, StoreLock, default_root, open_layout
from .maintenance import DEFAULT_GRACE_SECONDS, GcReport, Problem, VerifyReport, collect_garbage, verify_store
from .names import DIGEST_PREFIX, Digest, validate_task_name
from .objects import TMP_MAX_AGE_SECONDS, ObjectFiles, ObjectInfo
from .publish import AddResult, Publisher
from .readers import MAX_OBJECT_BYTES, read_input_file
from .refs import TaskRefs
from .safetensors_header import is_json_document
from .signatures import MAX_SIGNATURE_BYTES, SignatureLinks, check_signature_document

__all__ = [
    "Store",
    "ObjectInfo",
    "AddResult",
    "GcReport",
    "Problem",
    "VerifyReport",
    "default_root",
    "DEFAULT_GRACE_SECONDS",
    "TMP_MAX_AGE_SECONDS",
    "MAX_OBJECT_BYTES",
    "MAX_SIGNATURE_BYTES",
    "LAYOUT_VERSION",
    "ENV_VAR",
]

_Bytes = bytes | bytearray | memoryview


class Store:
    """A store of base policies and adapters rooted at a directory.

    :param root: store directory; default :func:`default_root`.
    :param create: create the layout if missing (otherwise a missing store
        raises :class:`StoreError`).
    :param lock_timeout: seconds to wait for the store lock before
        :class:`LockTimeout`.
    :param tmp_max_age: temp files older than this are swept on open even if
        their writer still seems alive.
    :param fsync: fsync files and directories on every write (default).  With
        ``False`` a killed process still leaves no partial object (rename is
        atomic), but a power loss may; use it only for throwaway stores
        (tests, benchmarks).
    :param read_only: open the store without changing it: no directory is created,
        no temp file swept, no corrupt object quarantined on read (what read-only
        commands and dry runs use).  Writes are still possible through the methods that
        write; a read-only caller does not call them.

    Opening a store (not ``read_only``) sweeps stale temp files: those whose writer PID
    (on the same host) is dead, and those older than ``tmp_max_age``.
    """

    def __init__(
        self,
        root: Path | str | None = None,
        *,
        create: bool = True,
        lock_timeout: float = 60.0,
        tmp_max_age: float = TMP_MAX_AGE_SECONDS,
        fsync: bool = True,
        read_only: bool = False,
    ) -> None:
        self.root = Path(root).expanduser() if root is not None else default_root()
        self.lock_timeout = lock_timeout
        self.tmp_max_age = tmp_max_age
        self.fsync = fsync
        layout = Layout(self.root)
        open_layout(layout, create=create, fsync=fsync, read_only=read_only)
        self._lock = StoreLock(layout, lock_timeout)
        self._files = ObjectFiles(layout, self._lock, fsync=fsync, tmp_max_age=tmp_max_age)
        self._refs = TaskRefs(layout, self._files, fsync=fsync)
        self._sigs = SignatureLinks(layout, self._files, self._lock, fsync=fsync)
        self._pub = Publisher(self._files, self._refs, self._lock)
        self._files.read_only = self.read_only = read_only
        #: How many stale temp files opening the store swept (0 when ``read_only``).
        self.swept_on_open = 0 if read_only else self.sweep_temp()

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """Hold the store lock (for a consistent view of refs and objects)."""
        with self._lock.held():
            yield

    def sweep_temp(self, *, max_age: float | None = None) -> int:
        """Remove stale temp files and return how many were removed.

        A temp file is stale if its writer's PID is dead (for files written on
        the same host), or if it is older than ``max_age`` (default
        ``tmp_max_age``).  A live writer's recent temp file is never touched.
        """
        return self._files.sweep_temp(max_age=max_age)

    # ------------------------------------------------------------------ objects

    def path(self, digest: str, *, verify: bool = True) -> Path:
        """Return the file path of an object.

        :param verify: verify size and digest first (default).  Reading the
            file later bypasses verification; prefer :meth:`get`.
        :raises ObjectNotFound: if absent.
        :raises CorruptObject: if ``verify`` and the object is bad.
        """
        d = Digest(digest)
        if verify:
            self.get(d)
        if not self._files.has(d):
            raise ObjectNotFound(f"object {d} not found in store {self.root}")
        return self._files.path_of(d)

    def has(self, digest: str) -> bool:
        """Return ``True`` if an object with this digest is present (not verified)."""
        return self._files.has(digest)

    def objects(self) -> list[Digest]:
        """Return the digests of all objects present, sorted."""
        return sorted(d for d, _p in self._files.iter_files())

    def list_objects(self, kind: str | None = None) -> list[Digest]:
        """Return the digests of the objects present, optionally only of one kind.

        The kind is read from each object's header without verifying its
        digest (use :meth:`get` or :meth:`verify` for that); objects whose
        header cannot be read are left out when ``kind`` is given.

        :param kind: ``"base"``, ``"adapter"``, ``"signature"`` or ``None`` for all.
        """
        if kind is not None and kind not in formats.OBJECT_KINDS:
            raise ValueError(f"unknown kind {kind!r}; expected one of {formats.OBJECT_KINDS}")
        return sorted(d for d, p in self._files.iter_files() if kind is None or self._files.peek_kind(p) == kind)

    def kind(self, digest: str) -> str | None:
        """Return the kind an object's header declares (unverified), or ``None`` if unreadable.

        :raises ObjectNotFound: no such object.
        """
        d = Digest(digest)
        if not self._files.has(d):
            raise ObjectNotFound(f"object {digest} not found in store {self.root}")
        return self._files.peek_kind(self._files.path_of(d))

    def get(self, digest: str) -> bytes:
        """Return an object's bytes after verifying its size and digest.

        :raises InvalidName: malformed digest.
        :raises ObjectNotFound: no such object.
        :raises CorruptObject: the stored bytes do not match; the file was
            moved to ``quarantine/``.
        """
        return self._files.read_checked(Digest(digest))[0]

    def info(self, task_or_digest: str) -> ObjectInfo:
        """Describe an object (kind, size, meta, tensors, LoRA settings) from a verified read.

        A signature's meta is its document's ``statement``.

        :param task_or_digest: a task name, a digest, or a unique digest prefix.
        """
        d = self.resolve(task_or_digest)
        data, st = self._files.read_checked(d)
        if is_json_document(data):
            check_signature_document(data, source=f"signature {d}")
            meta = json.loads(data)["statement"]
            return ObjectInfo(d, KIND_SIGNATURE, len(data), meta, {}, None, st.st_mtime, self._files.path_of(d))
        parsed, data, st = self._files.parsed(d)
        adapter = parsed.kind == KIND_ADAPTER
        return ObjectInfo(
            digest=d,
            kind=parsed.kind,
            size=len(data),
            meta=parsed.meta,
            tensors={k: v.shape for k, v in parsed.tensors.items()},
            base_digest=parsed.meta.get("base_digest") if adapter else None,
            mtime=st.st_mtime,
            path=self._files.path_of(d),
            lora_config=parsed.lora_config if adapter else None,
        )

    # ------------------------------------------------------------------ writing

    def put(
        self, data: _Bytes, *, kind: str | None = None, base: _Bytes | None = None, source: str | None = None
    ) -> Digest:
        """Validate and store an object; return its digest.

        Putting the same bytes again (from any process, concurrently or not)
        yields the same single object and succeeds; it also refreshes the
        object's mtime so a concurrent :meth:`gc` keeps it.

        :param data: the safetensors bytes.
        :param kind: required kind (``"base"``/``"adapter"``), or ``None`` for either.
        :param base: for an adapter, its base's bytes; the base is validated
            and stored too.  Without it the base must already be in the store.
        :param source: a name for error messages (e.g. the file name).
        :raises InvalidObject: validation failure (nothing is written).
        :raises IncompatibleAdapter: base missing or dims mismatch.
        """
        return self._pub.put(data, kind=kind, base=base, source=source)[0].digest

    def add_base(self, data: bytes | Path | str, *, dry_run: bool = False, source: str | None = None) -> AddResult:
        """Validate and store a base policy (bytes or file path).

        :param source: a name for error messages (default: the file path).
        """
        source = str(data) if isinstance(data, (str, Path)) else source
        raw = read_input_file(data) if isinstance(data, (str, Path)) else bytes(data)
        if dry_run:
            parsed = self._pub.validate(*self._pub.parse(raw, source), kind=KIND_BASE, base=None)
            return AddResult(parsed.digest, KIND_BASE, len(raw), None, None, None, self.has(parsed.digest), True)
        parsed, existed, _prev = self._pub.put(raw, kind=KIND_BASE, base=None, source=source)
        return AddResult(parsed.digest, KIND_BASE, len(raw), None, None, None, existed, False)

    def add_adapter(
        self,
        data: bytes | Path | str | ParsedObject,
        task: str,
        *,
        dry_run: bool = False,
        base: bytes | Path | str | None = None,
        source: str | None = None,
    ) -> AddResult:
        """Validate an adapter, store it and point ``task`` at it, atomically.

        Adding again the adapter that ``task`` already names changes nothing and appends no
        history line (a retried push is idempotent).

        The object write and the ref update happen under the store lock, so a
        concurrent :meth:`gc` cannot collect the object in between.

        :param data: adapter bytes, a file path, or the :class:`~adapters_store.formats.ParsedObject`
            of its bytes (not parsed again; one validated against the stored base it names is
            not validated again).
        :param task: task name (see :func:`~adapters_store.names.validate_task_name`).
        :param dry_run: validate only; write nothing.
        :param base: the base (bytes or path) if not yet in the store.
        :param source: a name for error messages (default: the file path).
        :raises InvalidName: bad task name.
        :raises InvalidObject: validation failure.
        :raises IncompatibleAdapter: base missing or dims mismatch.
        """
        validate_task_name(task)
        source = str(data) if isinstance(data, (str, Path)) else source
        raw = read_input_file(data) if isinstance(data, (str, Path)) else data
        if isinstance(base, (str, Path)):
            base = read_input_file(base)
        if dry_run:
            parsed = self._pub.validate(*self._pub.parse(raw, source), kind=KIND_ADAPTER, base=base)
            d, bd = parsed.digest, parsed.meta["base_digest"]
            return AddResult(d, KIND_ADAPTER, parsed.size, task, self.ref(task), bd, self.has(d), True, parsed)
        parsed, existed, previous = self._pub.put(raw, kind=KIND_ADAPTER, base=base, source=source, task=task)
        bd = parsed.meta["base_digest"]
        return AddResult(parsed.digest, KIND_ADAPTER, parsed.size, task, previous, bd, existed, False, parsed)

    # ------------------------------------------------------------------ refs

    def ref(self, task: str) -> Digest | None:
        """Return the digest ``task`` points at, or ``None``.

        :raises InvalidName: bad task name.
        """
        return self._refs.ref(task)

    def refs(self) -> dict[str, str]:
        """Return all task refs as ``{task: digest}``, sorted by task."""
        return self._refs.refs()

    def tasks_for(self, digest: str) -> list[str]:
        """Return the tasks whose ref currently names ``digest``."""
        d = Digest(digest)
        return [t for t, v in self.refs().items() if v == d]

    def resolve(self, task_or_digest: str) -> Digest:
        """Resolve a task name, a digest, or a unique digest prefix to a digest.

        Strings starting with ``sha256:`` are digests (or prefixes of at least
        4 hex characters); anything else is a task name.

        :raises InvalidName: malformed or ambiguous input.
        :raises UnknownTask: no ref for that task.
        :raises ObjectNotFound: no object with that digest or prefix.
        """
        s = str(task_or_digest)
        if s.lower().startswith(DIGEST_PREFIX):
            return self._files.match_prefix(s)
        validate_task_name(s)
        d = self.ref(s)
        if d is None:
            raise UnknownTask(f"unknown task {s!r}: no ref in store {self.root}")
        return d

    def set_ref(self, task: str, digest: str) -> Digest | None:
        """Point ``task`` at ``digest`` (atomically, under the store lock).

        The object is verified first; for an adapter, its base must be present
        too.  One line is appended to the task's history.

        :returns: the previous digest, or ``None``.
        :raises InvalidName: bad task name or digest.
        :raises ObjectNotFound: no such object.
        :raises CorruptObject: the object fails verification.
        :raises IncompatibleAdapter: the adapter's base is missing.
        """
        validate_task_name(task)
        d = self.resolve(digest) if str(digest).startswith(DIGEST_PREFIX) else Digest(digest)
        with self._locked():
            return self._refs.set_locked(task, d, action="set")

    def history(self, task: str) -> list[dict[str, Any]]:
        """Return the task's history, oldest first.

        Each entry has ``time``, ``task``, ``action`` (``set``, ``rollback``,
        ``remove``), ``digest`` (new value, ``None`` for a removal),
        ``previous``, for rollbacks ``mode`` (``undo`` or ``to``), and the bookkeeping
        ids ``change`` and ``after``.  A line whose change never took effect (the writer
        stopped between the history write and the ref update) is left out.

        :raises UnknownTask: the task has neither a ref nor a history.
        :raises StoreError: the history file cannot be read.
        """
        return self._refs.history(task)

    def rollback(self, task: str, to: str | None = None) -> Digest:
        """Point ``task`` back at an earlier digest.

        Without ``to``, undo the latest change: repeated rollbacks walk back
        through the versions the task had (removals are skipped).  With
        ``to``, point the task at that digest (or unique prefix), which must
        appear in the task's history.

        :returns: the digest the task now points at.
        :raises UnknownTask: no history for the task.
        :raises StoreError: nothing earlier to roll back to.
        :raises ObjectNotFound: ``to`` is not in the task's history, or the
            object is gone (e.g. collected with ``gc --prune-history``).
        """
        validate_task_name(task)
        with self._locked():
            d, mode = self._refs.rollback_target(task, to)
            if not self.has(d):
                raise ObjectNotFound(f"cannot roll back task {task!r} to {d}: the object is no longer in the store")
            self._refs.set_locked(task, d, action="rollback", mode=mode)
            return d

    def remove_ref(self, task: str) -> Digest:
        """Remove the ref of ``task`` (its history is kept, so it can be rolled back).

        :returns: the digest it pointed at.
        :raises UnknownTask: the task has no ref.
        """
        validate_task_name(task)
        with self._locked():
            return self._refs.remove_locked(task)

    # ------------------------------------------------------------------ signatures

    def add_signature(self, adapter_digest: str | ParsedObject, signature: bytes | bytearray | memoryview) -> Digest:
        """Store a detached signature document of an adapter and link it to the adapter.

        The document is a content-addressed object of kind ``"signature"`` (at most
        :data:`MAX_SIGNATURE_BYTES`, a JSON object whose ``statement.adapter`` is
        ``adapter_digest``).  The store checks only that form; whether the signature is
        valid is the trust policy's business (:mod:`policylib.trust`).  Adding the same
        document again is a no-op.

        :param adapter_digest: the adapter (a digest or unique prefix), which must be in the store; or
            the object :meth:`add_adapter` stored (its ``adapter``), which is not read back.
        :param signature: the document's bytes.
        :return: the signature object's digest.
        :raises BadSignatureDocument: malformed, too large, about another adapter, or
            ``adapter_digest`` is not an adapter.
        :raises ObjectNotFound: the adapter is not in the store.
        :raises CorruptObject: the adapter fails verification.
        """
        if isinstance(adapter_digest, ParsedObject):
            return self._sigs.add(adapter_digest.digest, bytes(signature), verified=adapter_digest)
        return self._sigs.add(self.resolve(str(adapter_digest)), bytes(signature))

    def signatures(self, adapter_digest: str) -> list[bytes]:
        """Return the signature documents linked to an adapter (verified), sorted by digest.

        A linked document that is missing or corrupt is left out (with a warning, and
        quarantined if corrupt); :meth:`verify` reports it.

        :param adapter_digest: the adapter's digest.
        :return: the documents' bytes; empty if the adapter has none.
        """
        return self._sigs.read(Digest(adapter_digest))

    # ------------------------------------------------------------------ maintenance

    def gc(
        self, grace_seconds: float = DEFAULT_GRACE_SECONDS, *, prune_history: bool = False, dry_run: bool = False
    ) -> GcReport:
        """Remove unreferenced objects older than ``grace_seconds``.

        Kept: objects named by a current ref (a malformed ref is skipped, reported in
        :attr:`GcReport.problems`, and keeps every digest written in it); objects named
        in any task history (unless ``prune_history``); objects younger than the grace
        period; transitively, the base of every kept adapter; and the signatures of
        every kept adapter (those of a collected adapter are dropped).  Runs under the
        store lock, so it cannot race a put or a ref update.  If something that must be
        kept cannot be read (a kept adapter, a ref or a history file), nothing is
        removed.  Also sweeps stale temp files.

        :param dry_run: report what would be removed and change nothing at all (no
            removal, no temp sweep, no quarantine).
        """
        if grace_seconds < 0:
            raise StoreError(f"grace period must be >= 0 seconds, got {grace_seconds}")
        with self._locked():
            return collect_garbage(
                self._files,
                self._refs,
                self._sigs,
                grace_seconds=grace_seconds,
                prune_history=prune_history,
                dry_run=dry_run,
            )

    def repair_history(self) -> dict[str, int]:
        """Settle every task's unconfirmed history lines by its ref's durable state (they are
        dropped: their change never took effect), under the store lock.

        :return: task -> lines dropped, for the tasks that had any.
        """
        with self._locked():
            settled = {t: self._refs.settle_history_locked(t) for t in self._refs.history_tasks()}
        return {t: n for t, n in settled.items() if n}

    def verify(self, *, quarantine: bool = False) -> list[Problem]:
        """Check the whole store (fsck) and return every problem found.

        See :meth:`verify_report`.
        """
        return self.verify_report(quarantine=quarantine).problems

    def verify_report(self, *, quarantine: bool = False) -> VerifyReport:
        """Check every object, ref, history file and signature link.

        Objects: name well formed, a regular file (a symbolic link is refused, as on
        every read), size and digest match, full format validation (an adapter against
        its base, which must be present; a signature document's form), read-only
        permissions.  Refs: well formed, naming a present object.  History: every line
        parses and took effect.  Signatures: every link joins a present adapter and a
        signature about it.

        :param quarantine: move corrupt objects to ``quarantine/`` (default:
            only report).
        """
        return verify_store(self._files, self._refs, self._sigs, quarantine=quarantine)
