"""Task refs and their history.

``refs/tasks/<task>.json`` holds ``{"task", "digest", "kind", "updated", "change"}``: the
object the task currently names, and the id of the change that set it.
``refs/history/<task>.jsonl`` gets one JSON line per change (``time``, ``task``, ``action``,
``digest``, ``previous``, ``change``, ``after`` and, for rollbacks, ``mode``), appended
before the ref is replaced; a line counts only once the ref update is durable (see
:mod:`adapters_store.history`).  Every change runs under the store lock; the methods named
``*_locked`` expect the caller to hold it.  Ref and history files are read bounded
(:mod:`adapters_store.readers`), never through a symbolic link.
"""

from __future__ import annotations

import json
import logging
import os
import re
import secrets
import time
from pathlib import Path
from typing import Any

from .errors import BadInputFile, BadRef, IncompatibleAdapter, InvalidName, ObjectNotFound, StoreError, UnknownTask
from .formats import KIND_ADAPTER, ParsedObject
from .fsio import atomic_write_bytes
from .history import MAX_HISTORY_BYTES, UNKNOWN_REF, append_line, confirmed_flags, parse_history
from .layout import Layout, sync_dir
from .names import DIGEST_PREFIX, Digest, validate_task_name
from .objects import ObjectFiles
from .readers import read_regular

__all__ = ["TaskRefs", "MAX_REF_BYTES"]

log = logging.getLogger(__name__)

#: Largest ref file read (a real one is about 200 bytes).
MAX_REF_BYTES = 1 << 16
_DIGEST_IN_TEXT = re.compile(rb"sha256:[0-9a-f]{64}")


class TaskRefs:
    """The task refs and histories of one store.

    :param layout: the store's paths.
    :param files: the store's objects (a ref is only set to a verified object).
    :param fsync: fsync files and directories on every write.
    """

    def __init__(self, layout: Layout, files: ObjectFiles, *, fsync: bool) -> None:
        self.layout = layout
        self.files = files
        self.fsync = fsync

    def ref_path(self, task: str) -> Path:
        """Return the ref file of ``task``.

        :raises InvalidName: bad task name.
        """
        return self.layout.refs / f"{validate_task_name(task)}.json"

    def hist_path(self, task: str) -> Path:
        """Return the history file of ``task``.

        :raises InvalidName: bad task name.
        """
        return self.layout.history / f"{validate_task_name(task)}.jsonl"

    # ------------------------------------------------------------------ reading

    def _read(self, p: Path, limit: int, what: str) -> bytes | None:
        """Read a ref or history file (bounded); ``None`` if it does not exist.

        :raises StoreError: the entry is not a regular file, too large, or unreadable.
        """
        try:
            return read_regular(p, limit, what="the file")[0]
        except FileNotFoundError:
            return None
        except BadInputFile as e:
            raise BadRef(f"{what} at {p} cannot be used: {e.reason}") from None
        except OSError as e:
            raise BadRef(f"cannot read {what} at {p}: {e.strerror or e}") from None

    def record(self, task: str) -> dict[str, Any] | None:
        """Return the ref record of ``task`` (its ``digest`` a :class:`Digest`), or ``None``.

        :raises InvalidName: bad task name.
        :raises StoreError: the ref file cannot be read or is malformed.
        """
        p = self.ref_path(task)
        raw = self._read(p, MAX_REF_BYTES, f"the ref of task {task!r}")
        if raw is None:
            return None
        try:
            obj = json.loads(raw)
            return {**obj, "digest": Digest(obj["digest"])}
        except (ValueError, KeyError, TypeError, RecursionError, InvalidName) as e:
            raise BadRef(f"ref of task {task!r} at {p} is malformed: {e}") from None

    def ref(self, task: str) -> Digest | None:
        """Return the digest ``task`` points at, or ``None``.

        :raises InvalidName: bad task name.
        :raises StoreError: the ref file cannot be read or is malformed.
        """
        rec = self.record(task)
        return rec["digest"] if rec is not None else None

    def _ref_names(self) -> list[str]:
        try:
            names = sorted(os.listdir(self.layout.refs))
        except FileNotFoundError:
            return []
        out = []
        for name in names:
            if name.endswith(".json"):
                try:
                    out.append(validate_task_name(name[:-5]))
                except InvalidName:
                    continue
        return out

    def refs(self) -> dict[str, str]:
        """Return all task refs as ``{task: digest}``, sorted by task.

        A ref file that cannot be read or is malformed is left out (with a warning);
        :meth:`Store.verify <adapters_store.Store.verify>` reports it.
        """
        out: dict[str, str] = {}
        for task in self._ref_names():
            try:
                d = self.ref(task)
            except StoreError as e:
                log.warning("skipping a bad ref: %s", e)
                continue
            if d is not None:
                out[task] = str(d)
        return out

    def live_digests(self) -> tuple[set[str], list[tuple[str, str]], str | None]:
        """Return what the refs keep alive, for gc.

        :return: the digests named by the refs (a malformed but readable ref keeps every
            digest written in it), ``(path, message)`` of each bad ref, and why gc must
            remove nothing (a ref that cannot be read at all), or ``None``.
        """
        live: set[str] = set()
        bad: list[tuple[str, str]] = []
        for task in self._ref_names():
            try:
                d = self.ref(task)
            except StoreError as e:
                p = self.ref_path(task)
                bad.append((self.layout.rel(p), str(e)))
                try:
                    raw = read_regular(p, MAX_REF_BYTES)[0]
                except (OSError, StoreError) as err:
                    return live, bad, f"the ref file {p} cannot be read, so what it names is unknown: {err}"
                live |= {m.decode() for m in _DIGEST_IN_TEXT.findall(raw)}
                continue
            if d is not None:
                live.add(str(d))
        return live, bad, None

    def _ref_state(self, task: str) -> Any:
        try:
            return self.record(task)
        except StoreError:
            return UNKNOWN_REF

    def entries(self, task: str) -> list[tuple[int, dict[str, Any], bool]] | None:
        """Return every history line of ``task`` as ``(line number, entry, confirmed)``.

        :return: ``None`` if the task has no history file.
        :raises StoreError: the history file cannot be read.
        """
        p = self.hist_path(task)
        ref = self._ref_state(task)  # the ref first: a change that lands after it is not confirmed yet
        raw = self._read(p, MAX_HISTORY_BYTES, f"the history of task {task!r}")
        if raw is None:
            return None
        lines = parse_history(raw, str(p))
        flags = confirmed_flags([e for _i, e in lines], ref)
        return [(i, e, ok) for (i, e), ok in zip(lines, flags, strict=True)]

    def history(self, task: str) -> list[dict[str, Any]]:
        """Return the task's history, oldest first.

        Malformed lines, and lines whose change never took effect (see
        :mod:`adapters_store.history`), are left out.

        :raises UnknownTask: the task has neither a ref nor a history.
        :raises StoreError: the history file cannot be read.
        """
        lines = self.entries(task)
        if lines is None:
            if self._ref_state(task) is None:
                raise UnknownTask(f"unknown task {task!r}: no ref or history in store {self.layout.root}") from None
            return []
        return [e for _i, e, ok in lines if ok]

    def history_tasks(self) -> list[str]:
        """The tasks that have a history file (well-named ones), sorted."""
        try:
            names = os.listdir(self.layout.history)
        except FileNotFoundError:
            return []
        out = []
        for name in names:
            if not name.endswith(".jsonl"):
                continue
            try:
                out.append(validate_task_name(name[:-6]))
            except InvalidName:
                continue
        return sorted(out)

    def history_digests(self) -> tuple[set[str], str | None]:
        """Return every digest named (as new or previous value) in any line of any history.

        :return: the digests, and why gc must remove nothing (a history file that cannot
            be read), or ``None``.
        """
        out: set[str] = set()
        try:
            names = os.listdir(self.layout.history)
        except FileNotFoundError:
            return out, None
        for name in names:
            if not name.endswith(".jsonl"):
                continue
            p = self.layout.history / name
            try:
                raw = self._read(p, MAX_HISTORY_BYTES, "a history file") or b""
            except StoreError as e:
                return out, f"{e}; what it names is unknown"
            for _i, e in parse_history(raw, str(p), warn=False):
                for k in ("digest", "previous"):
                    if isinstance(e.get(k), str):
                        out.add(e[k])
        return out, None

    # ------------------------------------------------------------------ rollback targets

    @staticmethod
    def _undo(stack: list[str | None]) -> str | None:
        if stack:
            stack.pop()
        while stack and stack[-1] is None:
            stack.pop()
        return stack[-1] if stack else None

    def _lineage(self, task: str) -> list[str | None]:
        """Return the versions the task had, oldest first, with undone ones taken off."""
        stack: list[str | None] = []
        for e in self.history(task):
            a, d = e.get("action"), e.get("digest")
            if a == "rollback" and e.get("mode") == "undo":
                self._undo(stack)
                if (stack[-1] if stack else None) != d:
                    stack.append(d)
            elif a in ("set", "rollback", "remove"):
                d = None if a == "remove" else d
                if not stack or stack[-1] != d:
                    stack.append(d)
        cur = self._ref_state(task)
        if cur is UNKNOWN_REF:
            return stack
        cur_s = str(cur["digest"]) if cur is not None else None
        if (stack[-1] if stack else None) != cur_s:
            stack.append(cur_s)  # ref changed without a history line (written by hand or another tool)
        return stack

    def rollback_target(self, task: str, to: str | None) -> tuple[Digest, str]:
        """Return the digest a rollback of ``task`` goes to, and the rollback mode.

        :param task: the task.
        :param to: a digest (or unique prefix) from the task's history, or ``None`` to undo
            the latest change.
        :return: ``(digest, "undo")`` or ``(digest, "to")``.
        :raises UnknownTask: no history for the task.
        :raises StoreError: nothing earlier to roll back to.
        :raises ObjectNotFound: ``to`` is not (or not uniquely) in the history.
        """
        if to is None:
            target = self._undo(self._lineage(task))
            if target is None:
                raise StoreError(f"task {task!r} has no earlier version to roll back to")
            return Digest(target), "undo"
        known = {x for e in self.history(task) for x in (e.get("digest"), e.get("previous")) if x}
        t = str(to).strip().lower()
        if t.startswith(DIGEST_PREFIX) and len(t) < len(DIGEST_PREFIX) + 64:
            cands = sorted(k for k in known if k.startswith(t))
            if len(cands) != 1:
                raise ObjectNotFound(
                    f"{to!r} matches {len(cands)} digests in the history of task {task!r}; need exactly one"
                )
            t = cands[0]
        target = Digest(t)
        if target not in known:
            raise ObjectNotFound(f"{target} is not in the history of task {task!r}")
        return target, "to"

    # ------------------------------------------------------------------ writing (store lock held)

    def _current_locked(self, task: str) -> dict[str, Any] | None:
        """The ref record before a change; a malformed ref is replaced (with a warning)."""
        try:
            return self.record(task)
        except StoreError as e:
            log.warning("replacing a bad ref: %s", e)
            return None

    def set_locked(
        self, task: str, digest: Digest, *, action: str, mode: str | None = None, verified: ParsedObject | None = None
    ) -> Digest | None:
        """Point ``task`` at ``digest`` after a verified read of it; append the history line first.

        ``verified``: the object ``digest`` names, validated and made visible under this lock hold
        (what publishing passes); it is not read back.

        :return: the previous digest, or ``None``.
        :raises ObjectNotFound: no such object.
        :raises CorruptObject: the object fails verification.
        :raises InvalidObject: the object is a signature, not a base or an adapter.
        :raises IncompatibleAdapter: the adapter's base is missing.
        """
        parsed = verified if verified is not None else self.files.parsed(digest)[0]
        if parsed.kind == KIND_ADAPTER:
            bd = Digest(parsed.meta["base_digest"])
            if not self.files.has(bd):
                raise IncompatibleAdapter(
                    f"cannot point task {task!r} at adapter {digest}: its base {bd} is not in the store"
                )
        cur = self._current_locked(task)
        previous = cur["digest"] if cur is not None else None
        entry: dict[str, Any] = {
            "time": time.time(),
            "task": task,
            "action": action,
            "digest": str(digest),
            "previous": str(previous) if previous else None,
            "change": secrets.token_hex(8),
            "after": cur.get("change") if cur is not None else None,
        }
        if mode is not None:
            entry["mode"] = mode
        self.append_history(task, entry, cur)
        body = {"task": task, "digest": str(digest), "kind": parsed.kind, "updated": entry["time"]}
        body["change"] = entry["change"]
        self._write_ref(task, (json.dumps(body, sort_keys=True) + "\n").encode())
        log.info("task %s -> %s (%s; was %s)", task, digest, action, previous)
        return previous

    def _write_ref(self, task: str, body: bytes) -> None:
        # The temp file goes to tmp/ (not beside the ref), so a killed writer's leftover is
        # swept with the other temp files and refs/tasks/ holds only ref files.
        tmp = self.files.write_temp(body, what="ref", mode=0o644)
        try:
            os.replace(tmp, self.ref_path(task))
        except BaseException:
            self.files.discard(tmp)
            raise
        sync_dir(self.layout.refs, self.fsync)

    def remove_locked(self, task: str) -> Digest:
        """Remove the ref of ``task`` (its history is kept).

        :return: the digest it pointed at.
        :raises UnknownTask: the task has no ref.
        """
        cur = self.record(task)
        if cur is None:
            raise UnknownTask(f"unknown task {task!r}: no ref in store {self.layout.root}")
        prev = cur["digest"]
        entry = {
            "time": time.time(),
            "task": task,
            "action": "remove",
            "digest": None,
            "previous": str(prev),
            "change": secrets.token_hex(8),
            "after": cur.get("change"),
        }
        self.append_history(task, entry, cur)
        os.unlink(self.ref_path(task))
        sync_dir(self.layout.refs, self.fsync)
        log.info("removed ref of task %s (was %s)", task, prev)
        return prev

    def append_history(self, task: str, entry: dict[str, Any], current: dict[str, Any] | None) -> None:
        """Append one line to the task's history (see :func:`adapters_store.history.append_line`).

        :param current: the task's ref record now (before the change), which judges the last line.
        """
        if append_line(self.hist_path(task), entry, current, fsync=self.fsync):
            sync_dir(self.layout.history, self.fsync)

    def settle_history_locked(self, task: str) -> int:
        """Drop the history lines of ``task`` whose change never took effect, as its ref's durable
        state judges them (:func:`adapters_store.history.confirmed_flags`): what a writer killed
        between a history line and its ref update left. The file is replaced atomically.

        :return: how many lines were dropped (0: nothing to settle, or the ref cannot be read).
        :raises StoreError: the history file cannot be read.
        :raises OSError: the new file cannot be written (the old one is then unchanged).
        """
        lines = self.entries(task)
        drop = {i for i, _e, ok in lines or () if not ok}
        if not drop:
            return 0
        p = self.hist_path(task)
        raw = self._read(p, MAX_HISTORY_BYTES, f"the history of task {task!r}") or b""
        text = raw.decode("utf-8", errors="replace").splitlines(keepends=True)  # numbered as parse_history does
        kept = "".join(line for n, line in enumerate(text, 1) if n not in drop)
        atomic_write_bytes(p, kept.encode("utf-8"), fsync=self.fsync)
        log.warning(
            "settled the history of task %s: dropped %d line(s) whose change never took effect", task, len(drop)
        )
        return len(drop)
