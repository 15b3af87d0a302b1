"""The object files of a store: temp files, immutable objects, verified reads, quarantine.

Objects live at ``objects/sha256/<2 hex>/<62 hex>``, read-only.  A write goes to a temp
file in ``tmp/`` named ``<what>_<pid>_<random>_<host>.tmp`` (so a dead writer's leftovers
can be recognised and swept), is fsynced, and is renamed into place under the store lock.
Every read is bounded (:mod:`adapters_store.readers`: a regular file of at most
:data:`MAX_OBJECT_BYTES`, never a symbolic link, FIFO, directory or device) and checks the
size and the digest; a mismatch, or an entry that is not a regular file, moves the entry to
``quarantine/``.  Objects are safetensors files, or JSON signature documents
(:mod:`adapters_store.signatures`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import socket
import stat
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from . import formats
from .errors import (
    BadInputFile,
    CorruptObject,
    IncompatibleAdapter,
    InvalidName,
    InvalidObject,
    ObjectNotFound,
    StoreError,
)
from .formats import KIND_BASE, KIND_SIGNATURE, ParsedObject
from .fsio import atomic_write_text
from .layout import Layout, StoreLock, sync_dir
from .names import DIGEST_PREFIX, MIN_PREFIX_HEX, Digest, digest_of, digest_prefix
from .readers import MAX_OBJECT_BYTES, open_regular, read_regular
from .safetensors_header import is_json_document

__all__ = ["ObjectFiles", "ObjectInfo", "MAX_OBJECT_BYTES", "TMP_MAX_AGE_SECONDS", "MIN_PREFIX_HEX"]

log = logging.getLogger(__name__)

#: Temp files older than this are swept even if their writer's PID is alive.
TMP_MAX_AGE_SECONDS = 3600.0
_HOST = socket.gethostname().replace(os.sep, "-") or "localhost"
_HEX = frozenset("0123456789abcdef")


@dataclass(frozen=True)
class ObjectInfo:
    """Description of a stored object (from a verified read).

    :ivar meta: the object's meta, as stored.
    :ivar tensors: tensor name -> shape.
    :ivar lora_config: an adapter's ``{"r", "lora_alpha", "target_modules"}`` (either
        format version), ``None`` for a base.
    """

    digest: Digest
    kind: str
    size: int
    meta: dict[str, Any]
    tensors: dict[str, tuple[int, ...]]
    base_digest: str | None
    mtime: float
    path: Path
    lora_config: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        """Return a JSON-serialisable dict."""
        d = asdict(self)
        d["path"] = str(self.path)
        d["tensors"] = {k: list(v) for k, v in self.tensors.items()}
        return d


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def _check_bytes(data: bytes, digest: Digest, st_size: int) -> str | None:
    """Return why ``data`` (read from a file of ``st_size`` bytes) is not object ``digest``, or ``None``."""
    if len(data) != st_size:
        return f"size check failed: read {len(data)} bytes but the file has {st_size}"
    got = digest_of(data)
    if got == digest:
        return None
    if not is_json_document(data):  # a safetensors object: its header declares its size
        try:
            formats.read_header(data)
        except InvalidObject as e:
            return f"size check failed: {e}"
    return f"digest mismatch: content hashes to {got}"


class ObjectFiles:
    """Reads and writes the object files of one store.

    :param layout: the store's paths.
    :param lock: the store lock (taken to publish and to quarantine).
    :param fsync: fsync files and directories on every write.
    :param tmp_max_age: temp files older than this are stale whoever wrote them.
    """

    def __init__(self, layout: Layout, lock: StoreLock, *, fsync: bool, tmp_max_age: float) -> None:
        self.layout = layout
        self.lock = lock
        self.fsync = fsync
        self.tmp_max_age = tmp_max_age
        #: Opened read-only (:class:`~adapters_store.store.Store` ``read_only``): nothing is quarantined.
        self.read_only = False
        self._meta_cache: dict[str, dict[str, Any]] = {}

    # ------------------------------------------------------------------ temp files

    def write_temp(self, data: bytes | memoryview, *, what: str, mode: int) -> Path:
        """Write ``data`` to a new (fsynced) temp file in ``tmp/`` with permissions ``mode``.

        :param data: the content.
        :param what: a short label that starts the file name (``obj``, ``ref``).
        :param mode: permission bits of the file.
        :return: the temp file's path.
        """
        path = self.layout.tmp / f"{what}_{os.getpid()}_{secrets.token_hex(6)}_{_HOST}.tmp"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o600)
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            if self.fsync:
                os.fsync(fd)
            os.fchmod(fd, mode)
        except BaseException:
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(path)
            raise
        os.close(fd)
        return path

    def sweep_temp(self, *, max_age: float | None = None) -> int:
        """Remove stale temp files and return how many were removed.

        A temp file is stale if its writer's PID is dead (for files written on
        this host), or if it is older than ``max_age`` (default
        ``tmp_max_age``).  A live writer's recent temp file is never touched.
        """
        max_age = self.tmp_max_age if max_age is None else max_age
        removed = 0
        now = time.time()
        try:
            entries = list(os.scandir(self.layout.tmp))
        except OSError:
            return 0
        for e in entries:
            try:
                st = e.stat(follow_symlinks=False)
            except OSError:
                continue
            stale = now - st.st_mtime > max_age
            if not stale:
                parts = e.name[:-4].split("_", 3) if e.name.endswith(".tmp") else []
                if len(parts) == 4 and parts[1].isdigit() and parts[3] == _HOST:
                    stale = not _pid_alive(int(parts[1]))
            if stale:
                try:
                    os.unlink(e.path)
                    removed += 1
                    log.info("swept stale temp file %s", e.path)
                except OSError:
                    pass
        return removed

    # ------------------------------------------------------------------ names and listing

    def path_of(self, digest: Digest) -> Path:
        """Return where object ``digest`` lives (whether or not it is there)."""
        h = digest.hex
        return self.layout.objects / h[:2] / h[2:]

    def has(self, digest: str) -> bool:
        """Return ``True`` if the object is present as a regular file (not verified)."""
        try:
            return stat.S_ISREG(os.lstat(self.path_of(Digest(digest))).st_mode)
        except OSError:
            return False

    def iter_files(
        self, strays: list[Path] | None = None, *, regular_only: bool = True
    ) -> Iterator[tuple[Digest, Path]]:
        """Yield ``(digest, path)`` of every object file, sorted by digest.

        :param strays: if given, files and directories that are not objects are appended to it.
        :param regular_only: yield only regular files; with ``False`` an entry with an object's
            name is yielded whatever it is (a symbolic link, a FIFO, a directory), so that
            :meth:`read_checked` can refuse it.
        """
        try:
            fans = sorted(os.scandir(self.layout.objects), key=lambda e: e.name)
        except FileNotFoundError:
            return
        for fan in fans:
            if not (fan.is_dir(follow_symlinks=False) and len(fan.name) == 2 and set(fan.name) <= _HEX):
                if strays is not None:
                    strays.append(Path(fan.path))
                continue
            for e in sorted(os.scandir(fan.path), key=lambda e: e.name):
                name = fan.name + e.name
                if len(name) == 64 and set(e.name) <= _HEX and (not regular_only or e.is_file(follow_symlinks=False)):
                    yield Digest(DIGEST_PREFIX + name), Path(e.path)
                elif strays is not None:
                    strays.append(Path(e.path))

    def match_prefix(self, text: str) -> Digest:
        """Return the one object whose digest starts with ``text`` (:func:`~adapters_store.names.digest_prefix`).

        :raises InvalidName: malformed, too short, or ambiguous prefix.
        :raises ObjectNotFound: no object matches.
        """
        h = digest_prefix(text)
        if h is None:
            raise InvalidName(
                f"invalid digest {text!r}: expected 'sha256:' followed by 64 (or at least "
                f"{MIN_PREFIX_HEX}) hex characters"
            )
        if len(h) == 64:
            d = Digest(DIGEST_PREFIX + h)
            if not self.has(d):
                raise ObjectNotFound(f"object {d} not found in store {self.layout.root}")
            return d
        try:
            matches = sorted(n for n in os.listdir(self.layout.objects / h[:2]) if n.startswith(h[2:]) and len(n) == 62)
        except FileNotFoundError:
            matches = []
        if not matches:
            raise ObjectNotFound(f"no object matching {text!r} in store {self.layout.root}")
        if len(matches) > 1:
            raise InvalidName(f"digest prefix {text!r} is ambiguous ({len(matches)} objects match)")
        return Digest(DIGEST_PREFIX + h[:2] + matches[0])

    @staticmethod
    def peek_kind(p: Path) -> str | None:
        """Return the kind object file ``p`` declares (unverified), or ``None`` if unreadable.

        Only a regular file is opened (without following links or blocking); only its
        header is read.
        """
        try:
            fd, _st = open_regular(p, MAX_OBJECT_BYTES)
        except (OSError, StoreError):
            return None
        try:
            with os.fdopen(fd, "rb") as f:
                head = f.read(8)
                if is_json_document(head):
                    return KIND_SIGNATURE
                if len(head) != 8:
                    return None
                n = int.from_bytes(head, "little")
                if n > formats.MAX_HEADER_BYTES:
                    return None
                hdr = json.loads(f.read(n))
            kind = hdr.get("__metadata__", {}).get(formats.KIND_KEY)
            return kind if kind in formats.KINDS else None
        except (OSError, ValueError, AttributeError, RecursionError):
            return None

    # ------------------------------------------------------------------ reading

    def _read_entry(self, digest: Digest, p: Path) -> tuple[bytes | None, os.stat_result | None, str | None]:
        """Read the entry at ``p`` (bounded); return ``(data, stat, None)`` or ``(None, stat, why refused)``."""
        try:
            fan = os.lstat(p.parent)
        except FileNotFoundError:
            raise ObjectNotFound(f"object {digest} not found in store {self.layout.root}") from None
        if not stat.S_ISDIR(fan.st_mode):
            return None, None, f"its directory {p.parent.name}/ is not a plain directory (a symbolic link?)"
        try:
            data, st = read_regular(p, MAX_OBJECT_BYTES, what="the entry")
        except FileNotFoundError:
            raise ObjectNotFound(f"object {digest} not found in store {self.layout.root}") from None
        except BadInputFile as e:
            return None, e.stat, e.reason
        except OSError as e:
            raise StoreError(f"cannot read object {digest} at {p}: {e.strerror or e}") from None
        return data, st, None

    def read_checked(self, digest: Digest, *, quarantine: bool = True) -> tuple[bytes, os.stat_result]:
        """Read an object (bounded, see :mod:`adapters_store.readers`) and check its size and digest.

        :param digest: the object.
        :param quarantine: move a corrupt entry (or one that is not a regular file) to ``quarantine/``.
        :return: the bytes and the file's stat.
        :raises ObjectNotFound: no such object.
        :raises CorruptObject: the bytes do not match, or the entry is not a regular file of
            at most :data:`MAX_OBJECT_BYTES` (a symbolic link, FIFO, directory or device).
        :raises StoreError: the file cannot be read (permissions, I/O).
        """
        p = self.path_of(digest)
        data, st, problem = self._read_entry(digest, p)
        if data is not None and st is not None:
            problem = _check_bytes(data, digest, st.st_size)
            if problem is None:
                return data, st
        moved = None
        if quarantine and not self.read_only and st is not None:
            moved = self.quarantine(p, digest, st, str(problem))
        msg = f"corrupt object {digest} at {p}: {problem}"
        msg += f"; moved to {moved}" if moved else ""
        raise CorruptObject(msg, digest=digest, path=str(p), quarantined_to=str(moved) if moved else None)

    def quarantine(self, p: Path, digest: Digest, st: os.stat_result, reason: str) -> Path | None:
        """Move a bad object out of ``objects/``; return where it went, or ``None``.

        Nothing is moved if the file was replaced (by a good copy) since ``st`` was taken.
        """
        dest = self.layout.quarantine / f"{digest.hex}.{int(time.time())}.{os.getpid()}.{secrets.token_hex(3)}"
        try:
            with self.lock.held():
                try:
                    cur = os.lstat(p)
                except FileNotFoundError:
                    return None  # already moved by someone else
                if (cur.st_ino, cur.st_dev) != (st.st_ino, st.st_dev):
                    return None  # replaced by a good copy meanwhile
                self.layout.quarantine.mkdir(parents=True, exist_ok=True)
                os.rename(p, dest)
                sync_dir(p.parent, self.fsync)
                note = {"digest": digest, "reason": reason, "time": time.time(), "from": self.layout.rel(p)}
                with contextlib.suppress(OSError):
                    atomic_write_text(dest.parent / (dest.name + ".reason"), json.dumps(note) + "\n", fsync=self.fsync)
        except (OSError, StoreError) as e:
            log.error("could not quarantine corrupt object %s (%s): %s", digest, reason, e)
            return None
        self.forget(digest)
        log.warning("quarantined corrupt object %s -> %s: %s", digest, dest, reason)
        return dest

    def parsed(self, digest: Digest) -> tuple[ParsedObject, bytes, os.stat_result]:
        """Read (verified) and parse a base or an adapter.

        :raises ObjectNotFound: no such object.
        :raises CorruptObject: the bytes do not match, or they do not parse.
        :raises InvalidObject: the object is a signature document.
        """
        data, st = self.read_checked(digest)
        if is_json_document(data):
            raise InvalidObject(f"object {digest} is a signature document, not a base or an adapter")
        try:
            parsed = formats.parse_object(data, source=f"object {digest}", digest=digest)
        except InvalidObject as e:
            raise CorruptObject(f"object {digest} verifies but does not parse: {e}", digest=digest) from None
        return parsed, data, st

    def base_meta(self, base_digest: str, where: str = "") -> dict[str, Any]:
        """Return the meta of a stored base (cached).

        :param base_digest: the adapter's ``base_digest``.
        :param where: error message prefix.
        :raises IncompatibleAdapter: the base is missing, corrupt, or not a base.
        """
        bd = Digest(base_digest)
        cached = self._meta_cache.get(bd)
        if cached is not None and self.has(bd):
            return cached
        try:
            parsed, _data, _st = self.parsed(bd)
        except ObjectNotFound:
            raise IncompatibleAdapter(
                f"{where}base {bd} of this adapter is not in the store {self.layout.root}; add the base first "
                "(policylib add-base) or pass it as base="
            ) from None
        except CorruptObject as e:
            raise IncompatibleAdapter(f"{where}base {bd} of this adapter is corrupt: {e}") from None
        except InvalidObject as e:
            raise IncompatibleAdapter(f"{where}base_digest {bd} does not name a base: {e}") from None
        if parsed.kind != KIND_BASE:
            raise IncompatibleAdapter(f"{where}base_digest {bd} names a {parsed.kind!r}, not a base")
        self._meta_cache[bd] = parsed.meta
        return parsed.meta

    def forget(self, digest: str) -> None:
        """Drop any cached meta of ``digest`` (after it was removed or quarantined)."""
        self._meta_cache.pop(digest, None)

    # ------------------------------------------------------------------ writing

    def stage(self, data: bytes, digest: Digest) -> Path | None:
        """Write ``data`` to a read-only temp file, unless object ``digest`` already exists.

        :return: the temp file for :meth:`commit_locked`, or ``None``.
        """
        return None if os.path.lexists(self.path_of(digest)) else self.write_temp(data, what="obj", mode=0o444)

    def _existing_ok(self, dest: Path, digest: Digest) -> bool:
        try:
            self.read_checked(digest)
        except ObjectNotFound:
            return False
        except CorruptObject as e:
            log.warning("replacing corrupt copy of %s: %s", digest, e)
            if os.path.lexists(dest):  # could not quarantine (e.g. lock trouble): remove by hand
                try:
                    os.unlink(dest)
                except FileNotFoundError:
                    pass
                except OSError as err:
                    raise CorruptObject(
                        f"{e}; the entry cannot be replaced ({err.strerror or err}): move it out of the store",
                        digest=digest,
                        path=str(dest),
                    ) from None
            return False
        self.touch(digest)
        return True

    def commit_locked(self, data: bytes, digest: Digest, staged: Path | None) -> tuple[bool, Path | None]:
        """Make object ``digest`` visible; call with the store lock held.

        A present, intact copy is kept (and its mtime refreshed); otherwise the staged temp
        file (written now if ``staged`` is ``None``) is renamed into place.

        :return: whether the object existed already, and the temp file still to remove
            (``None`` once it was renamed).
        """
        dest = self.path_of(digest)
        if os.path.lexists(dest) and self._existing_ok(dest, digest):
            return True, staged
        if staged is None:
            staged = self.write_temp(data, what="obj", mode=0o444)
        fan = dest.parent
        if not fan.is_dir():
            fan.mkdir(parents=True, exist_ok=True)
            sync_dir(fan.parent, self.fsync)
        os.rename(staged, dest)
        sync_dir(fan, self.fsync)
        log.debug("stored %s (%d bytes)", digest, len(data))
        return False, None

    def touch(self, digest: str) -> None:
        """Refresh an object's mtime (so a concurrent gc keeps it); a missing file is ignored."""
        with contextlib.suppress(OSError):
            os.utime(self.path_of(Digest(digest)))

    @staticmethod
    def discard(tmp: Path | None) -> None:
        """Remove a temp file left over by a write that did not complete."""
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
