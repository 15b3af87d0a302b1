"""Store maintenance: garbage collection and the full check (fsck).

:func:`collect_garbage` backs :meth:`Store.gc <adapters_store.Store.gc>` and
:func:`verify_store` backs :meth:`Store.verify_report <adapters_store.Store.verify_report>`.
"""

from __future__ import annotations

import json
import logging
import os
import stat
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from . import formats
from .errors import CorruptObject, IncompatibleAdapter, InvalidName, InvalidObject, StoreError
from .formats import KIND_ADAPTER, KIND_BASE, ParsedObject
from .history import MAX_HISTORY_BYTES
from .names import Digest, validate_task_name
from .objects import ObjectFiles
from .readers import read_regular
from .refs import TaskRefs
from .safetensors_header import is_json_document
from .signatures import SignatureLinks, check_signature_document

__all__ = ["DEFAULT_GRACE_SECONDS", "GcReport", "Problem", "VerifyReport", "collect_garbage", "verify_store"]

log = logging.getLogger(__name__)

#: Default gc grace period: objects younger than this are never collected.
DEFAULT_GRACE_SECONDS = 3600.0


@dataclass(frozen=True)
class Problem:
    """One problem found by :meth:`Store.verify <adapters_store.Store.verify>`.

    :ivar what: a short category: ``corrupt``, ``invalid``, ``missing-base``,
        ``dangling-ref``, ``bad-ref``, ``bad-history``, ``unconfirmed-history``,
        ``dangling-signature``, ``bad-signature``, ``stray-file``, ``permissions``.
    :ivar where: a path relative to the store root.
    """

    what: str
    where: str
    message: str
    digest: str | None = None

    def __str__(self) -> str:
        return f"{self.what}: {self.where}: {self.message}"

    def to_json(self) -> dict[str, Any]:
        """Return a JSON-serialisable dict."""
        return asdict(self)


@dataclass(frozen=True)
class GcReport:
    """Outcome of :meth:`Store.gc <adapters_store.Store.gc>`.

    :ivar skipped_reason: why nothing was removed (something gc must keep could not be
        read), or ``None``.
    :ivar problems: the bad refs gc worked around (a malformed ref keeps every digest
        written in it).
    """

    removed: list[str]
    kept: int
    freed_bytes: int
    swept_temp: int
    dry_run: bool
    skipped_reason: str | None = None
    problems: list[Problem] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """Return a JSON-serialisable dict."""
        return asdict(self)


@dataclass
class VerifyReport:
    """Outcome of :meth:`Store.verify_report <adapters_store.Store.verify_report>`."""

    problems: list[Problem] = field(default_factory=list)
    #: What is harmless but worth saying: ``unconfirmed-history`` lines (a writer killed between
    #: a history line and its ref update; history and rollback ignore them, and
    #: :meth:`Store.repair_history <adapters_store.Store.repair_history>` settles them).
    warnings: list[Problem] = field(default_factory=list)
    objects: int = 0
    bytes: int = 0
    refs: int = 0
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        """``True`` if no problem was found."""
        return not self.problems

    def to_json(self) -> dict[str, Any]:
        """Return a JSON-serialisable dict."""
        return {
            "ok": self.ok,
            "objects": self.objects,
            "bytes": self.bytes,
            "refs": self.refs,
            "seconds": self.seconds,
            "problems": [p.to_json() for p in self.problems],
            "warnings": [p.to_json() for p in self.warnings],
        }


# --------------------------------------------------------------------------- gc


def _keep_bases(files: ObjectFiles, live: set[str], present: set[str], *, quarantine: bool) -> str | None:
    """Add the base of every live adapter to ``live`` (transitively).

    :return: why the walk stopped early (a live object could not be read), or ``None``.
    """
    queue = [d for d in live if d in present]
    seen: set[str] = set()
    while queue:
        d = queue.pop()
        if d in seen:
            continue
        seen.add(d)
        try:
            data, _st = files.read_checked(Digest(d), quarantine=quarantine)
            if is_json_document(data):
                continue  # a signature: it needs nothing else
            parsed = formats.parse_object(data, source=f"object {d}")
        except (StoreError, OSError) as e:
            return f"kept object {d} could not be read, so its base is unknown: {e}"
        if parsed.kind == KIND_ADAPTER:
            bd = parsed.meta.get("base_digest")
            if isinstance(bd, str) and bd not in live:
                live.add(bd)
                if bd in present:
                    queue.append(bd)
    return None


def _live_set(
    files: ObjectFiles, refs: TaskRefs, present: dict[str, tuple[Path, os.stat_result]], grace: float, prune: bool
) -> tuple[set[str], list[Problem], str | None]:
    """Everything gc keeps except signatures; the bad refs; and why to remove nothing, if so."""
    live, bad, blocked = refs.live_digests()
    problems = [Problem("bad-ref", where, msg) for where, msg in bad]
    if not prune and blocked is None:
        hist, blocked = refs.history_digests()
        live |= hist
    now = time.time()
    live |= {d for d, (_p, st) in present.items() if now - st.st_mtime < grace}
    return live, problems, blocked


def collect_garbage(
    files: ObjectFiles,
    refs: TaskRefs,
    sigs: SignatureLinks,
    *,
    grace_seconds: float,
    prune_history: bool,
    dry_run: bool,
) -> GcReport:
    """Remove unreferenced objects older than ``grace_seconds``; call with the store lock held.

    Kept: objects named by a current ref (a malformed ref keeps every digest written in
    it); objects named in any line of any task history (unless ``prune_history``); objects
    younger than the grace period; transitively, the base of every kept adapter; and the
    signatures linked to every adapter that is kept (or absent).  The signature links of
    the adapters collected are removed first.  If something that must be kept cannot be
    read (a kept adapter, a ref or a history file), nothing is removed.  Also sweeps stale
    temp files.  With ``dry_run`` nothing at all changes: no removal, no sweep, no quarantine.

    :return: what was (or, with ``dry_run``, would be) removed.
    """
    swept = 0 if dry_run else files.sweep_temp()
    present: dict[str, tuple[Path, os.stat_result]] = {}
    for d, p in files.iter_files():
        try:
            present[d] = (p, p.lstat())
        except FileNotFoundError:
            continue
    live, problems, skipped = _live_set(files, refs, present, grace_seconds, prune_history)
    if skipped is None:
        skipped = _keep_bases(files, live, set(present), quarantine=not dry_run)
    dropped = []
    for adapter, linked in sigs.all_links().items():
        if adapter in live or adapter not in present:
            live.update(linked)
        else:
            dropped.append(adapter)
    removed: list[str] = []
    freed = 0
    if skipped is not None:
        log.warning("gc removed nothing: %s", skipped)
    else:
        for adapter in [] if dry_run else dropped:
            sigs.drop_locked(adapter)
        for d, (p, st) in sorted(present.items()):
            if d in live:
                continue
            if not dry_run:
                try:
                    os.unlink(p)
                except FileNotFoundError:
                    continue
                files.forget(d)
                log.info("gc removed %s (%d bytes)", d, st.st_size)
            removed.append(d)
            freed += st.st_size
    return GcReport(
        removed=removed,
        kept=len(present) - len(removed),
        freed_bytes=freed,
        swept_temp=swept,
        dry_run=dry_run,
        skipped_reason=skipped,
        problems=problems,
    )


# --------------------------------------------------------------------------- verify


def _read_objects(
    files: ObjectFiles, rep: VerifyReport, quarantine: bool, strays: list[Path], sig_docs: dict[str, str]
) -> dict[str, ParsedObject]:
    """Read, digest-check and parse every object; return the bases and adapters that parse.

    Entries with an object's name that are not regular files (symbolic links included) are
    read the way every read does, so they are reported as the read path refuses them.
    Signature documents are checked for form and recorded in ``sig_docs`` (digest ->
    the adapter they name).
    """
    rel = files.layout.rel
    parsed_objects: dict[str, ParsedObject] = {}
    for d, p in files.iter_files(strays, regular_only=False):
        rep.objects += 1
        try:
            data, st = files.read_checked(d, quarantine=quarantine)
        except CorruptObject as e:
            rep.problems.append(Problem("corrupt", rel(p), str(e), d))
            continue
        except (StoreError, OSError) as e:
            rep.problems.append(Problem("corrupt", rel(p), f"cannot read: {e}", d))
            continue
        rep.bytes += len(data)
        if st.st_mode & 0o222:
            mode = stat.S_IMODE(st.st_mode)
            rep.problems.append(
                Problem("permissions", rel(p), f"object {d} is writable (mode {mode:o}, expected 444)", d)
            )
        try:
            if is_json_document(data):
                sig_docs[d] = check_signature_document(data, source=f"signature {d}")
                continue
            parsed = formats.parse_object(data, source=f"object {d}", digest=d)
        except InvalidObject as e:
            rep.problems.append(Problem("invalid", rel(p), str(e), d))
            continue
        parsed_objects[d] = parsed
    return parsed_objects


def _validate_objects(files: ObjectFiles, rep: VerifyReport, objs: dict[str, ParsedObject]) -> None:
    """Fully validate every parsed object (an adapter against its base, which must be present)."""
    for d, parsed in objs.items():
        where = files.layout.rel(files.path_of(Digest(d)))
        try:
            if parsed.kind == KIND_BASE:
                formats.validate_base(parsed)
                continue
            bd = parsed.meta.get("base_digest")
            if isinstance(bd, str) and bd in objs and objs[bd].kind == KIND_BASE:
                formats.validate_adapter(parsed, objs[bd])
            elif isinstance(bd, str) and bd in objs:
                rep.problems.append(Problem("missing-base", where, f"adapter {d}: base_digest {bd} is not a base", d))
            else:
                formats.check_adapter_meta(parsed.meta, source=f"object {d}", version=parsed.version)
                rep.problems.append(
                    Problem("missing-base", where, f"adapter {d}: its base {bd} is missing or corrupt", d)
                )
        except (InvalidObject, IncompatibleAdapter) as e:
            rep.problems.append(Problem("invalid", where, str(e), d))


def _verify_refs(refs: TaskRefs, rep: VerifyReport, good: set[str]) -> None:
    """Check that every ref file is well formed and names an intact base or adapter."""
    layout = refs.layout
    try:
        names = sorted(os.listdir(layout.refs))
    except FileNotFoundError:
        names = []
    for name in names:
        p = layout.refs / name
        task = name[:-5] if name.endswith(".json") else None
        try:
            if task is None:
                raise InvalidName(f"not a ref file name: {name!r}")
            validate_task_name(task)
            rec = refs.record(task)
            if rec is None:
                continue  # removed meanwhile
            d = rec["digest"]
            if rec.get("task") not in (None, task):
                raise ValueError(f"names task {rec.get('task')!r}, not {task!r}")
        except (ValueError, KeyError, TypeError, StoreError) as e:
            rep.problems.append(Problem("bad-ref", layout.rel(p), f"malformed ref: {e}"))
            continue
        rep.refs += 1
        if d not in good:
            rep.problems.append(
                Problem(
                    "dangling-ref",
                    layout.rel(p),
                    f"task {task!r} names {d}, which is missing, corrupt or not a base or adapter",
                    d,
                )
            )


def _malformed_lines(rep: VerifyReport, raw: bytes, where: str) -> None:
    """Report every line that does not parse (a torn last line is crash residue, not reported)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        rep.problems.append(Problem("bad-history", where, f"cannot read: {e}"))
        return
    lines = text.splitlines()
    torn = bool(text) and not text.endswith("\n")
    for i, line in enumerate(lines, 1):
        if not line.strip() or (torn and i == len(lines)):
            continue  # a torn last line is dropped by the next append
        try:
            e = json.loads(line)
            if not isinstance(e, dict) or "action" not in e:
                raise ValueError("not a history entry")
        except (ValueError, RecursionError) as err:
            rep.problems.append(Problem("bad-history", f"{where}:{i}", f"malformed line: {err}"))


def _verify_history(refs: TaskRefs, rep: VerifyReport) -> None:
    """Check every history file: each line parses, and each line's change took effect."""
    layout = refs.layout
    try:
        names = sorted(os.listdir(layout.history))
    except FileNotFoundError:
        names = []
    for name in names:
        p = layout.history / name
        where = layout.rel(p)
        try:
            if not name.endswith(".jsonl"):
                raise InvalidName("unexpected file in refs/history")
            task = validate_task_name(name[:-6])
        except InvalidName:
            rep.problems.append(Problem("stray-file", where, "unexpected file in refs/history"))
            continue
        try:
            raw = read_regular(p, MAX_HISTORY_BYTES, what=f"the history of task {task!r}")[0]
            lines = refs.entries(task) or []
        except (OSError, StoreError) as e:
            rep.problems.append(Problem("bad-history", where, f"cannot read: {e}"))
            continue
        _malformed_lines(rep, raw, where)
        for i, e, ok in lines:
            if not ok:
                msg = (
                    f"the {e.get('action')} of {e.get('digest')} never took effect (the writer stopped between "
                    "the history write and the ref update); history and rollback ignore this line, and "
                    "`policylib adapters verify --repair` drops it"
                )
                rep.warnings.append(Problem("unconfirmed-history", f"{where}:{i}", msg, e.get("digest")))


def _verify_signatures(
    sigs: SignatureLinks, rep: VerifyReport, objs: dict[str, ParsedObject], sig_docs: dict[str, str]
) -> None:
    """Check that every signature link joins a present adapter and a signature about it."""
    rel = sigs.layout.rel
    strays: list[Path] = []
    for adapter, linked in sigs.all_links(strays).items():
        d = sigs.dir_of(Digest(adapter))
        if adapter not in objs or objs[adapter].kind != KIND_ADAPTER:
            msg = f"signatures are linked to adapter {adapter}, which is missing, corrupt or not an adapter"
            rep.problems.append(Problem("dangling-signature", rel(d), msg, adapter))
        for sig in linked:
            where = rel(d / sig.hex)
            if sig not in sig_docs:
                msg = f"links signature {sig}, which is missing, corrupt or not a signature document"
                rep.problems.append(Problem("dangling-signature", where, msg, sig))
            elif sig_docs[sig] != adapter:
                msg = f"signature {sig} is about adapter {sig_docs[sig]}, but it is linked to {adapter}"
                rep.problems.append(Problem("bad-signature", where, msg, sig))
    for sp in strays:
        rep.problems.append(Problem("stray-file", rel(sp), "unexpected entry in refs/signatures"))


def verify_store(files: ObjectFiles, refs: TaskRefs, sigs: SignatureLinks, *, quarantine: bool) -> VerifyReport:
    """Check every object, ref, history file and signature link of a store.

    Objects: name well formed, a regular file (never a symbolic link, as on every read),
    size and digest match, full format validation (an adapter against its base, which must
    be present; a signature document's form), read-only permissions.  Refs: well formed,
    naming a present base or adapter.  History: every line parses and took effect.
    Signatures: every link joins a present adapter and a signature about it.

    :param files: the store's objects.
    :param refs: the store's refs.
    :param sigs: the store's signature links.
    :param quarantine: move corrupt objects to ``quarantine/`` (otherwise only report).
    :return: the report.
    """
    t0 = time.perf_counter()
    rep = VerifyReport()
    strays: list[Path] = []
    sig_docs: dict[str, str] = {}
    objs = _read_objects(files, rep, quarantine, strays, sig_docs)
    _validate_objects(files, rep, objs)
    for sp in strays:
        rep.problems.append(Problem("stray-file", files.layout.rel(sp), "unexpected file in the objects directory"))
    _verify_refs(refs, rep, set(objs))
    _verify_history(refs, rep)
    _verify_signatures(sigs, rep, objs, sig_docs)
    rep.seconds = time.perf_counter() - t0
    return rep
