"""Directory layout of a store, its location, and the store lock.

Layout under the store root::

    store.json                    layout version ({"layout": 1})
    objects/sha256/ab/cdef...     immutable objects, named by their SHA-256, mode 0o444
    tmp/                          temp files of in-flight writes (<what>_<pid>_<rand>_<host>.tmp)
    quarantine/                   objects that failed verification, with a .reason file
    refs/tasks/<task>.json        current digest of each task
    refs/history/<task>.jsonl     append-only log of ref changes
    refs/signatures/<a>/<s>       empty file: signature object <s> is linked to adapter <a> (hex digests)
    locks/refs.lock               lock taken for ref updates, object publication and gc
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from filelock import FileLock, Timeout

from .errors import LockTimeout, StoreError
from .fsio import atomic_write_bytes, fsync_dir
from .readers import read_regular

__all__ = ["ENV_VAR", "LAYOUT_VERSION", "Layout", "StoreLock", "default_root", "open_layout", "sync_dir"]

log = logging.getLogger(__name__)

ENV_VAR = "POLICYLIB_STORE"
LAYOUT_VERSION = 1
_MAX_MARKER_BYTES = 1 << 16


def default_root() -> Path:
    """Return the default store root.

    ``$POLICYLIB_STORE`` if set and non-empty, else
    ``platformdirs.user_data_dir("policylib") / "store"``.
    """
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_data_dir("policylib")) / "store"


def sync_dir(path: Path, enabled: bool) -> None:
    """fsync the directory ``path`` if ``enabled`` (a store opened with ``fsync=True``)."""
    if enabled:
        fsync_dir(path)


@dataclass(frozen=True)
class Layout:
    """The paths of a store rooted at ``root``."""

    root: Path

    @property
    def marker(self) -> Path:
        """``store.json``: the layout version."""
        return self.root / "store.json"

    @property
    def objects(self) -> Path:
        """``objects/sha256``: the fan-out directories of the objects."""
        return self.root / "objects" / "sha256"

    @property
    def tmp(self) -> Path:
        """``tmp``: temp files of in-flight writes."""
        return self.root / "tmp"

    @property
    def quarantine(self) -> Path:
        """``quarantine``: objects that failed verification."""
        return self.root / "quarantine"

    @property
    def refs(self) -> Path:
        """``refs/tasks``: one ref file per task."""
        return self.root / "refs" / "tasks"

    @property
    def history(self) -> Path:
        """``refs/history``: one history file per task."""
        return self.root / "refs" / "history"

    @property
    def signatures(self) -> Path:
        """``refs/signatures``: one directory of signature links per signed adapter."""
        return self.root / "refs" / "signatures"

    @property
    def locks(self) -> Path:
        """``locks``: the store lock file."""
        return self.root / "locks"

    def rel(self, p: Path) -> str:
        """Return ``p`` relative to the root (as given if it lies outside)."""
        try:
            return str(p.relative_to(self.root))
        except ValueError:
            return str(p)


def open_layout(layout: Layout, *, create: bool, fsync: bool, read_only: bool = False) -> None:
    """Check the layout marker and create the directories (and the marker) as needed.

    A store that exists but is not writable is opened read-only.

    :param layout: the store's paths.
    :param create: create a missing store.
    :param fsync: fsync the marker when creating it.
    :param read_only: only check the marker: create nothing (and never a missing store).
    :raises StoreError: unreadable marker, unsupported layout, missing store without
        ``create``, or a store that cannot be created.
    """
    marker = layout.marker
    if marker.exists():
        try:
            version = json.loads(read_regular(marker, _MAX_MARKER_BYTES, what="the store marker")[0]).get("layout")
        except (OSError, ValueError, AttributeError) as e:
            raise StoreError(f"cannot read store marker {marker}: {e}") from None
        if version != LAYOUT_VERSION:
            raise StoreError(f"store at {layout.root} has layout {version!r}; this version supports {LAYOUT_VERSION}")
    elif not create or read_only:
        raise StoreError(f"no store at {layout.root} (missing store.json)")
    if layout.root.exists() and not layout.root.is_dir():
        raise StoreError(f"store root {layout.root} exists and is not a directory")
    if read_only:
        return
    try:
        for d in (layout.objects, layout.tmp, layout.quarantine, layout.refs, layout.history, layout.locks):
            d.mkdir(parents=True, exist_ok=True)
        if not marker.exists():
            body = json.dumps({"layout": LAYOUT_VERSION}).encode() + b"\n"
            atomic_write_bytes(marker, body, mode=0o644, fsync=fsync)
    except OSError as e:
        if not marker.exists():
            raise StoreError(f"cannot create store at {layout.root}: {e.strerror or e}") from None
        log.debug("store %s is not writable: %s", layout.root, e)


class StoreLock:
    """The store lock (``locks/refs.lock``), taken for ref updates, publication, quarantine and gc.

    :param layout: the store's paths.
    :param timeout: seconds to wait before :class:`~adapters_store.errors.LockTimeout`.
    """

    def __init__(self, layout: Layout, timeout: float) -> None:
        self.timeout = timeout
        self._lock = FileLock(str(layout.locks / "refs.lock"), timeout=timeout)

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """Hold the lock for the ``with`` block (re-entrant within one process).

        :raises LockTimeout: the lock was not acquired within the timeout.
        """
        try:
            self._lock.acquire()
        except Timeout:
            raise LockTimeout(
                f"timed out after {self.timeout:g}s waiting for the store lock {self._lock.lock_file} "
                "(another process is holding it)"
            ) from None
        try:
            yield
        finally:
            self._lock.release()
