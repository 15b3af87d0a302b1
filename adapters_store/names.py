"""Names used by the store: object digests and task names.

Digests
    ``sha256:<64 lowercase hex>`` -- the SHA-256 of an object's bytes.
    :class:`Digest` is a :class:`str` subclass, so it serialises to JSON as is.

Task names
    Must match :data:`TASK_NAME_PATTERN`
    (``^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$``) and must not contain ``..``.
    This excludes ``/``, ``\\``, NUL, whitespace, an empty name, a leading
    dot and names longer than 128 characters, so a task name is always a
    single, safe file-name component under ``refs/``.
"""

from __future__ import annotations

import hashlib
import re

from .errors import InvalidName

__all__ = [
    "DIGEST_ALGO",
    "DIGEST_PREFIX",
    "DIGEST_PATTERN",
    "TASK_NAME_PATTERN",
    "TASK_NAME_MAX_LEN",
    "MIN_PREFIX_HEX",
    "Digest",
    "digest_of",
    "digest_prefix",
    "is_digest",
    "parse_digest",
    "validate_task_name",
]

DIGEST_ALGO = "sha256"
DIGEST_PREFIX = "sha256:"
DIGEST_PATTERN = re.compile(r"^sha256:[0-9a-f]{64}$")
#: Fewest hex digits of a digest prefix (after ``sha256:``, or bare) that a lookup accepts.
MIN_PREFIX_HEX = 4
_HEX = frozenset("0123456789abcdef")
TASK_NAME_MAX_LEN = 128
TASK_NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class Digest(str):
    """A validated ``sha256:<64 hex>`` object name.

    :param value: the digest string; upper-case hex is normalised to lower case.
    :raises InvalidName: if ``value`` is not a well-formed digest.
    """

    __slots__ = ()

    def __new__(cls, value: str) -> Digest:
        if isinstance(value, Digest):
            return value
        if not isinstance(value, str):
            raise InvalidName(f"digest must be a string like 'sha256:<64 hex>', got {type(value).__name__}")
        norm = value.strip()
        if norm[:7].lower() == DIGEST_PREFIX:
            norm = DIGEST_PREFIX + norm[7:].lower()
        if not DIGEST_PATTERN.fullmatch(norm):
            raise InvalidName(f"invalid digest {value!r}: expected 'sha256:' followed by 64 hex characters")
        return super().__new__(cls, norm)

    @property
    def hex(self) -> str:
        """The 64 hex characters without the ``sha256:`` prefix."""
        return self[len(DIGEST_PREFIX) :]

    @property
    def short(self) -> str:
        """An abbreviated form (``sha256:`` + 12 hex) for display."""
        return self[: len(DIGEST_PREFIX) + 12]


def digest_of(data: bytes | bytearray | memoryview) -> Digest:
    """Return the :class:`Digest` of ``data``.

    :param data: the object bytes.
    """
    return Digest(DIGEST_PREFIX + hashlib.sha256(data).hexdigest())


def is_digest(value: object) -> bool:
    """Return ``True`` if ``value`` is a well-formed full digest string."""
    return isinstance(value, str) and bool(DIGEST_PATTERN.fullmatch(value))


def digest_prefix(text: str) -> str | None:
    """The hex digits of a digest or digest prefix, lower-cased, or ``None`` if ``text`` is not one.

    The grammar every command shares: ``sha256:`` then hex digits, or the hex digits alone;
    from :data:`MIN_PREFIX_HEX` to 64 of them (64: a full digest).
    """
    h = text.strip().lower().removeprefix(DIGEST_PREFIX)
    return h if MIN_PREFIX_HEX <= len(h) <= 64 and set(h) <= _HEX else None


def parse_digest(value: str) -> Digest:
    """Parse and validate a full digest string.

    :raises InvalidName: if it is malformed.
    """
    return Digest(value)


def validate_task_name(name: object) -> str:
    """Validate a task name and return it unchanged.

    :param name: candidate task name.
    :raises InvalidName: with a message saying why the name was rejected.
    """
    if not isinstance(name, str):
        raise InvalidName(f"task name must be a string, got {type(name).__name__}")
    if name == "":
        raise InvalidName("invalid task name '': must not be empty")
    if len(name) > TASK_NAME_MAX_LEN:
        raise InvalidName(
            f"invalid task name {name[:32]!r}...: {len(name)} characters, at most {TASK_NAME_MAX_LEN} allowed"
        )
    if "\x00" in name:
        raise InvalidName(f"invalid task name {name!r}: contains a NUL byte")
    if "/" in name or "\\" in name:
        raise InvalidName(f"invalid task name {name!r}: must not contain '/' or '\\' (path separators)")
    if ".." in name:
        raise InvalidName(f"invalid task name {name!r}: must not contain '..'")
    if not TASK_NAME_PATTERN.fullmatch(name):
        raise InvalidName(
            f"invalid task name {name!r}: must match {TASK_NAME_PATTERN.pattern} "
            "(start with a letter or digit; then letters, digits, '.', '_', '-')"
        )
    return name
