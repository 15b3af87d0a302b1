"""Copy a policy library into a store.

``policylib serve`` seeds its default store from the shipped library on a fresh robot,
and :func:`policylib.library.open_library` seeds a scratch store the same way. The
library's own store is read file by file (the object layout of ``docs/store.md``), never
opened as a :class:`~adapters_store.Store`, so nothing inside the library directory is
created or changed. Torch-free: the server imports this module.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

from adapters_store.errors import InvalidName
from adapters_store.names import Digest, digest_of
from policylib.errors import AdapterError
from policylib.library import LIBRARY_DIR, read_listing

if TYPE_CHECKING:
    from adapters_store import Store

logger = logging.getLogger(__name__)


def read_object(digest: str, library: Path = LIBRARY_DIR) -> bytes:
    """Read one object of a library's store, verified against its digest, without writing anything.

    :param digest: the object's digest (``sha256:<64 hex>``).
    :param library: library directory (default: the shipped one).
    :raises AdapterError: malformed digest, missing or unreadable object, or bytes that do
        not hash to ``digest``.
    :return: the object's bytes.
    """
    try:
        d = Digest(digest)
    except InvalidName as e:
        raise AdapterError(f"library {library} lists a malformed digest: {e}") from None
    path = Path(library) / "store" / "objects" / "sha256" / d.hex[:2] / d.hex[2:]
    try:
        data = path.read_bytes()
    except OSError as e:
        raise AdapterError(f"library {library} lacks object {d}: cannot read {path}: {e.strerror or e}") from None
    if digest_of(data) != d:
        raise AdapterError(f"corrupt library object {path}: its content does not hash to {d}")
    return data


def library_signatures(adapter: str, library: Path = LIBRARY_DIR) -> list[bytes]:
    """The signature documents a library's store links to ``adapter``, each verified against its digest.

    :param adapter: the adapter's digest.
    :param library: library directory (default: the shipped one).
    :raises AdapterError: a linked signature object is missing or corrupt.
    :return: the documents (empty if the adapter has none).
    """
    links = Path(library) / "store" / "refs" / "signatures" / Digest(adapter).hex
    try:
        names = sorted(os.listdir(links))
    except (FileNotFoundError, NotADirectoryError):
        return []
    return [read_object(f"sha256:{name}", library) for name in names if len(name) == 64]


def seed_store(store: Store, library: Path = LIBRARY_DIR) -> int:
    """Copy a library (default: the shipped one) into ``store`` if the store holds no base.

    Every object is read verified from the library (:func:`read_object`) and validated again
    by the store on put; each task ref of the listing points at its adapter, and the
    adapter's signatures (:func:`library_signatures`) come along.

    :param store: the store to fill.
    :param library: library directory (``store/`` and ``library.json``).
    :raises AdapterError: no listing there, or an object is missing or corrupt.
    :return: the number of tasks added (0 when the store already holds a base).
    """
    if store.list_objects(kind="base"):
        return 0
    listing = read_listing(library)
    store.put(read_object(listing["base"]["digest"], library), kind="base")
    n = 0
    for task, entry in listing["tasks"].items():
        res = store.add_adapter(read_object(entry["adapter"], library), task)
        for document in library_signatures(entry["adapter"], library):
            store.add_signature(res.adapter, document)
        n += 1
    logger.info("seeded store %s with the library %s (%d tasks)", store.root, library, n)
    return n
