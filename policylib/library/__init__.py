"""The shipped policy library: a store directory in the package plus a listing.

``policylib/library/data/store/`` is an :mod:`adapters_store` store holding the trained
base and the deployable (actor-only) adapters; ``policylib/library/data/library.json``
lists every task with its measured success and whether it reached the success bar.

- :func:`read_listing` reads a listing; :func:`open_library` gives a usable
  :class:`adapters_store.Store` holding the shipped library.
- :mod:`policylib.library.seed` copies a library into a store (what ``policylib serve``
  does with the default store on a fresh robot).
- :mod:`policylib.library.build` makes a library from run directories
  (``policylib library build``).
- :mod:`policylib.library.placeholder` writes a library of random, untrained adapters.

The package directory is never written to when a library is used: the shipped store is
only read, file by file, and every object is verified against its digest on the way out.
Importing this package loads neither torch nor zenoh.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import weakref
from pathlib import Path
from typing import Any

from adapters_store import Store
from policylib.errors import AdapterError

__all__ = ["LIBRARY_DIR", "LISTING_FILE", "listing_path", "read_listing", "open_library"]

#: The shipped library: ``store/`` and ``library.json``.
LIBRARY_DIR = Path(__file__).parent / "data"
#: File name of a library's listing.
LISTING_FILE = "library.json"


def listing_path(library: Path = LIBRARY_DIR) -> Path:
    """Path of the listing of the library at ``library``.

    :param library: library directory (default: the shipped one).
    :return: ``library / "library.json"``.
    """
    return Path(library) / LISTING_FILE


def read_listing(library: Path = LIBRARY_DIR) -> dict[str, Any]:
    """Read a library listing.

    :param library: library directory (default: the shipped one).
    :raises AdapterError: the listing is missing or unreadable.
    :return: the listing: ``{"base": {"digest", ...}, "success_bar", "tasks": {task: {"adapter", "r", ...}}}``
        (an entry's LoRA rank is ``r``; the ``rank`` of older listings is read as ``r``).
    """
    p = listing_path(library)
    try:
        listing = json.loads(p.read_text())
    except FileNotFoundError:
        raise AdapterError(f"no policy library at {library} (missing {LISTING_FILE})") from None
    except (OSError, ValueError) as e:
        raise AdapterError(f"unreadable library listing {p}: {e}") from None
    for entry in (listing.get("tasks") or {}).values():
        if isinstance(entry, dict) and "rank" in entry:  # older listings name it "rank"
            entry.setdefault("r", entry.pop("rank"))
    return listing


def open_library(root: Path | None = None, library: Path = LIBRARY_DIR) -> Store:
    """A store holding a policy library (default: the shipped one), ready for a
    :class:`~policylib.serve.runtime.Runtime`.

    A store writes working files (locks, temp files, quarantine) when it is opened, so the
    library's own store is never opened as a :class:`~adapters_store.Store`: its base and
    adapters are copied, verified, into the store at ``root`` with
    :func:`~policylib.library.seed.seed_store` (nothing is copied if ``root`` already holds
    a base). Without ``root`` the copy goes to a new temporary directory that is deleted
    when the returned store is garbage-collected or the process exits.

    :param root: store directory to copy the library into (created if missing).
    :param library: library directory (``store/`` and ``library.json``).
    :raises AdapterError: no library there, or an object of it fails verification.
    :return: the store at ``root`` (or at the temporary directory).
    """
    from policylib.library.seed import seed_store

    if root is None:
        tmp = tempfile.mkdtemp(prefix="policylib-library-")
        store = Store(tmp, fsync=False)  # a throwaway copy
        weakref.finalize(store, shutil.rmtree, tmp, ignore_errors=True)
    else:
        store = Store(root)
    seed_store(store, library)
    return store
