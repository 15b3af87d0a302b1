"""Paths as committed records hold them: relative to the repository, never absolute.

A run record (``run.json``) and a library listing (``library.json``) are committed and read
on other machines, so they name files by their path inside the repository that holds them
(``runs/lora8/drawer-open-v3-s0``), or, for a file outside any repository, by its digest or
its name. :func:`portable_path` is that rule.
"""

from __future__ import annotations

import functools
from pathlib import Path


@functools.lru_cache(maxsize=64)
def _repo_of(directory: Path) -> Path | None:
    """The root of the git work tree that holds ``directory`` (a directory with ``.git``), or ``None``."""
    for d in (directory, *directory.parents):
        if (d / ".git").exists():
            return d
    return None


def portable_path(path: Path | str | None, fallback: str | None = None) -> str | None:
    """``path`` as a record holds it: relative to its repository, with ``/`` separators.

    A relative path is kept as given. An absolute path inside a git work tree becomes
    relative to that tree's root; one outside any becomes ``fallback`` (a digest, say),
    else its last component.

    :param path: the path, or ``None``.
    :param fallback: what names a path outside any repository.
    :return: the portable form (``None`` for ``None``).
    """
    if path is None:
        return None
    p = Path(path).expanduser()
    if not p.is_absolute():
        return p.as_posix()
    root = _repo_of(p if p.is_dir() else p.parent)
    if root is not None:
        return p.relative_to(root).as_posix()
    return fallback if fallback is not None else p.name
