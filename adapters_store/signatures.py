"""Detached signatures of adapters: signature objects and their links to the adapters they sign.

A signature document (written by :mod:`policylib.trust.statement`) is the JSON object
``{"statement": {..., "adapter": "sha256:…"}, "signature": "<base64>"}``.  The store keeps
it as an ordinary content-addressed object of kind ``"signature"`` in ``objects/`` (digest
checked on every read, quarantined when corrupt) and links it to the adapter its statement
names with an empty file::

    refs/signatures/<adapter hex>/<signature hex>

The store checks the document's form and its link (size at most
:data:`MAX_SIGNATURE_BYTES`, a JSON object whose ``statement.adapter`` is the linked
adapter); it does not check the signature itself, which is the caller's trust policy.
Links are created and removed under the store lock.
"""

from __future__ import annotations

import contextlib
import logging
import os
import stat
from pathlib import Path

from .errors import BadSignatureDocument, CorruptObject, InvalidObject, ObjectNotFound
from .formats import KIND_ADAPTER, KIND_SIGNATURE, ParsedObject
from .layout import Layout, StoreLock, sync_dir
from .names import DIGEST_PATTERN, DIGEST_PREFIX, Digest, digest_of
from .objects import ObjectFiles
from .safetensors_header import is_json_document, strict_json, where

__all__ = [
    "KIND_SIGNATURE",
    "MAX_SIGNATURE_BYTES",
    "SignatureLinks",
    "check_signature_document",
]

log = logging.getLogger(__name__)

#: Largest signature document the store accepts (16 KiB).
MAX_SIGNATURE_BYTES = 16 * 1024
_HEX = frozenset("0123456789abcdef")


def check_signature_document(
    data: bytes | bytearray | memoryview, adapter: str | None = None, *, source: str | None = None
) -> Digest:
    """Check the form of a signature document; return the adapter digest its statement names.

    :param data: the document's bytes.
    :param adapter: the adapter it must be about, or ``None`` to accept any.
    :param source: a name for error messages.
    :raises BadSignatureDocument: empty, larger than :data:`MAX_SIGNATURE_BYTES`, not a UTF-8
        JSON object (strict: no duplicate keys or NaN), no ``statement`` object with an
        ``adapter`` digest, or a statement about another adapter.
    """
    w = where(source)
    if not data:
        raise BadSignatureDocument(f"{w}signature document is empty")
    if len(data) > MAX_SIGNATURE_BYTES:
        raise BadSignatureDocument(
            f"{w}signature document is {len(data)} bytes, larger than the {MAX_SIGNATURE_BYTES}-byte limit"
        )
    if not is_json_document(data):
        raise BadSignatureDocument(f"{w}signature document is not a JSON object")
    try:
        doc = strict_json(bytes(data).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise BadSignatureDocument(f"{w}signature document is not well-formed UTF-8 JSON ({e})") from None
    statement = doc.get("statement") if isinstance(doc, dict) else None
    if not isinstance(statement, dict):
        raise BadSignatureDocument(f"{w}signature document has no 'statement' object")
    named = statement.get("adapter")
    if not isinstance(named, str) or not DIGEST_PATTERN.fullmatch(named):
        raise BadSignatureDocument(f"{w}signature statement has no 'adapter' digest (got {named!r})")
    if adapter is not None and named != adapter:
        raise BadSignatureDocument(f"{w}signature statement is about adapter {named}, not {adapter}")
    return Digest(named)


def _hex_name(name: str) -> bool:
    return len(name) == 64 and set(name) <= _HEX


class SignatureLinks:
    """The signature links of one store, and the signature objects they name.

    :param layout: the store's paths.
    :param files: the store's objects.
    :param lock: the store lock (held to add or drop links).
    :param fsync: fsync directories on every change.
    """

    def __init__(self, layout: Layout, files: ObjectFiles, lock: StoreLock, *, fsync: bool) -> None:
        self.layout = layout
        self.files = files
        self.lock = lock
        self.fsync = fsync

    def dir_of(self, adapter: Digest) -> Path:
        """Return the link directory of ``adapter``."""
        return self.layout.signatures / adapter.hex

    # ------------------------------------------------------------------ reading

    def linked(self, adapter: Digest) -> list[Digest]:
        """Return the digests of the signatures linked to ``adapter``, sorted (not verified)."""
        try:
            entries = sorted(os.scandir(self.dir_of(adapter)), key=lambda e: e.name)
        except (FileNotFoundError, NotADirectoryError):
            return []
        return [
            Digest(DIGEST_PREFIX + e.name) for e in entries if _hex_name(e.name) and e.is_file(follow_symlinks=False)
        ]

    def all_links(self, strays: list[Path] | None = None) -> dict[str, list[Digest]]:
        """Return ``{adapter digest: [signature digests]}`` of every link directory.

        :param strays: if given, entries that are not links are appended to it.
        """
        out: dict[str, list[Digest]] = {}
        try:
            dirs = sorted(os.scandir(self.layout.signatures), key=lambda e: e.name)
        except FileNotFoundError:
            return out
        for d in dirs:
            if not (_hex_name(d.name) and d.is_dir(follow_symlinks=False)):
                if strays is not None:
                    strays.append(Path(d.path))
                continue
            for e in sorted(os.scandir(d.path), key=lambda e: e.name):
                if not (_hex_name(e.name) and e.is_file(follow_symlinks=False)) and strays is not None:
                    strays.append(Path(e.path))
            out[DIGEST_PREFIX + d.name] = self.linked(Digest(DIGEST_PREFIX + d.name))
        return out

    def read(self, adapter: Digest) -> list[bytes]:
        """Return the verified documents linked to ``adapter``, sorted by their digest.

        A linked document that is missing, corrupt (it is quarantined) or not about
        ``adapter`` is left out with a warning; :meth:`Store.verify
        <adapters_store.Store.verify>` reports it.
        """
        out = []
        for sig in self.linked(adapter):
            try:
                data = self.files.read_checked(sig)[0]
                check_signature_document(data, adapter, source=f"signature {sig}")
            except (ObjectNotFound, CorruptObject, InvalidObject) as e:
                log.warning("ignoring signature %s of adapter %s: %s", sig, adapter, e)
                continue
            out.append(data)
        return out

    # ------------------------------------------------------------------ writing

    def add(self, adapter: Digest, data: bytes, *, verified: ParsedObject | None = None) -> Digest:
        """Store a signature document and link it to ``adapter`` (see :meth:`Store.add_signature`).

        ``verified``: the adapter, just stored from this object (it is not read back, only
        checked to be present).

        :raises BadSignatureDocument: the document is malformed, about another adapter, or
            ``adapter`` is not an adapter.
        :raises ObjectNotFound: the adapter is not in the store.
        :raises CorruptObject: the adapter fails verification.
        """
        digest = digest_of(data)
        check_signature_document(data, adapter, source=f"signature {digest.short}")
        staged = self.files.stage(data, digest)
        try:
            with self.lock.held():
                if verified is not None and not self.files.has(adapter):
                    raise ObjectNotFound(f"object {adapter} not found in store {self.layout.root}")
                parsed = verified if verified is not None else self.files.parsed(adapter)[0]
                if parsed.kind != KIND_ADAPTER:
                    raise BadSignatureDocument(
                        f"signature {digest.short}: {adapter} is a {parsed.kind}, not an adapter"
                    )
                _existed, staged = self.files.commit_locked(data, digest, staged)
                self._link_locked(adapter, digest)
        finally:
            self.files.discard(staged)
        log.info("linked signature %s to adapter %s", digest, adapter)
        return digest

    def _link_locked(self, adapter: Digest, sig: Digest) -> None:
        d = self.dir_of(adapter)
        if not d.is_dir():
            d.mkdir(parents=True, exist_ok=True)
            sync_dir(d.parent, self.fsync)
        p = d / sig.hex
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o444)
            os.close(fd)
            sync_dir(d, self.fsync)
            return
        if not stat.S_ISREG(st.st_mode):
            raise CorruptObject(f"signature link {p} is not a regular file; remove it and add the signature again")

    def drop_locked(self, adapter: str) -> None:
        """Remove every link of ``adapter`` (its signature objects become garbage); lock held."""
        d = self.dir_of(Digest(adapter))
        try:
            names = os.listdir(d)
        except FileNotFoundError:
            return
        for name in names:
            with contextlib.suppress(FileNotFoundError):
                try:
                    os.unlink(d / name)
                except IsADirectoryError:
                    log.warning("left the stray directory %s in place", d / name)
        try:
            os.rmdir(d)
        except FileNotFoundError:
            pass
        except OSError as e:
            log.warning("could not remove the signature link directory %s: %s", d, e.strerror or e)
        sync_dir(self.layout.signatures, self.fsync)
        log.info("dropped the signature links of adapter %s", adapter)
