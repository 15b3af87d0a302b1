"""Bounded reads: the one way the store reads a file, inside the store or given by a caller.

A store entry can be anything a hostile or broken host put there: a FIFO (whose ``open``
blocks until a writer appears), a directory, a device such as ``/dev/zero`` (endless), a
symbolic link to one of those, or a sparse file of many gigabytes.  Every read here is
refused before it starts unless the file is a regular file no larger than the limit:

1. ``lstat`` the path: a symbolic link is refused (inside the store) or followed once
   (caller input files); anything but a regular file, or a size above the limit, is refused;
2. ``open`` with ``O_NONBLOCK`` (a FIFO swapped in meanwhile cannot block) and
   ``O_NOFOLLOW`` (a link swapped in meanwhile is not followed), then ``fstat`` the open
   file and check it again;
3. read at most ``limit + 1`` bytes, so a file that grows while it is read is still refused.

Refusals raise :class:`~adapters_store.errors.BadInputFile`; callers inside the store turn
it into the error of what they were reading (a corrupt object, a malformed ref).
Standard library only.
"""

from __future__ import annotations

import contextlib
import os
import stat
from pathlib import Path

from .errors import BadInputFile

__all__ = ["MAX_OBJECT_BYTES", "describe_mode", "open_regular", "read_regular", "read_input_file"]

#: Largest object the store accepts or reads (1 GiB).
MAX_OBJECT_BYTES = 1 << 30
_CHUNK = 1 << 20


def describe_mode(mode: int) -> str:
    """Name the file type of an ``st_mode`` (``"a FIFO"``, ``"a directory"``, ...)."""
    for test, name in (
        (stat.S_ISLNK, "a symbolic link"),
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISREG, "a regular file"),
    ):
        if test(mode):
            return name
    return "an unknown kind of file"


def _refuse(path: Path, reason: str, st: os.stat_result | None) -> BadInputFile:
    return BadInputFile(f"refused to read {path}: {reason}", path=str(path), reason=reason, stat=st)


def _check(path: Path, st: os.stat_result, limit: int, what: str) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise _refuse(path, f"{what} is {describe_mode(st.st_mode)}, not a regular file", st)
    if st.st_size > limit:
        raise _refuse(path, f"{what} is {st.st_size} bytes, larger than the {limit}-byte limit", st)


def open_regular(
    path: Path | str, limit: int, *, follow_symlinks: bool = False, what: str = "the file"
) -> tuple[int, os.stat_result]:
    """Open a regular file of at most ``limit`` bytes for reading, without ever blocking.

    :param path: the file.
    :param limit: the largest acceptable size in bytes.
    :param follow_symlinks: follow a symbolic link (caller input files); inside the store
        links are refused.
    :param what: how to call the file in a refusal (``"object sha256:…"``).
    :return: an open file descriptor (the caller closes it) and its ``fstat``.
    :raises BadInputFile: not a regular file, a symbolic link (unless followed), or too large.
    :raises FileNotFoundError: no such file.
    :raises OSError: the file cannot be opened.
    """
    p = Path(path)
    st = os.lstat(p)
    if stat.S_ISLNK(st.st_mode):
        if not follow_symlinks:
            raise _refuse(p, f"{what} is a symbolic link; the store does not follow links inside itself", st)
        st = os.stat(p)
    _check(p, st, limit, what)
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    if not follow_symlinks:
        flags |= getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(p, flags)
    except OSError:
        if not follow_symlinks and os.path.islink(p):  # swapped for a link after the lstat (ELOOP)
            raise _refuse(p, f"{what} is a symbolic link; the store does not follow links inside itself", st) from None
        raise
    try:
        fst = os.fstat(fd)
        _check(p, fst, limit, what)
    except BaseException:
        os.close(fd)
        raise
    return fd, fst


def read_regular(
    path: Path | str, limit: int, *, follow_symlinks: bool = False, what: str = "the file"
) -> tuple[bytes, os.stat_result]:
    """Read a whole regular file of at most ``limit`` bytes (see :func:`open_regular`).

    :return: the bytes and the open file's ``fstat``.
    :raises BadInputFile: refused before reading, or grown past ``limit`` while being read.
    :raises FileNotFoundError: no such file.
    :raises OSError: the file cannot be read.
    """
    fd, st = open_regular(path, limit, follow_symlinks=follow_symlinks, what=what)
    chunks: list[bytes] = []
    total = 0
    try:
        while total <= limit:
            chunk = os.read(fd, min(_CHUNK, limit + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    finally:
        with contextlib.suppress(OSError):
            os.close(fd)
    if total > limit:
        raise _refuse(Path(path), f"{what} grew past the {limit}-byte limit while it was read", st)
    return b"".join(chunks), st


def read_input_file(path: Path | str, limit: int = MAX_OBJECT_BYTES, *, what: str = "the input file") -> bytes:
    """Read an input file given by a caller (an object to add, a signature document, a key,
    a certificate or a config file: the one bounded reader of every such file).

    A symbolic link is followed; the file it reaches must be a regular file of at most
    ``limit`` bytes.  A FIFO, a directory, a device or an oversized (even sparse) file is
    refused before anything is read, so the call never blocks and never reads without bound.

    :param path: the file.
    :param limit: the largest acceptable size (default :data:`MAX_OBJECT_BYTES`).
    :param what: how to call the file in a refusal.
    :return: its bytes.
    :raises BadInputFile: the file is missing, unreadable, not a regular file, or too large.
    """
    p = Path(path)
    try:
        return read_regular(p, limit, follow_symlinks=True, what=what)[0]
    except BadInputFile:
        raise
    except OSError as e:
        reason = e.strerror or str(e)
        raise BadInputFile(f"cannot read {p}: {reason}", path=str(p), reason=reason) from None
